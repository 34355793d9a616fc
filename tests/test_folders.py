"""Folders of scans (.bin, .pcd and .ply written by Open3D, .npy written by numpy) read in natural
order give the KITTI reader's scans; guessing the dataloader from a PATH; bad folders are one-line
errors. (The odometry runs on such folders are in test_outputs.py.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from caelo_graph.config import load_config
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.io.datasets import guess_dataloader, open_path
from caelo_graph.io.folders import FolderSequence
from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence


def kitti_scans(n: int = 3) -> list:
    return list(KittiSequence(SAMPLE_ROOT, "00", frames=slice(0, n), vertical_correction_deg=0.0))


def write_folder(folder: Path, ext: str, scans: list, names: list[str] | None = None, intensity: bool = True) -> Path:
    """Write ``scans`` as ``folder/<name>.<ext>``: .pcd/.ply with Open3D's tensor writer (positions
    float32 and an 'intensity' attribute), .bin as KITTI float32 x 4, .npy with numpy."""
    import open3d as o3d

    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"{k:06d}" for k in range(len(scans))]
    for name, s in zip(names, scans):
        xyzr = np.concatenate([s.points.astype(np.float32), s.intensity[:, None]], axis=1)
        path = folder / f"{name}.{ext}"
        if ext == "bin":
            xyzr.astype(np.float32).tofile(path)
        elif ext == "npy":
            np.save(path, xyzr)
        else:
            cloud = o3d.t.geometry.PointCloud()
            cloud.point["positions"] = o3d.core.Tensor(xyzr[:, :3])
            if intensity:
                cloud.point["intensity"] = o3d.core.Tensor(xyzr[:, 3:4])
            assert o3d.t.io.write_point_cloud(str(path), cloud)
    return folder


@pytest.fixture(scope="module")
def scans() -> list:
    return kitti_scans(3)


@pytest.mark.parametrize("ext", ["bin", "pcd", "ply", "npy"])
def test_folder_scans_equal_the_kitti_reader(tmp_path: Path, scans: list, ext: str) -> None:
    folder = write_folder(tmp_path / ext, ext, scans)
    assert guess_dataloader(folder) == "folder"
    seq = open_path(folder, load_config())  # vertical correction: 0 for a folder by default
    assert len(seq) == 3 and seq.gt_poses is None and seq.vertical_correction_deg == 0.0
    for a, b in zip(seq, scans):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.intensity, b.intensity)
        assert a.stamp == pytest.approx(a.index / 10)


def test_pcd_without_intensity_gives_zeros(tmp_path: Path, scans: list) -> None:
    folder = write_folder(tmp_path / "plain", "pcd", scans[:1], intensity=False)
    s = FolderSequence(folder)[0]
    np.testing.assert_array_equal(s.points, scans[0].points)
    assert s.intensity.dtype == np.float32 and not s.intensity.any()


def test_natural_order_and_frames(tmp_path: Path, scans: list) -> None:
    """scan_2 before scan_10, whatever the text order says; --frames slices that order."""
    s3 = kitti_scans(3)
    folder = write_folder(tmp_path / "nat", "npy", s3, names=["scan_10", "scan_2", "scan_1"])
    seq = FolderSequence(folder)
    assert [p.name for p in seq.files] == ["scan_1.npy", "scan_2.npy", "scan_10.npy"]
    np.testing.assert_array_equal(seq[0].points, s3[2].points)  # scan_1 holds the third scan
    assert len(FolderSequence(folder, frames=slice(1, None))) == 2
    with pytest.raises(DatasetError, match="selects no scans"):
        FolderSequence(folder, frames=slice(5, 9))
    with pytest.raises(ConfigError, match="step must not be 0"):
        FolderSequence(folder, frames=slice(None, None, 0))


def test_unreadable_file_is_a_flagged_empty_scan(tmp_path: Path, scans: list) -> None:
    folder = write_folder(tmp_path / "bad", "pcd", scans[:2])
    (folder / "000001.pcd").write_bytes(b"garbage, not a PCD")
    seq = FolderSequence(folder)
    assert seq[1].flags == ("unreadable",) and len(seq[1].points) == 0
    assert seq[0].flags == ()


def test_bad_folders_are_one_line_errors(tmp_path: Path, scans: list) -> None:
    mixed = write_folder(tmp_path / "mixed", "pcd", scans[:1])
    write_folder(mixed, "ply", scans[:2])
    with pytest.raises(DatasetError, match=r"several kinds of scan files \(1 .pcd, 2 .ply\)"):
        FolderSequence(mixed)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a KITTI tree, a bag or a folder"):
        guess_dataloader(tmp_path / "empty")
    with pytest.raises(DatasetError, match="no .bin/.pcd/.ply/.npy scan files"):
        open_path(tmp_path / "empty", load_config(), "folder")
    np.save(tmp_path / "flat.npy", np.zeros(5))
    folder = tmp_path / "flat"
    folder.mkdir()
    (tmp_path / "flat.npy").rename(folder / "0.npy")
    assert FolderSequence(folder)[0].flags == ("unreadable",)


def test_kitti_paths_are_guessed_with_kitti_vertical_correction() -> None:
    seq_dir = SAMPLE_ROOT / "sequences" / "00"
    for p in (SAMPLE_ROOT, seq_dir, seq_dir / "velodyne"):
        assert guess_dataloader(p) == "kitti"
        seq = open_path(p, load_config())
        assert isinstance(seq, KittiSequence) and seq.name == "00" and len(seq) == 20
        assert seq.vertical_correction_deg == 0.22  # KITTI's fix stays on for KITTI trees
        assert seq.gt_poses is not None
    with pytest.raises(ConfigError, match="differs from the sequence folder"):
        open_path(seq_dir, load_config(), seq="01")
    # read as a plain folder, the same .xz scans are not known: .xz is KITTI-only
    with pytest.raises(DatasetError, match="no .bin/.pcd/.ply/.npy scan files"):
        open_path(seq_dir / "velodyne", load_config(), "folder")


def test_readers_fill_scan_ring(tmp_path: Path, scans: list) -> None:
    """A ring field (.pcd/.ply written by Open3D, a structured .npy, a PointCloud2 'ring') fills
    Scan.ring, in step with the points where non-finite ones are dropped; none without one."""
    import open3d as o3d

    s = scans[0]
    ring = (np.arange(len(s.points)) % 64).astype(np.uint16)
    pts = s.points.astype(np.float32)
    pts[[5, 17]] = np.nan  # dropped by the reader, with their ring ids
    keep = np.isfinite(pts).all(axis=1)
    for ext in ("pcd", "ply"):
        cloud = o3d.t.geometry.PointCloud()
        cloud.point["positions"] = o3d.core.Tensor(pts)
        cloud.point["intensity"] = o3d.core.Tensor(s.intensity[:, None])
        cloud.point["ring"] = o3d.core.Tensor(ring[:, None])
        (tmp_path / ext).mkdir()
        assert o3d.t.io.write_point_cloud(str(tmp_path / ext / f"000000.{ext}"), cloud)
        got = FolderSequence(tmp_path / ext)[0]
        assert got.ring.dtype == np.int32 and len(got.ring) == len(got.points) == keep.sum()
        np.testing.assert_array_equal(got.ring, ring[keep])
        np.testing.assert_array_equal(got.points, pts[keep].astype(np.float64))
    rec = np.zeros(len(pts), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2")])
    rec["x"], rec["y"], rec["z"], rec["ring"] = pts[:, 0], pts[:, 1], pts[:, 2], ring
    (tmp_path / "npy").mkdir()
    np.save(tmp_path / "npy" / "0.npy", rec)
    np.testing.assert_array_equal(FolderSequence(tmp_path / "npy")[0].ring, ring[keep])
    assert FolderSequence(write_folder(tmp_path / "plain", "pcd", scans[:1]))[0].ring is None


def test_bag_ring_fills_scan_ring(tmp_path: Path, scans: list) -> None:
    from test_bags import ring_of, write_bag

    from caelo_graph.io.bags import BagSequence

    seq = BagSequence(write_bag(tmp_path / "bag", "mcap", scans[:1]))
    got = seq[0]
    assert got.ring.dtype == np.int32
    np.testing.assert_array_equal(got.ring, ring_of(got.points.astype(np.float32)))  # as written


def test_no_output_inside_a_scan_folder(tmp_path: Path, scans: list, capsys: pytest.CaptureFixture) -> None:
    from caelo_graph import cli

    folder = write_folder(tmp_path / "scans", "bin", scans[:2])
    before = sorted(p.name for p in folder.iterdir())
    assert cli.main(["odom", str(folder), "--no-progress", "--out", str(folder / "run")]) == 2
    assert sorted(p.name for p in folder.iterdir()) == before
    assert "inside the data of this run" in capsys.readouterr().err
