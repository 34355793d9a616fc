"""The wheel works alone: built from the checkout, installed into an empty folder, run from
another one (offline: no build isolation, no dependencies fetched, no index)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _pip(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    return subprocess.run([sys.executable, "-m", "pip", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow
def test_wheel_runs_odom_with_a_bundled_config_from_another_folder(tmp_path: Path) -> None:
    # A copy of what the wheel is built from, so the build leaves nothing in the checkout.
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "caelo_graph", src / "caelo_graph",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc"))
    dist = tmp_path / "dist"
    res = _pip("wheel", ".", "--no-deps", "--no-build-isolation", "-w", str(dist), cwd=src)
    assert res.returncode == 0, res.stdout + res.stderr
    (wheel,) = dist.glob("caelo_graph-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"caelo_graph/configs/default.yaml", "caelo_graph/configs/fast.yaml"} <= names
    assert any(n.startswith("caelo_graph/data/kitti_sample/sequences/00/velodyne/") for n in names)

    target = tmp_path / "target"
    res = _pip("install", "--no-deps", "--target", str(target), str(wheel), cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(target)}
    env.pop("CAELO_KITTI_ROOT", None)
    where = subprocess.run([sys.executable, "-c", "import caelo_graph; print(caelo_graph.__file__)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, check=True)
    assert Path(where.stdout.strip()).is_relative_to(target)  # the wheel's copy, not the checkout
    out = elsewhere / "run"
    res = subprocess.run(
        [sys.executable, "-m", "caelo_graph.cli", "odom", "--config", "fast", "--frames", "0:3",
         "--out", str(out), "--no-progress"],
        cwd=elsewhere, env=env, capture_output=True, text=True, timeout=900,
    )
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 3 and m["keypoints_per_frame"]["max"] <= 256  # fast.yaml's bound
    assert str(target) in (out / "config.yaml").read_text()  # the weights came from the wheel
