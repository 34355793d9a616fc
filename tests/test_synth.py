"""Drives that revisit (synthetic.route loop / reverse) and ``caelo-graph synth``: the KITTI tree it
writes, read back exactly, and its refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph.config import load_config
from caelo_graph.errors import ConfigError, OutputError
from caelo_graph.io.datasets import open_path, open_sequence
from caelo_graph.io.kitti import SYNTHETIC_MARKER, KittiSequence, read_calib_tr
from caelo_graph.io.kitti_export import KITTI_00_TR, check_target, write_kitti_sequence
from caelo_graph.se3 import check_se3
from caelo_graph.sim.routes import LANE_HALF_M
from caelo_graph.sim.synthetic import SyntheticSequence

from test_cli_safety import small_disk  # noqa: F401 - the tmpfs fixture

CLI = [sys.executable, "-m", "caelo_graph.cli"]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=300)


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))


def _check_physical(seq: SyntheticSequence, min_radius_m: float) -> None:
    """Frame 0 at the origin heading +x, level; the sensor's height constant; speeds 3-12 m/s;
    the heading turns no faster than ``min_radius_m`` allows at that speed."""
    gt = seq.gt_poses
    check_se3(gt)
    np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(gt[:, 2, 3], 0.0, atol=1e-9)
    assert np.all(gt[:, 2, 2] > np.cos(np.deg2rad(2.0)))
    speed = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1) * 10.0
    assert speed.min() >= 3.0 - 1e-6 and speed.max() <= 12.0 + 1e-6
    yaw_rate = np.abs(np.diff(_yaw(gt))) * 10.0
    assert np.all(yaw_rate <= speed / min_radius_m + 1e-3)


# ------------------------------------------------------------------ geometry (no ray casting)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_loop_is_closed_and_driven_over_its_start(seed: int) -> None:
    seq = SyntheticSequence(frames=900, seed=seed, route="loop")
    lap = seq.lap_length_m
    assert lap is not None and lap >= 300.0
    # The road is closed: one lap on, the same place, the heading one turn further.
    xy0, yaw0 = seq.path.at(np.array([0.0, 10.0]))
    xy1, yaw1 = seq.path.at(np.array([lap, lap + 10.0]))
    np.testing.assert_allclose(xy1, xy0, atol=1e-9)
    np.testing.assert_allclose(np.abs(yaw1 - yaw0), 2 * np.pi, atol=1e-9)
    _check_physical(seq, 14.5)
    gt = seq.gt_poses
    pos, yaw = gt[:, :2, 3], _yaw(gt)
    s = seq.arc_length_m
    assert s[-1] - lap >= 50.0  # on over the first 50 m of the lap
    second = np.flatnonzero(s >= lap)
    first = np.flatnonzero(s < lap - 60.0)
    # Every frame of the second pass over [start, start + 50 m] is within 1 m of a first-lap frame,
    # in the same heading; the first of them within 1 m of frame 0 itself.
    over = second[s[second] <= lap + 50.0]
    d = np.linalg.norm(pos[over, None] - pos[None, first], axis=-1)
    near = np.argmin(d, axis=1)
    assert d.min(axis=1).max() < 1.0
    assert np.all(np.cos(yaw[over] - yaw[first][near]) > np.cos(np.deg2rad(3.0)))
    assert np.linalg.norm(pos[over[0]]) < 1.0
    # The lap goes round once: the heading turns by 2 pi from frame 0 to the second pass.
    assert abs(abs(yaw[over[0]] - yaw[0]) - 2 * np.pi) < np.deg2rad(5.0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_reverse_drives_back_along_the_opposite_lane(seed: int) -> None:
    seq = SyntheticSequence(frames=900, seed=seed, route="reverse")
    _check_physical(seq, 9.5)  # the turnaround's circle: 10 m
    gt = seq.gt_poses
    pos, yaw = gt[:, :2, 3], _yaw(gt)
    # The street is not straight: the heading changes by > 15 degrees on the way out.
    out = seq.arc_length_m < 100.0
    assert np.rad2deg(np.ptp(yaw[out])) > 15.0
    # Opposite-heading revisits: frames >= 30 s after a frame, within 3 m of it, heading back.
    d = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
    later = np.arange(len(gt))[:, None] - np.arange(len(gt))[None, :] >= 300
    back = np.cos(yaw[:, None] - yaw[None, :]) < np.cos(np.deg2rad(170.0))
    hit = (d < 3.0) & later & back
    revisits = np.flatnonzero(hit.any(axis=1))
    assert len(revisits) >= 100  # >= 10 s of the drive back
    # On the opposite lane: 2 LANE_HALF_M (2.5 m) from the way out, never on it.
    dd = np.where(later & back, d, np.inf)[revisits].min(axis=1)
    assert np.all(dd >= 2 * LANE_HALF_M - 0.1) and np.all(dd < 3.0)
    assert np.median(dd) == pytest.approx(2 * LANE_HALF_M, abs=0.15)


def test_open_route_is_the_default_and_unchanged() -> None:
    a = SyntheticSequence(frames=50, seed=4)
    b = SyntheticSequence(frames=50, seed=4, route="open")
    np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
    assert a.route == "open" and a.lap_length_m is None
    with pytest.raises(ConfigError, match="synthetic.route: 'circle' is not one of open, loop, reverse"):
        SyntheticSequence(frames=5, route="circle")  # type: ignore[arg-type]


def test_route_reaches_the_synthetic_sequence_through_the_config() -> None:
    cfg = load_config(None, ["synthetic.route=reverse", "synthetic.frames=5"])
    seq = open_sequence("synthetic", cfg)
    assert seq.route == "reverse" and len(seq) == 5
    with pytest.raises(ConfigError, match="synthetic.route: 'circle' is not one of"):
        load_config(None, ["synthetic.route=circle"])


@pytest.mark.parametrize("route", ["open", "loop", "reverse"])
def test_no_object_on_the_road(route: str) -> None:
    seq = SyntheticSequence(frames=900, seed=2, route=route)
    sc, path = seq.scene, seq.path
    lap = seq.lap_length_m or float(seq.arc_length_m[-1])
    keep = (path.s >= 0.0) & (path.s <= lap)
    pos = path.xy[keep][::2]  # the whole road (one lap), every 0.5 m, map frame
    rel = pos[:, None, :] - sc.box_center[None, :, :2]
    c, s = np.cos(sc.box_yaw), np.sin(sc.box_yaw)
    u = rel[..., 0] * c + rel[..., 1] * s
    v = -rel[..., 0] * s + rel[..., 1] * c
    du = np.maximum(np.abs(u) - sc.box_half[:, 0], 0.0)
    dv = np.maximum(np.abs(v) - sc.box_half[:, 1], 0.0)
    assert np.hypot(du, dv).min() >= 3.2
    assert (np.linalg.norm(pos[:, None] - sc.cyl_xy[None], axis=-1) - sc.cyl_radius).min() >= 3.2
    assert (np.linalg.norm(pos[:, None] - sc.sph_center[None, :, :2], axis=-1) - sc.sph_radius).min() >= 3.2


@pytest.mark.parametrize("route", ["loop", "reverse"])
def test_revisited_road_is_furnished_once(route: str) -> None:
    """Where a closed route is driven again, nothing stands twice: the parked cars around frame 0
    (the loop's seam) and along the whole road do not overlap each other."""
    seq = SyntheticSequence(frames=50, seed=5, route=route)
    sc = seq.scene
    car = sc.box_kind == 3
    body = car & (sc.box_center[:, 2] < 0.7)  # the lower box of each car
    c = sc.box_center[body, :2]
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c)) * 1e9
    near0 = np.linalg.norm(c, axis=1) < 40.0
    assert near0.sum() >= 3
    # Car bodies are >= 3.8 m long and parked >= 0.8 m apart: centres nearer than that would be
    # cars inside each other (checked near frame 0, on a straight; the inside of a tight corner
    # squeezes them, as on the open drive).
    assert d[near0].min() > 3.8
    # And the scene is the same on every lap: the lap's objects only (a second lap adds none).
    longer = SyntheticSequence(frames=1500, seed=5, route=route)
    np.testing.assert_array_equal(longer.scene.box_center, sc.box_center)


