"""odom --viz FILE.rrd: a Rerun recording with the scan, keypoints, matches, trajectory, keyframes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "caelo_graph.cli"]


@pytest.mark.slow
def test_viz_saves_a_recording_with_every_entity(tmp_path: Path) -> None:
    pytest.importorskip("rerun")  # the dev extra installs rerun-sdk; the runtime does not need it
    rec = tmp_path / "run.rrd"
    res = subprocess.run([*CLI, "odom", "--frames", "0:4", "--no-progress", "--map-voxel", "0",
                          "--out", str(tmp_path / "out"), "--viz", str(rec)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    data = rec.read_bytes()
    assert len(data) > 100_000
    for entity in (b"world/scan", b"world/keypoints", b"world/matches", b"world/trajectory", b"world/keyframes"):
        assert entity in data, entity
    assert (tmp_path / "out" / "poses.txt").is_file()  # the viewer changes nothing else


def test_viz_target_must_be_an_rrd_file(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    res = subprocess.run([*CLI, "odom", "--frames", "0:2", "--no-progress", "--out", str(tmp_path / "out"),
                          "--viz", str(tmp_path / "x.txt")], capture_output=True, text=True, timeout=600)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "give a FILE.rrd" in res.stderr and not (tmp_path / "out").exists()
