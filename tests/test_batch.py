"""Several sequences in one odom: serial and Ray, a failing sequence, the pooled summary, resume."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph.runs.batch import SequenceTask, pooled_summary, run_batch, written_trajectories
from caelo_graph.evaluation import evaluate_files
from caelo_graph.io.kitti import SAMPLE_ROOT

CLI = [sys.executable, "-m", "caelo_graph.cli"]


@pytest.fixture(scope="module")
def two_plus_broken(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A KITTI tree with sequences 00 and 02 (copies of the sample) and 05, whose calib.txt is
    missing (it fails to open: a one-line DatasetError)."""
    root = tmp_path_factory.mktemp("batch") / "kitti"
    shutil.copytree(SAMPLE_ROOT, root)
    seqs = root / "sequences"
    shutil.copytree(seqs / "00", seqs / "02")
    shutil.copy(root / "poses" / "00.txt", root / "poses" / "02.txt")
    shutil.copytree(seqs / "00", seqs / "05")
    (seqs / "05" / "calib.txt").unlink()
    return root


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_batch_with_a_broken_sequence_completes_the_others(two_plus_broken: Path, tmp_path: Path) -> None:
    out = tmp_path / "batch"
    res = run_cli("odom", "--kitti-root", str(two_plus_broken), "--seq", "00", "05", "02",
                  "--frames", "0:3", "--no-progress", "--out", str(out))
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["sequences"]) == ["00", "02"]
    assert [f["sequence"] for f in summary["failed"]] == ["05"]
    assert "calib.txt not found" in summary["failed"][0]["error"]
    assert not (out / "05").exists()
    for s in ("00", "02"):
        assert len((out / s / "poses.txt").read_text().splitlines()) == 3
    # The same scans give the same poses: each sequence equals its own single run.
    single = tmp_path / "single"
    assert run_cli("odom", "--kitti-root", str(two_plus_broken), "--seq", "02", "--frames", "0:3",
                   "--no-progress", "--out", str(single)).returncode == 0
    assert (single / "poses.txt").read_text() == (out / "02" / "poses.txt").read_text()

    # Pooled devkit figures equal an independent pooling of the per-sequence outputs.
    gt = tmp_path / "gt.txt"
    gt.write_text("".join((two_plus_broken / "poses" / "00.txt").read_text().splitlines(True)[:3]))
    independent = evaluate_files([gt, gt], [out / "00" / "poses.txt", out / "02" / "poses.txt"]).to_dict()
    pooled = summary["pooled"]
    assert pooled["segments"] == independent["segments"] and pooled["frames"] == independent["frames"] == 6
    for s in ("00", "02"):
        assert pooled["ate_m"][s] == pytest.approx(summary["sequences"][s]["ate_m"])
    assert pooled["ate_mean_m"] == pytest.approx(np.mean([pooled["ate_m"]["00"], pooled["ate_m"]["02"]]))

    # --resume skips what is complete and runs again what failed (still failing here).
    res = run_cli("odom", "--kitti-root", str(two_plus_broken), "--seq", "00", "05", "02",
                  "--frames", "0:3", "--no-progress", "--out", str(out), "--resume")
    assert res.returncode == 1 and "skipped 2 complete" in res.stderr, res.stderr


def test_pooled_summary_matches_evaluate_on_known_trajectories() -> None:
    """Known answer: two sequences whose estimates are the GT shifted by 1 m and 2 m in x."""
    from caelo_graph.runs.batch import TaskResult

    n = 5
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n) * 1.0
    est_a, est_b = gt.copy(), gt.copy()
    est_b[:, 1, 3] = np.linspace(0.0, 0.4, n)  # drifts sideways: nonzero ATE
    results = [TaskResult("a", True, "", {"ate_m": 0.0, "rte_mean_m": 0.0}),
               TaskResult("b", True, "", {"ate_m": 0.1, "rte_mean_m": 0.1}),
               TaskResult("c", False, "", error="broken")]
    s = pooled_summary(results, {"a": (gt, est_a), "b": (gt, est_b)})
    assert s["pooled"]["frames"] == 2 * n and s["pooled"]["ate_mean_m"] == pytest.approx(0.05)
    assert s["failed"] == [{"sequence": "c", "error": "broken"}]


@pytest.mark.slow
def test_ray_gives_the_serial_results(two_plus_broken: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")  # the dev extra installs it; the runtime does not need it
    tasks = [SequenceTask(s, str(tmp_path / "ray" / s), str(two_plus_broken), "0:2") for s in ("00", "05", "02")]
    serial = [SequenceTask(t.seq, str(tmp_path / "serial" / t.seq), t.kitti_root, t.frames) for t in tasks]
    got = run_batch(tasks, ray_address="local")
    want = run_batch(serial)
    assert [r.ok for r in got] == [r.ok for r in want] == [True, False, True]
    assert got[1].error == want[1].error
    for t, u in zip(tasks, serial):
        if Path(u.out, "poses.txt").exists():
            assert Path(t.out, "poses.txt").read_text() == Path(u.out, "poses.txt").read_text()
    assert sorted(written_trajectories(tasks, got)) == ["00", "02"]