# ------------------------------------------------------------------ the KITTI tree


@pytest.mark.parametrize("route, frames", [("loop", 16), ("reverse", 6), ("open", 6)])
def test_written_tree_reads_back_exactly(tmp_path: Path, route: str, frames: int) -> None:
    seq = SyntheticSequence(frames=frames, seed=1, route=route)
    done: list[int] = []
    res = write_kitti_sequence(seq, tmp_path, "91", info={"route": route, "seed": 1}, on_frame=done.append)
    assert res.frames == frames and done == list(range(frames)) and not res.interrupted
    seq_dir = tmp_path / "sequences" / "91"
    assert sorted(p.name for p in seq_dir.iterdir()) == [SYNTHETIC_MARKER, "calib.txt", "origin.txt", "times.txt",
                                                         "velodyne"]
    np.testing.assert_allclose(np.loadtxt(seq_dir / "origin.txt"), np.eye(4)[:3].ravel(), rtol=0, atol=1e-12)
    assert sorted(p.name for p in (seq_dir / "velodyne").iterdir()) == [f"{i:06d}.bin" for i in range(frames)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses", "sequences"]  # no staging left
    assert sorted(p.name for p in (tmp_path / "sequences").iterdir()) == ["91"]
    marker = json.loads((seq_dir / SYNTHETIC_MARKER).read_text())
    assert marker["route"] == route and marker["frames"] == frames and marker["written_by"] == "caelo-graph synth"
    np.testing.assert_array_equal(read_calib_tr(seq_dir / "calib.txt"), KITTI_00_TR)
    for kitti in (open_sequence("91", load_config(), tmp_path), open_path(seq_dir, load_config())):
        assert isinstance(kitti, KittiSequence) and len(kitti) == frames
        assert kitti.vertical_correction_deg == 0.0 and kitti.synthetic_info["route"] == route
        np.testing.assert_allclose(kitti.gt_poses, seq.gt_poses, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(kitti._stamps, seq.stamps)
    camera = np.loadtxt(tmp_path / "poses" / "91.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(camera, (KITTI_00_TR @ seq.gt_poses @ np.linalg.inv(KITTI_00_TR))[:, :3],
                               rtol=0, atol=1e-9)
    for i in range(frames):
        a, b = kitti[i], seq[i]
        np.testing.assert_array_equal(a.points, b.points.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(a.intensity, b.intensity)
        assert a.stamp == b.stamp
    # An explicit correction still wins: the argument, or a config value other than the default.
    assert open_sequence("91", load_config(), tmp_path, vertical_correction_deg=0.22).vertical_correction_deg == 0.22
    changed = load_config(None, ["data.vertical_correction_deg=0.3"])
    assert open_sequence("91", changed, tmp_path).vertical_correction_deg == 0.3


def test_real_kitti_keeps_its_correction(sample_root: Path) -> None:
    assert open_sequence(None, load_config(), sample_root).vertical_correction_deg == 0.22
    assert KittiSequence(sample_root, "00").synthetic_info is None


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): (p.read_bytes() if p.is_file() else b"") for p in sorted(path.rglob("*"))}


def test_refusals_write_nothing(tmp_path: Path) -> None:
    seq = SyntheticSequence(frames=2, seed=0, route="loop")
    user = tmp_path / "sequences" / "91"
    user.mkdir(parents=True)
    (user / "mine.txt").write_text("user data")
    before = _tree(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(OutputError, match="not written by caelo-graph synth"):
            write_kitti_sequence(seq, tmp_path, "91", overwrite=overwrite)
        assert _tree(tmp_path) == before
    # A pose file of its own (no sequence written by synth) is not overwritten either.
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "93.txt").write_text("user poses\n")
    before = _tree(tmp_path)
    with pytest.raises(OutputError, match="93.txt: exists"):
        write_kitti_sequence(seq, tmp_path, "93", overwrite=True)
    assert _tree(tmp_path) == before
    for bad in ("synthetic", "../x", "a/b", ""):
        with pytest.raises(ConfigError, match="--name"):
            check_target(tmp_path, bad)
    # An empty folder is fine.
    (tmp_path / "sequences" / "94").mkdir()
    write_kitti_sequence(seq, tmp_path, "94")
    assert len(KittiSequence(tmp_path, "94")) == 2


def test_overwrite_replaces_only_what_synth_wrote(tmp_path: Path) -> None:
    write_kitti_sequence(SyntheticSequence(frames=3, seed=0, route="loop"), tmp_path, "91")
    with pytest.raises(OutputError, match="--overwrite replaces it"):
        write_kitti_sequence(SyntheticSequence(frames=2, seed=1, route="loop"), tmp_path, "91")
    new = SyntheticSequence(frames=2, seed=1, route="loop")
    write_kitti_sequence(new, tmp_path, "91", overwrite=True)
    back = KittiSequence(tmp_path, "91")
    assert len(back) == 2
    np.testing.assert_allclose(back.gt_poses, new.gt_poses, rtol=0, atol=1e-9)
    assert sorted(p.name for p in (tmp_path / "sequences").iterdir()) == ["91"]


class _Failing:
    """A drive whose third scan fails (a crash while writing)."""

    def __init__(self, seq: SyntheticSequence) -> None:
        self.seq, self.gt_poses, self.stamps = seq, seq.gt_poses, seq.stamps

    def __len__(self) -> int:
        return len(self.seq)

    def __getitem__(self, i: int):
        if i == 2:
            raise KeyboardInterrupt
        return self.seq[i]


def test_stop_or_failure_leaves_nothing(tmp_path: Path) -> None:
    seq = SyntheticSequence(frames=5, seed=0, route="reverse")
    root = tmp_path / "root"
    res = write_kitti_sequence(seq, root, "92", should_stop=lambda: True)
    assert res.interrupted and res.sequence_dir is None and not root.exists()
    with pytest.raises(KeyboardInterrupt):
        write_kitti_sequence(_Failing(seq), root, "92")
    assert not root.exists()
    # Into an existing root: the folders made for it go again, the root and its files stay.
    root.mkdir()
    (root / "keep.txt").write_text("x")
    with pytest.raises(KeyboardInterrupt):
        write_kitti_sequence(_Failing(seq), root, "92")
    assert sorted(p.name for p in root.iterdir()) == ["keep.txt"]


# ------------------------------------------------------------------ the command


def test_synth_help() -> None:
    res = run_cli("synth", "--help")
    assert res.returncode == 0
    for words in ("--out ROOT", "--name SS", "--frames N", "--set KEY=VALUE", "--overwrite", "--no-progress",
                  "sequences/SS/velodyne", "poses/SS.txt"):
        assert words in res.stdout, words
    assert "synth" in run_cli("--help").stdout


def test_synth_command_writes_the_layout(tmp_path: Path) -> None:
    res = run_cli("synth", "--out", str(tmp_path), "--frames", "3", "--set", "synthetic.route=reverse",
                  "--set", "synthetic.seed=2")
    assert res.returncode == 0, res.stderr
    assert "synth:" in res.stderr and "3/3" in res.stderr  # the progress bar
    seq_dir = tmp_path / "sequences" / "92"  # reverse's default name
    assert (tmp_path / "poses" / "92.txt").is_file() and len(list((seq_dir / "velodyne").iterdir())) == 3
    marker = json.loads((seq_dir / SYNTHETIC_MARKER).read_text())
    assert (marker["route"], marker["seed"], marker["frames"]) == ("reverse", 2, 3)
    assert "--kitti-root" in res.stdout
    again = run_cli("synth", "--out", str(tmp_path), "--frames", "2", "--set", "synthetic.route=reverse",
                    "--no-progress")
    assert again.returncode == 2 and "--overwrite replaces it" in again.stderr
    assert len(list((seq_dir / "velodyne").iterdir())) == 3
    ok = run_cli("synth", "--out", str(tmp_path), "--frames", "2", "--set", "synthetic.route=reverse",
                 "--no-progress", "--overwrite")
    assert ok.returncode == 0 and ok.stderr.count("\n") == 1  # the summary line only: no bar
    assert len(list((seq_dir / "velodyne").iterdir())) == 2


@pytest.mark.parametrize("args, words", [
    (["--set", "synthetic.route=circle"], "config synthetic.route: 'circle' is not one of open, loop, reverse"),
    (["--set", "synthetic.seed=-1"], "config synthetic.seed: -1 must be >= 0"),
    (["--set", "matching.seed=1"], "--set matching.seed: synth takes synthetic.* keys only"),
    (["--frames", "0"], "--frames: 0 must be > 0"),
    (["--frames", "1:5"], "--frames: cannot read '1:5' as int"),
    (["--name", "synthetic"], "--name: 'synthetic'"),
])
def test_bad_synth_input_is_one_line_error(tmp_path: Path, args: list[str], words: str) -> None:
    out = tmp_path / "out"
    res = run_cli("synth", "--out", str(out), *args)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], res.stderr
    assert not out.exists()


