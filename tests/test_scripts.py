"""Smoke tests of the scripts that stay in ``scripts/`` (benchmarks and one-off tools): each starts,
and each runs to the end on 2-3 frames (or a tiny chain) and writes what it says it writes.

Light on purpose; the figures themselves are benchmark output. The peers moved into the package
(``caelo_graph.runs.baselines``, tested in ``test_baselines.py``); ``import_keras_weights.py`` is run by
``test_keras_port.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
STAYING = ["bench", "bench_backend", "bench_description", "bench_deskew", "bench_icp", "bench_io", "bench_sensors",
           "bench_memory", "bench_loops_and_rings",
           "eval_loops", "eval_reloc", "import_keras_weights", "make_sample", "memory_scale", "speed_accuracy"]


def run_script(name: str, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, str(SCRIPTS / f"{name}.py"), *args], check=False,
                         capture_output=True, text=True, timeout=600, cwd=cwd)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    return res


def test_scripts_folder_holds_only_the_tested_scripts() -> None:
    assert sorted(p.stem for p in SCRIPTS.glob("*.py")) == sorted(STAYING)


def test_no_script_edits_sys_path() -> None:
    for p in SCRIPTS.glob("*.py"):
        assert "sys.path" not in p.read_text(), p.name


@pytest.mark.slow
@pytest.mark.parametrize("script", STAYING)
def test_help(script: str) -> None:
    out = run_script(script, "--help")
    assert out.stdout.startswith("usage:")


@pytest.mark.parametrize("script", ["bench", "memory_scale"])
def test_help_shares_the_data_options(script: str) -> None:
    out = run_script(script, "--help")
    assert "--set" in out.stdout and "--frames" in out.stdout and "--seq" in out.stdout


@pytest.mark.slow
def test_bench_on_three_frames(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    res = run_script("bench", "--frames", "0:3", "--synthetic-frames", "0", "--max-gap", "1",
                     "--split-frames", "1", "--threads", "1", "--json", str(out))
    d = json.loads(out.read_text())
    (name, ds), = d["datasets"].items()
    assert name == "00" and ds["frames"] == 3
    assert ds["ours"]["frames_per_second"] > 0 and ds["ours"]["metrics"]["frames"] == 3
    assert ds["kiss_icp"]["frames_per_second"] > 0 and ds["kiss_icp"]["metrics"]["frames"] == 3
    assert ds["ours_match"]["pairs"] == 2 and ds["fpfh_ransac"]["pairs"] == 2
    assert "fps_ours_over_kiss" in ds["ratios"]
    assert "KISS-ICP" in res.stdout and "FPFH+RANSAC" in res.stdout


@pytest.mark.slow
def test_memory_scale_on_three_frames(tmp_path: Path) -> None:
    out = tmp_path / "mem.json"
    res = run_script("memory_scale", "--frames", "3", "--every", "1", "--mark", "2", "--json", str(out))
    d = json.loads(out.read_text())
    assert d["sequence"] == "synthetic" and d["frames"] == 3 and len(d["progress"]) == 3
    assert d["at_mark"]["frames"] == 2 and d["after_backend"]["peak_rss_mb"] > 0
    assert "after 3 frames" in res.stdout


def test_bench_backend_on_a_short_chain(tmp_path: Path) -> None:
    out = tmp_path / "backend.json"
    run_script("bench_backend", "--frames", "30", "--keyframe-every", "8", "--json", str(out))
    d = json.loads(out.read_text())
    assert d["frames"] == 30 and d["keyframe_edges"] > 0
    # iSAM2 fed frame by frame ends where the batch solve does (a sanity check, not a figure)
    assert d["isam2_vs_batch_max_m"] < 0.05


@pytest.mark.slow
def test_bench_io_on_two_scans_and_a_three_frame_map(tmp_path: Path) -> None:
    out = tmp_path / "io.json"
    res = run_script("bench_io", "--scans", "2", "--repeats", "1", "--map-frames", "3", "--json", str(out))
    d = json.loads(out.read_text())
    assert d["map"]["frames"] == 3 and d["map"]["voxels"] > 0 and d["map"]["peak_rss_mb"] > 0
    formats = d["reading"]["formats"]
    assert d["reading"]["scans"] == 2 and set(formats) >= {"bin", "npy", "pcd binary", "pcd ascii", "ply binary",
                                                           "ply ascii"}
    assert all(f["scan_ms"] > 0 for f in formats.values())
    assert formats["pcd binary"]["fast_ms"] > 0 and formats["ply ascii"]["open3d_ms"] > 0
    assert "pcd compressed" in res.stdout and "synthetic drive" in res.stdout


@pytest.fixture(scope="module")
def bin_tree(kitti_tree) -> Path:
    """The sample's first 3 scans (KITTI 00 frames 16-18) as a plain KITTI tree of .bin files (the scripts read .bin)."""
    return kitti_tree(frames=3, as_bin=True)


