"""``odom PATH`` on bags and folders written by the libraries gives the KITTI reader's trajectory,
and the new outputs: poses_tum.txt with real stamps, poses.txt in the stated frame, map.ply from
the streamed voxel map; ``dump-config``; sensor presets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from caelo_graph import cli
from caelo_graph.config import ProjectionConfig, config_to_dict, load_config
from caelo_graph.errors import ConfigError
from caelo_graph.io.kitti import SAMPLE_ROOT, camera_to_lidar_poses, read_calib_tr
from caelo_graph.io.maps import VoxelMap, pack_keys, read_ply_points, unpack_keys
from caelo_graph.io.poses import read_kitti_poses, read_tum_poses

from test_bags import EPOCH, write_bag  # noqa: E402 - the tests' own bag writer (rosbags)
from test_folders import kitti_scans, write_folder  # noqa: E402

FRAMES = ["--frames", "0:3"]
TR = read_calib_tr(SAMPLE_ROOT / "sequences" / "00" / "calib.txt")


def odom(*args: str) -> None:
    assert cli.main(["odom", "--no-progress", *args]) == 0


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The KITTI reader on the sample's first 3 scans, without KITTI's vertical correction so that
    it reads the very points the bags and folders carry."""
    out = tmp_path_factory.mktemp("kitti") / "run"
    odom(*FRAMES, "--set", "data.vertical_correction_deg=0", "--out", str(out))
    return out


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    pytest.importorskip("rosbags")
    base = tmp_path_factory.mktemp("inputs")
    scans = kitti_scans(3)
    return {
        "sqlite3": write_bag(base / "drive_sqlite3", "sqlite3", scans),
        "mcap": write_bag(base / "drive_mcap", "mcap", scans),
        "ros1": write_bag(base / "drive.bag", "ros1", scans),
        "pcd": write_folder(base / "pcd", "pcd", scans),
        "ply": write_folder(base / "ply", "ply", scans),
    }


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, inputs: dict[str, Path]) -> dict[str, Path]:
    """Each input read as it is, but not deskewed: KITTI odometry scans are motion-compensated
    already, which a bag or a folder cannot say (``data.deskew: auto`` deskews them, see
    :func:`test_auto_deskews_bags_and_folders`)."""
    outs = {}
    for kind, path in inputs.items():
        outs[kind] = tmp_path_factory.mktemp(kind) / "run"
        odom(str(path), "--set", "data.deskew=off", "--out", str(outs[kind]))
    return outs


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ros1", "pcd"])
def test_auto_deskews_bags_and_folders(tmp_path: Path, inputs: dict[str, Path], kind: str) -> None:
    """By default a bag (per-point time from its field) and a folder of scans (time from the
    azimuth) are deskewed, and the ring is the HDL-64E preset the scans fit."""
    out = tmp_path / "run"
    odom(str(inputs[kind]), "--out", str(out))
    m = json.loads((out / "metrics.json").read_text())
    assert m["deskew"]["mode"] == "auto" and m["deskew"]["deskewed"] is True
    source = m["deskew"]["time_source"]
    assert source["field" if kind == "ros1" else "azimuth"] == 3
    assert m["ring_geometry"]["preset"] == "HDL-64E"


def lidar_poses_of_kitti_run(run: Path) -> np.ndarray:
    return camera_to_lidar_poses(read_kitti_poses(run / "poses.txt"), TR)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1", "pcd", "ply"])
def test_every_input_gives_the_kitti_readers_trajectory(kitti_run: Path, runs: dict[str, Path], kind: str) -> None:
    ref = lidar_poses_of_kitti_run(kitti_run)  # the KITTI run writes the camera frame: back with Tr
    got = read_kitti_poses(runs[kind] / "poses.txt")  # the others write the sensor frame
    assert got.shape == ref.shape == (3, 4, 4)
    t_err = np.linalg.norm(got[:, :3, 3] - ref[:, :3, 3], axis=1)
    assert t_err.max() < 0.005, t_err  # the 5 mm; same scans, same seed: equal in practice
    np.testing.assert_allclose(got[:, :3, :3], ref[:, :3, :3], atol=1e-4)
    m = json.loads((runs[kind] / "metrics.json").read_text())
    assert m["pose_frame"] == "lidar" and m["vertical_correction_deg"] == 0.0
    assert m["dataloader"] == ("rosbag" if kind in ("sqlite3", "mcap", "ros1") else "folder")
    assert m["stamps"]["source"] == ("header" if m["dataloader"] == "rosbag" else "index")


