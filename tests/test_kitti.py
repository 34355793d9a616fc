"""KITTI reader: layout, lazy loading, frames, calibration, the one camera<->LiDAR conversion, bad input."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from caelo_graph import se3
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import DatasetError, PoseFileError
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.io.kitti import (
    SAMPLE_ROOT,
    KittiSequence,
    camera_to_lidar_poses,
    correct_vertical_angle,
    lidar_to_camera_poses,
    pack_scan,
    read_calib_tr,
    read_velodyne,
    resolve_root,
    unpack_scan,
)

RAW = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_raw_sample"


def make_tree(kitti_tree, root: Path, n: int = 3, seed: int = 0, poses: bool = True) -> Path:
    """A tiny KITTI tree, sequence 04: random points, a random ``Tr`` and a random-walk ground truth."""
    rng = np.random.default_rng(seed)
    scans = [rng.normal(scale=10, size=(100, 4)).astype(np.float32) for _ in range(n)]
    Tr = se3.random_pose(rng, 0.1, 0.5)
    P = [se3.random_pose(rng, 0.1, 3.0) for _ in range(n)] if poses else False
    return kitti_tree(root, seq="04", scans=scans, tr=Tr, poses=P)


def test_bundled_sample_reads_lazily_with_gt(sample_root: Path) -> None:
    seq = KittiSequence(sample_root, "00")
    assert len(seq) == 20
    assert seq.gt_poses is not None and seq.gt_poses.shape == (20, 4, 4)
    # The sample starts at frame 16: its first pose is not the identity.
    assert np.linalg.norm(seq.gt_poses_camera[0][:3, 3]) > 5.0
    scan = seq[3]
    assert scan.index == 3 and scan.points.dtype == np.float64 and scan.points.shape[1] == 3
    assert 100_000 < len(scan.points) < 140_000
    assert scan.intensity.dtype == np.float32
    assert len(list(seq.files)) == 20


@pytest.mark.shared
def test_raw_files_read_exactly_and_the_sample_matches_the_developer_set(shared_kitti_root: Path, sample_root: Path) -> None:
    """The untouched original .bin files read exactly; the bundled (packed) sample equals the developer set."""
    assert RAW.is_dir(), "../shared/data/kitti_raw_sample is missing beside the developer set"
    seq = KittiSequence(RAW, "00", vertical_correction_deg=0.0)
    raw = np.fromfile(seq.files[0], dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(seq[0].points, raw[:, :3].astype(np.float64))
    np.testing.assert_array_equal(seq[0].intensity, raw[:, 3])

    sample = KittiSequence(sample_root, "00", vertical_correction_deg=0.0)
    full = KittiSequence(shared_kitti_root, "00", frames=slice(16, 36), vertical_correction_deg=0.0)
    assert len(sample) == len(full) == 20
    np.testing.assert_allclose(sample.gt_poses, full.gt_poses, atol=1e-9)
    a, b = sample[5], full[5]
    assert len(a.points) == len(b.points)
    assert np.abs(a.points - b.points).max() <= 0.0006  # millimetre quantisation


def test_pose_line_i_belongs_to_scan_i_and_frames_slice(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path, n=6)
    seq = KittiSequence(root, "04", vertical_correction_deg=0.0)
    part = KittiSequence(root, "04", frames=slice(2, 5), vertical_correction_deg=0.0)
    assert len(part) == 3
    np.testing.assert_array_equal(part[0].points, seq[2].points)
    np.testing.assert_allclose(part.gt_poses, seq.gt_poses[2:5])
    assert part.files[0].name == "000002.bin"


def test_camera_lidar_conversion_round_trip_and_formula(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path, n=4)
    seq = KittiSequence(root, "04")
    Tr = seq.Tr
    for P, T in zip(seq.gt_poses_camera, seq.gt_poses):
        np.testing.assert_allclose(T, np.linalg.inv(Tr) @ P @ Tr, atol=1e-12)
    np.testing.assert_allclose(lidar_to_camera_poses(seq.gt_poses, Tr), seq.gt_poses_camera, atol=1e-12)
    np.testing.assert_allclose(seq.to_camera(camera_to_lidar_poses(seq.gt_poses_camera, Tr)), seq.gt_poses_camera, atol=1e-12)


def test_vertical_correction_tilts_points_up_by_the_angle() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=20, size=(500, 3))
    out = correct_vertical_angle(pts, 0.22)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(pts, axis=1), rtol=1e-12)
    elev = lambda p: np.degrees(np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1)))  # noqa: E731
    np.testing.assert_allclose(elev(out) - elev(pts), 0.22, atol=1e-9)
    az = lambda p: np.arctan2(p[:, 1], p[:, 0])  # noqa: E731
    np.testing.assert_allclose(az(out), az(pts), atol=1e-12)
    np.testing.assert_array_equal(correct_vertical_angle(pts, 0.0), pts)


def test_root_resolution_order(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("CAELO_KITTI_ROOT", raising=False)
    assert resolve_root(None, "") == SAMPLE_ROOT
    assert resolve_root(None, "/cfg") == Path("/cfg")
    monkeypatch.setenv("CAELO_KITTI_ROOT", str(tmp_path))
    assert resolve_root(None, "/cfg") == tmp_path
    assert resolve_root("/cli", "/cfg") == Path("/cli")


def test_open_sequence_defaults_to_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CAELO_KITTI_ROOT", raising=False)
    seq = open_sequence(None, PipelineConfig())
    assert seq.name == "00" and len(seq) == 20
    assert len(open_sequence(None, PipelineConfig(), frames=parse_frames("5:"))) == 15


def test_pack_round_trip_within_a_millimetre() -> None:
    rng = np.random.default_rng(2)
    xyzr = np.concatenate([rng.uniform(-80, 80, (1000, 3)), rng.integers(0, 100, (1000, 1)) / 100], 1).astype(np.float32)
    back = unpack_scan(pack_scan(xyzr), Path("x.xz"))
    assert np.abs(back[:, :3] - xyzr[:, :3]).max() <= 0.0005 + 1e-6
    np.testing.assert_allclose(back[:, 3], xyzr[:, 3], atol=1e-6)


# ---- bad input: one-line DatasetError naming the file ---------------------------------------


def test_missing_root(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="KITTI root not found"):
        KittiSequence(tmp_path / "nope", "00")


def test_missing_sequence_lists_the_available_ones(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path)
    with pytest.raises(DatasetError, match=r"sequence '07' not found \(available: 04\)"):
        KittiSequence(root, "07")


def test_missing_velodyne_folder(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path)
    shutil.rmtree(root / "sequences" / "04" / "velodyne")
    (root / "sequences" / "04" / "velodyne_points").mkdir()
    with pytest.raises(DatasetError):
        KittiSequence(root, "04")


def test_bin_size_not_multiple_of_16(kitti_tree, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The reader refuses the file; the sequence logs why and hands out an empty scan flagged
    'unreadable' in its place, so one bad file does not end a run."""
    root = make_tree(kitti_tree, tmp_path)
    bad = root / "sequences" / "04" / "velodyne" / "000001.bin"
    bad.write_bytes(bad.read_bytes()[:-4])
    with pytest.raises(DatasetError, match=r"000001\.bin: size \d+ bytes is not a multiple of 16"):
        read_velodyne(bad)
    seq = KittiSequence(root, "04")
    with caplog.at_level(logging.WARNING):
        scan = seq[1]
    assert scan.points.shape == (0, 3) and scan.flags == ("unreadable",)
    assert "000001.bin: size 1596 bytes is not a multiple of 16" in caplog.text
    assert len(seq[0].points) == len(seq[2].points) == 100  # the neighbours read as before