@pytest.mark.slow
def test_bench_description_on_one_scan(bin_tree: Path) -> None:
    res = run_script("bench_description", "--kitti-root", str(bin_tree), "--seq", "00",
                     "--frame", "16", "--keypoints", "64", "--threads", "1", "--repeats", "1", "--skip-dense")
    assert "64 keypoints" in res.stdout and "patches" in res.stdout


@pytest.mark.slow
def test_make_sample_on_three_frames(bin_tree: Path, tmp_path: Path) -> None:
    from caelo_graph.io.kitti import KittiSequence

    out = tmp_path / "sample"
    run_script("make_sample", "--kitti-root", str(bin_tree), "--seq", "00", "--frames", "0:3",
               "--out", str(out))
    seq = KittiSequence(out, "00", vertical_correction_deg=0.0)
    assert len(seq) == 3 and seq.gt_poses.shape == (3, 4, 4)
    assert len(seq[2].points) > 1000


@pytest.mark.slow
def test_speed_accuracy_script_runs_on_two_frames(tmp_path: Path, sample_root: Path) -> None:
    out = tmp_path / "curve.png"
    res = subprocess.run(
        [sys.executable, str(SCRIPTS / "speed_accuracy.py"), "--kitti-root", str(sample_root), "--keypoints", "128",
         "--seqs", "00", "--speed-seq", "00", "--speed-frames", "0:3", "--repeats", "1", "--plot", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0, res.stderr
    row = [ln.split() for ln in res.stdout.splitlines() if ln.strip().startswith("128")]
    assert len(row) == 1 and float(row[0][1]) > 0 and out.stat().st_size > 1000


@pytest.mark.slow
def test_eval_loops_on_a_short_loop_drive(tmp_path: Path) -> None:
    """30 frames of the loop route (no revisit yet) and the bundled sample: the table, the JSON and
    the figure; KISS-SLAM reported as not run when its executable is absent."""
    out = tmp_path / "eval"
    res = run_script("eval_loops", "--out", str(out), "--drives", "loop", "--frames", "30",
                     "--kiss-slam", str(tmp_path / "no-such-kiss-slam"), cwd=tmp_path)
    report = json.loads((out / "eval_loops.json").read_text())
    loop = report["drives"]["loop"]
    assert loop["accepted"] == 0 and loop["ate_loops_m"] == pytest.approx(loop["ate_no_loops_m"])
    assert "note" in loop["kiss_slam"] and report["kitti"]["00"]["accepted"] == 0
    assert (out / "eval_loops.png").stat().st_size > 10_000
    assert "ATE no loops" in res.stdout


@pytest.mark.slow
def test_bench_loops_and_rings_on_two_frames(tmp_path: Path, sample_root: Path) -> None:
    """Both modes as whole odom processes: two sample frames with and without --loops, and two
    yawed copies of one simulated 64-beam scan (ring inferred) beside the sample."""
    from caelo_graph.sim.synthetic import SyntheticSequence

    scan = next(iter(SyntheticSequence(frames=1)))
    np.save(tmp_path / "scan.npy", np.c_[scan.points, np.zeros(len(scan.points))])
    data = ["--", "--kitti-root", str(sample_root), "--seq", "00", "--frames", "0:2"]
    out = tmp_path / "loops.json"
    res = run_script("bench_loops_and_rings", "loops", "--rounds", "1", "--json", str(out), *data)
    d = json.loads(out.read_text())
    assert [r["label"] for r in d["rows"]] == ["no_loops", "loops"] and all(r["frames"] == 2 for r in d["rows"])
    assert "loops" in d["rows"][1]["stages_ms"] and "loops" not in d["rows"][0]["stages_ms"]
    assert d["summary"]["fps_ratio"] > 0 and "loops cost" in res.stdout
    out = tmp_path / "ring.json"
    run_script("bench_loops_and_rings", "ring", "--scan", str(tmp_path / "scan.npy"), "--frames", "2",
               "--rounds", "1", "--json", str(out), *data)
    d = json.loads(out.read_text())
    ring, ref = d["rows"]
    assert ring["ring"]["beams"] == 64 and ring["frames"] == 2 and ref["label"] == "reference"
    assert d["points"] == len(scan.points) and d["summary"]["ring"]["fps_median"] > 0


def _fake_kitti(kitti_tree, root: Path, frames: int = 4) -> None:
    """``frames`` scans of 50 random points, identity Tr and poses."""
    rng = np.random.default_rng(15)
    kitti_tree(root, scans=[np.c_[rng.normal(scale=10.0, size=(50, 3)), rng.random(50)] for _ in range(frames)])


def test_make_sample_keeps_what_it_did_not_create(kitti_tree, tmp_path: Path) -> None:
    kitti, out = tmp_path / "kitti", tmp_path / "sample"
    _fake_kitti(kitti_tree, kitti)
    out.mkdir()
    (out / "LICENSE-KITTI.md").write_text("licence\n")
    (out / "README.md").write_text("readme\n")
    (out / "notes.txt").write_text("mine\n")
    (out / "sequences" / "00" / "velodyne").mkdir(parents=True)
    (out / "sequences" / "00" / "velodyne" / "000099.xz").write_bytes(b"stale")
    cmd = [sys.executable, str(SCRIPTS / "make_sample.py"), "--kitti-root", str(kitti),
           "--frames", "1:3", "--out", str(out)]
    for _ in range(2):  # a rebuild too
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=120)
        assert (out / "LICENSE-KITTI.md").read_text() == "licence\n"
        assert (out / "README.md").read_text() == "readme\n"
        assert (out / "notes.txt").read_text() == "mine\n"
        xz = sorted(p.name for p in (out / "sequences" / "00" / "velodyne").iterdir())
        assert xz == ["000001.xz", "000002.xz"]
        assert len((out / "poses" / "00.txt").read_text().splitlines()) == 2
        assert len((out / "sequences" / "00" / "times.txt").read_text().split()) == 2
    assert not list(tmp_path.glob("**/.sample.*"))


def test_make_sample_writes_the_licence_into_a_new_folder(kitti_tree, tmp_path: Path) -> None:
    kitti, out = tmp_path / "kitti", tmp_path / "new_sample"
    _fake_kitti(kitti_tree, kitti)
    subprocess.run(
        [sys.executable, str(SCRIPTS / "make_sample.py"), "--kitti-root", str(kitti),
         "--frames", "0:2", "--out", str(out)],
        check=True, capture_output=True, text=True, timeout=120,
    )
    text = (out / "LICENSE-KITTI.md").read_text()
    assert "CC BY-NC-SA 3.0" in text and "Geiger2012CVPR" in text