@pytest.mark.slow
def test_stamps_in_poses_tum(kitti_run: Path, runs: dict[str, Path]) -> None:
    times = np.loadtxt(SAMPLE_ROOT / "sequences" / "00" / "times.txt")[:3]
    stamps, poses = read_tum_poses(kitti_run / "poses_tum.txt")
    np.testing.assert_allclose(stamps, times, atol=1e-9)
    np.testing.assert_allclose(poses, read_kitti_poses(kitti_run / "poses.txt"), atol=1e-9)
    m = json.loads((kitti_run / "metrics.json").read_text())
    assert m["pose_frame"] == "camera" and m["stamps"]["source"] == "times.txt"
    bag_stamps, _ = read_tum_poses(runs["mcap"] / "poses_tum.txt")
    np.testing.assert_allclose(bag_stamps, EPOCH + times, atol=1e-6)  # the headers' stamps
    folder_stamps, _ = read_tum_poses(runs["pcd"] / "poses_tum.txt")
    np.testing.assert_allclose(folder_stamps, [0.0, 0.1, 0.2])
    assert "frame index / 10 Hz" in json.loads((runs["pcd"] / "metrics.json").read_text())["stamps"]["note"]


@pytest.mark.slow
def test_evo_reads_the_pose_files(kitti_run: Path, runs: dict[str, Path]) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    for run in (kitti_run, runs["ros1"]):
        tum = file_interface.read_tum_trajectory_file(str(run / "poses_tum.txt"))
        kitti = file_interface.read_kitti_poses_file(str(run / "poses.txt"))
        assert tum.num_poses == kitti.num_poses == 3
        np.testing.assert_allclose(np.array(tum.poses_se3), np.array(kitti.poses_se3), atol=1e-9)
        np.testing.assert_allclose(np.array(kitti.poses_se3), read_kitti_poses(run / "poses.txt"), atol=1e-12)


@pytest.mark.slow
def test_map_ply(kitti_run: Path, runs: dict[str, Path]) -> None:
    import open3d as o3d

    for run in (kitti_run, runs["mcap"]):
        m = json.loads((run / "metrics.json").read_text())["map"]
        assert m["voxel_m"] == 0.2 and m["scans"] == 3
        pts = read_ply_points(run / "map.ply")
        assert len(pts) == m["points"] == len(o3d.io.read_point_cloud(str(run / "map.ply")).points)
        assert m["points"] < m["points_fused"] / 3  # voxel-downsampled
        # at most one point per 0.2 m voxel
        assert len(np.unique(np.floor(pts / 0.2 + 1e-6).astype(np.int64), axis=0)) >= 0.99 * len(pts)
    from scipy.spatial import cKDTree

    # The same scans and poses; the KITTI map is in the frame of its poses.txt (camera 0), the
    # bag's in its LiDAR frame: moved back by Tr^-1, the KITTI map's voxel centroids lie within a
    # voxel of the bag's (the two grids are rotated to each other), and unmoved they do not.
    a, b = read_ply_points(kitti_run / "map.ply"), read_ply_points(runs["mcap"] / "map.ply")
    assert "camera" in json.loads((kitti_run / "metrics.json").read_text())["map"]["frame"]
    back = a @ np.linalg.inv(TR)[:3, :3].T + np.linalg.inv(TR)[:3, 3]
    near, _ = cKDTree(b).query(back)
    assert np.quantile(near, 0.99) < 0.2 * np.sqrt(3) and abs(len(a) - len(b)) < 0.05 * len(b)
    assert np.median(cKDTree(b).query(a)[0]) > 1.0


def test_map_voxel_zero_writes_no_map(tmp_path: Path) -> None:
    out = tmp_path / "nomap"
    odom("--frames", "0:2", "--map-voxel", "0", "--out", str(out))
    assert not (out / "map.ply").exists() and (out / "poses_tum.txt").is_file()