def test_empty_scan_reads_empty_with_warning(kitti_tree, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = make_tree(kitti_tree, tmp_path)
    (root / "sequences" / "04" / "velodyne" / "000001.bin").write_bytes(b"")
    with caplog.at_level(logging.WARNING):
        scan = KittiSequence(root, "04")[1]
    assert scan.is_empty and scan.points.shape == (0, 3) and "empty" in scan.flags
    assert "empty scan" in caplog.text


def test_nan_points_dropped_with_count(kitti_tree, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = make_tree(kitti_tree, tmp_path)
    f = root / "sequences" / "04" / "velodyne" / "000000.bin"
    pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)
    pts[3, 0] = np.nan
    pts[7, 2] = np.inf
    pts.tofile(f)
    with caplog.at_level(logging.WARNING):
        scan = KittiSequence(root, "04")[0]
    assert len(scan.points) == 98 and np.isfinite(scan.points).all()
    assert "dropped 2 NaN or infinite points" in caplog.text


def test_pose_file_wrong_columns(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path)
    f = root / "poses" / "04.txt"
    lines = f.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:11])
    f.write_text("\n".join(lines))
    with pytest.raises(PoseFileError, match=r"04\.txt, line 2: .*11"):
        KittiSequence(root, "04")


def test_pose_count_differs_from_scan_count(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path)
    f = root / "poses" / "04.txt"
    f.write_text("\n".join(f.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(PoseFileError, match="2 poses for 3 scans"):
        KittiSequence(root, "04")


def test_calib_without_tr(kitti_tree, tmp_path: Path) -> None:
    root = make_tree(kitti_tree, tmp_path)
    (root / "sequences" / "04" / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\n")
    with pytest.raises(DatasetError, match=r"calib\.txt: no 'Tr' line"):
        KittiSequence(root, "04")


def test_sequence_without_poses_is_fine(kitti_tree, tmp_path: Path) -> None:
    seq = KittiSequence(make_tree(kitti_tree, tmp_path, poses=False), "04")
    assert seq.gt_poses is None and len(seq) == 3


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=400), suffix=st.sampled_from([".bin", ".xz"]))
def test_fuzz_scan_reader(tmp_path: Path, blob: bytes, suffix: str) -> None:
    f = tmp_path / f"000000{suffix}"
    f.write_bytes(blob)
    try:
        out = read_velodyne(f)
    except DatasetError:
        return
    assert out.ndim == 2 and out.shape[1] == 4 and out.dtype == np.float32


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(max_size=300))
def test_fuzz_calib_reader(tmp_path: Path, text: str) -> None:
    f = tmp_path / "calib.txt"
    f.write_bytes(text.encode("utf-8", "replace"))
    try:
        T = read_calib_tr(f)
    except DatasetError:
        return
    assert T.shape == (4, 4)