def test_overwrite_keeps_the_users_files_in_the_sequence(tmp_path: Path) -> None:
    write_kitti_sequence(SyntheticSequence(frames=3, seed=0, route="loop"), tmp_path, "91")
    seq_dir = tmp_path / "sequences" / "91"
    (seq_dir / "notes.txt").write_text("my notes")
    (seq_dir / "labels").mkdir()
    (seq_dir / "labels" / "000000.label").write_bytes(b"\x01\x02")
    new = SyntheticSequence(frames=2, seed=1, route="loop")
    write_kitti_sequence(new, tmp_path, "91", overwrite=True)
    assert (seq_dir / "notes.txt").read_text() == "my notes"
    assert (seq_dir / "labels" / "000000.label").read_bytes() == b"\x01\x02"
    back = KittiSequence(tmp_path, "91")
    assert len(back) == 2 and sorted(p.name for p in (seq_dir / "velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    np.testing.assert_allclose(back.gt_poses, new.gt_poses, rtol=0, atol=1e-9)
    assert sorted(p.name for p in (tmp_path / "sequences").iterdir()) == ["91"]  # no staging left


def test_overwrite_refuses_a_users_file_among_the_scans(tmp_path: Path) -> None:
    write_kitti_sequence(SyntheticSequence(frames=2, seed=0, route="loop"), tmp_path, "91")
    (tmp_path / "sequences" / "91" / "velodyne" / "mine.bin").write_bytes(b"mine")
    before = _tree(tmp_path)
    with pytest.raises(OutputError, match="velodyne holds files caelo-graph synth did not write"):
        write_kitti_sequence(SyntheticSequence(frames=2, seed=1, route="loop"), tmp_path, "91", overwrite=True)
    assert _tree(tmp_path) == before


def test_full_disk_during_synth_is_one_line_and_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from caelo_graph.io import kitti_export

    real = kitti_export.write_scan

    def full(path: Path, rec: np.ndarray) -> None:
        if path.name == "000001.bin":
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, rec)

    monkeypatch.setattr(kitti_export, "write_scan", full)
    with pytest.raises(OutputError, match=r"scan 1: cannot write \(No space left on device\); nothing written"):
        write_kitti_sequence(SyntheticSequence(frames=3, seed=0, route="loop"), tmp_path / "root", "91")
    assert not (tmp_path / "root").exists()


def test_synth_checks_the_free_space_before_writing(small_disk) -> None:  # noqa: ANN001
    disk = small_disk(2 << 20)  # 2 MB: about one scan
    res = run_cli("synth", "--out", str(disk / "root"), "--frames", "3", "--no-progress")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "free" in lines[0] and "3 scans need about" in lines[0], res.stderr
    assert sorted(p.name for p in disk.iterdir()) == []


@pytest.mark.parametrize("frames", ["99999999999", "100001"])
def test_synth_frames_have_an_upper_bound(tmp_path: Path, frames: str) -> None:
    out = tmp_path / "out"
    res = run_cli("synth", "--out", str(out), "--frames", frames)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "at most 100000 frames" in lines[0], res.stderr
    assert not out.exists()