# -- the voxel map alone ----------------------------------------------------------------------------
def test_voxel_map_is_the_centroid_of_each_voxel() -> None:
    rng = np.random.default_rng(0)
    vmap = VoxelMap(0.5, chunk_rows=2000)  # many merges
    chunks = [rng.uniform(-20, 20, (3000, 3)) for _ in range(12)]
    for c in chunks:
        vmap.add(c, np.full(len(c), 0.5, np.float32))
    xyz, inten, count = vmap.centroids()
    allp = np.concatenate(chunks)
    ijk = np.floor(allp / 0.5).astype(np.int64)
    uniq, inv = np.unique(ijk, axis=0, return_inverse=True)
    ref = np.zeros((len(uniq), 3))
    np.add.at(ref, inv.ravel(), allp)
    ref /= np.bincount(inv.ravel())[:, None]
    order = np.argsort(pack_keys(uniq))
    np.testing.assert_allclose(xyz, ref[order], atol=1e-9)
    assert count.sum() == len(allp) and np.allclose(inten, 0.5)
    np.testing.assert_array_equal(unpack_keys(pack_keys(uniq)), uniq)


def test_voxel_map_memory_grows_with_voxels_not_points() -> None:
    rng = np.random.default_rng(1)
    scan = rng.uniform(-30, 30, (20000, 3))
    vmap = VoxelMap(0.2, chunk_rows=50_000)
    vmap.add(scan)
    vmap.flush()
    one = vmap.nbytes
    for _ in range(30):  # the same place seen again and again
        vmap.add(scan + rng.normal(0, 0.01, scan.shape))
    vmap.flush()
    assert vmap.points_added == 31 * 20000
    assert vmap.nbytes < 3 * one  # the jitter adds a few neighbouring voxels, never a copy per scan
    with pytest.raises(ConfigError):
        VoxelMap(0.0)


class _CountingSequence:
    """A sequence that counts the scans taken from it (to see where build_map stops reading)."""

    def __init__(self, seq) -> None:  # noqa: ANN001
        self.seq, self.read = seq, 0

    def __iter__(self):  # noqa: ANN204
        for scan in self.seq:
            self.read += 1
            yield scan