# -- a sequence whose times or calibration are wrong is refused when it opens ---------------------------
def _odom_one_line(tmp_path: Path, root: Path, capsys: pytest.CaptureFixture, words: str) -> None:
    from caelo_graph import cli

    out = tmp_path / "out"
    assert cli.main(["odom", str(root / "sequences" / "04"), "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and words in err, err
    assert not out.exists()  # refused before the first frame: nothing computed, nothing written


@pytest.mark.parametrize("value", ["nan", "inf", "-nan"])
def test_a_non_finite_stamp_is_refused_when_the_sequence_opens(kitti_tree, tmp_path: Path, value: str,
                                                               capsys: pytest.CaptureFixture) -> None:
    root = make_tree(kitti_tree, tmp_path / "kitti")
    times = root / "sequences" / "04" / "times.txt"
    lines = times.read_text().split("\n")
    lines[1] = value
    times.write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"times\.txt: value 2 \(the stamp of scan 1\) is .*, not a finite time"):
        KittiSequence(root, "04")
    _odom_one_line(tmp_path, root, capsys, "not a finite time")


@pytest.mark.parametrize("scale", [2.0, 0.5, -1.0])
def test_a_tr_that_is_not_rigid_is_refused_when_the_sequence_opens(kitti_tree, tmp_path: Path, scale: float,
                                                                   capsys: pytest.CaptureFixture) -> None:
    """``Tr`` with its rotation block scaled (or mirrored: det -1) is no rigid transform; KITTI's
    own calibrations (10 digits) and one written to 6 digits still read."""
    root = make_tree(kitti_tree, tmp_path / "kitti")
    calib = root / "sequences" / "04" / "calib.txt"
    Tr = read_calib_tr(calib)
    bad = Tr.copy()
    bad[:3, :3] *= scale
    calib.write_text("Tr: " + " ".join(f"{v:.12e}" for v in bad[:3].ravel()) + "\n")
    with pytest.raises(DatasetError, match=r"calib\.txt: Tr is not a rigid transform"):
        KittiSequence(root, "04")
    _odom_one_line(tmp_path, root, capsys, "Tr is not a rigid transform")
    calib.write_text("Tr: " + " ".join(f"{v:.6f}" for v in Tr[:3].ravel()) + "\n")
    np.testing.assert_allclose(KittiSequence(root, "04").Tr, Tr, atol=1e-6)
    np.testing.assert_array_equal(read_calib_tr(SAMPLE_ROOT / "sequences" / "00" / "calib.txt")[3], [0, 0, 0, 1])


def test_a_packed_scan_is_decompressed_no_further_than_its_header_claims(tmp_path: Path) -> None:
    import lzma

    from caelo_graph.io.kitti import MAX_PACKED_POINTS

    f = tmp_path / "000000.xz"
    f.write_bytes(lzma.compress(b"CGS1" + np.uint32(MAX_PACKED_POINTS + 1).tobytes() + bytes(64)))
    with pytest.raises(DatasetError, match=r"000000\.xz: not a packed scan \(bad header\)"):
        read_velodyne(f)
    f.write_bytes(lzma.compress(b"CGS1" + np.uint32(1).tobytes() + bytes(13 + 1_000_000)))
    with pytest.raises(DatasetError, match=r"000000\.xz: packed scan is truncated"):
        read_velodyne(f)


# -- the KITTI devkit's float32 segment rule, on drives that need no ../shared ---------------------------
def _drive_along_x(x: np.ndarray) -> np.ndarray:
    G = np.tile(np.eye(4), (len(x), 1, 1))
    G[:, 0, 3] = x
    return G


def _last_frames(dist: np.ndarray, threshold_dtype: type) -> np.ndarray:
    """The devkit's last frame of every (first, length) segment: the first frame with
    ``dist > dist[first] + length``, the sum in ``threshold_dtype``; ``len(dist)`` for none."""
    from caelo_graph.evaluation import DEVKIT_LENGTHS_M, DEVKIT_STEP_SIZE

    firsts = np.arange(0, len(dist), DEVKIT_STEP_SIZE)
    thr = dist[firsts].astype(threshold_dtype)[:, None] + np.asarray(DEVKIT_LENGTHS_M, threshold_dtype)[None]
    return np.searchsorted(dist, thr.ravel(), side="right")


def test_devkit_segments_end_on_the_frame_of_its_float32_distances() -> None:
    """Two straight drives, the estimate 1 % too long: the segments (first frame, length, and
    through t_err their last frame) equal the devkit's, emulated in exact float32
    (tests/devkit_reference.py). Each drive is checked to end some segments one frame off under a
    plausible slip, so the test fails on it: 900 m in 0.7 m steps (float64 distances), 110 m in
    0.125 m steps with frame 10 placed 1.5e-6 m off the grid (a float64 threshold
    ``dist[first] + length`` of the float32 distances)."""
    import devkit_reference

    from caelo_graph.evaluation import devkit_errors, trajectory_distances

    grid = 0.125 * np.arange(881)
    grid[10:] += 3 * 2.0**-19  # 0.75 of float32's spacing at 101 m: dist[10] + 100 rounds up
    for x, slip in ((0.7 * np.arange(1287), "float64 distances"), (grid, "float64 threshold")):
        G = _drive_along_x(x)
        P = G.copy()
        P[:, 0, 3] *= 1.01
        ours = devkit_errors(G, P)
        ref = np.array(devkit_reference.calc_sequence_errors(devkit_reference.to_matrices(G),
                                                             devkit_reference.to_matrices(P)))
        assert ours.shape == ref.shape and len(ours) > 0
        np.testing.assert_array_equal(ours[:, [0, 3]], ref[:, [0, 3]])
        np.testing.assert_allclose(ours[:, 2], ref[:, 2], rtol=1e-12)  # a frame off: >= 1.25e-5 m/m
        np.testing.assert_allclose(ours[:, 1], ref[:, 1], atol=1e-9)  # r_err: acos near 1 (no rotation)
        d32 = trajectory_distances(G)
        exact = _last_frames(d32, np.float32)
        if slip == "float64 distances":
            d64 = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(x)))])
            slipped = _last_frames(d64, np.float64)
        else:
            slipped = _last_frames(d32, np.float64)
        differ = (exact < len(G)) & (slipped != exact)
        assert differ.sum() >= 7 and np.all(np.abs(slipped - exact)[differ] == 1), slip