@pytest.mark.slow
@pytest.mark.parametrize("use_numba", [False, True])
def test_build_map_is_the_map_of_the_scans(sample_seq, sample_scans: list, tmp_path: Path, use_numba: bool) -> None:  # noqa: ANN001
    """build_map (scans read here, fused in a worker thread) gives the map of fusing the 20 sample
    scans one by one: the same PLY bytes on both paths, and the keys, counts and float32 centroids
    of the map made with a BLAS ``@`` transform (the way it was made before; float64 within 1e-12 m)."""
    if use_numba:
        pytest.importorskip("numba")
    from caelo_graph.runs.outputs import build_map
    from caelo_graph.frontend.projection import in_range

    poses = sample_seq.gt_poses
    vmap = build_map(sample_seq, poses, 0.2, 1000.0, use_numba=use_numba)
    assert vmap.compiled == use_numba and vmap.scans_added == 20
    ref = VoxelMap(0.2, use_numba=False)
    for k, scan in enumerate(sample_scans):
        ref.add_scan(scan.points, scan.intensity, poses[k], 1000.0)
    vmap.write_ply(tmp_path / "a.ply")
    ref.write_ply(tmp_path / "b.ply")
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    blas = VoxelMap(0.2, use_numba=False)
    for k, scan in enumerate(sample_scans):
        keep = in_range(scan.points, 1000.0)
        blas.add(scan.points[keep] @ poses[k][:3, :3].T + poses[k][:3, 3], scan.intensity[keep])
    (xyz, inten, count), (xyz0, inten0, count0) = vmap.centroids(), blas.centroids()
    np.testing.assert_array_equal(count, count0)
    np.testing.assert_array_equal(inten, inten0)
    np.testing.assert_allclose(xyz, xyz0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(xyz.astype(np.float32), xyz0.astype(np.float32))
    part = build_map(sample_seq, poses[:5], 0.2, 1000.0, use_numba=use_numba)
    assert part.scans_added == 5


@pytest.mark.parametrize("use_numba", [False, True])
def test_build_map_stops_between_scans(sample_seq, use_numba: bool) -> None:  # noqa: ANN001
    """should_stop() is asked before each scan: once true, build_map reads no further and returns None."""
    if use_numba:
        pytest.importorskip("numba")
    from caelo_graph.runs.outputs import build_map

    counting = _CountingSequence(sample_seq)
    asked = []

    def stop() -> bool:
        asked.append(counting.read)
        return len(asked) > 4

    assert build_map(counting, sample_seq.gt_poses, 0.2, 1000.0, should_stop=stop, use_numba=use_numba) is None
    assert counting.read == 5 and asked == [1, 2, 3, 4, 5]


def test_build_map_raises_the_workers_error(sample_scans: list) -> None:
    """An error while fusing a scan (in the worker thread) is raised by build_map."""
    import dataclasses

    from caelo_graph.errors import GeometryError
    from caelo_graph.runs.outputs import build_map

    scans = list(sample_scans[:4])
    scans[2] = dataclasses.replace(scans[2], intensity=scans[2].intensity[:-1])
    with pytest.raises(GeometryError, match="intensity"):
        build_map(scans, np.repeat(np.eye(4)[None], 4, axis=0), 0.2, 1000.0)


# -- dump-config, explicit vertical correction, sensors ---------------------------------------------
def test_dump_config_prints_the_resolved_config(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["dump-config", "--set", "matching.seed=3", "--sensor", "VLP-16"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    expected = load_config(None, ["projection.beams=16", "matching.seed=3"])
    assert printed["matching"]["seed"] == 3 and printed["projection"]["beams"] == 16
    assert printed["projection"]["rows"] == 18 and printed["projection"]["fov_up_deg"] == 15.0
    assert set(printed) == set(config_to_dict(expected))
    assert cli.main(["dump-config", "--set", "projection.cols=2048", "--sensor", "OS1-64"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["projection"]["cols"] == 2048  # --set beats the preset
    assert cli.main(["dump-config", "--set", "nope.key=1"]) == 2


def test_sensor_presets() -> None:
    from caelo_graph.sensors import SENSORS, ring_warning, sensor_projection

    assert sensor_projection("HDL-64E") == ProjectionConfig()  # the default ring, exactly
    assert ring_warning(ProjectionConfig()) is None
    for name in SENSORS:
        p = sensor_projection(name)
        load_config(None, [f"projection.{k}={getattr(p, k)}" for k in ("beams", "rows", "cols", "crop_rows", "crop_cols")])
        assert p.crop_rows == p.beams <= p.rows and p.crop_cols <= p.cols and p.crop_cols % 4 == 0
        if name != "HDL-64E":
            assert ("cae2d_16.pt" if p.beams <= 24 else "trained on HDL-64E rings only") in ring_warning(p)
    assert sensor_projection("vlp16").beams == 16
    with pytest.raises(ConfigError, match="unknown sensor 'HDL-16'"):
        sensor_projection("HDL-16")


def test_overwrite_removes_the_earlier_results_files_this_run_does_not_write(tmp_path: Path) -> None:
    from caelo_graph.io.results import MARKER
    from caelo_graph.runs.outputs import RUN_FILES

    out = tmp_path / "run"
    odom("--frames", "0:2", "--loops", "--out", str(out))
    first = json.loads((out / MARKER).read_text())["files"]
    assert {"loops.txt", "graph.g2o", "map.ply"} <= set(first) <= RUN_FILES  # every output is declared
    (out / "my_notes.md").write_text("mine")
    odom("--frames", "0:2", "--map-voxel", "0", "--out", str(out), "--overwrite")
    names = {p.name for p in out.iterdir()}
    assert not names & {"loops.txt", "graph.g2o", "map.ply"}, names
    assert "my_notes.md" in names and "poses.txt" in names
    assert set(json.loads((out / MARKER).read_text())["files"]) == set(first) - {"loops.txt", "graph.g2o", "map.ply"}
