"""Start-up of a one-frame run: imports stay lazy.

A one-frame ``caelo-graph odom`` needs matplotlib (trajectory.png) and the CAEs, which on the CPU
run in numpy (models/numpy_inference.py). It must not load torch (~1 s and ~190 MiB: only
training, the Table 2 encoder and CUDA use it), Open3D (only the keyframe ICP uses it; the ground
extraction is numpy), numba (the kernels start with a run's second scan) or gtsam (the graph back
end; the default is backward). Checked in a fresh process through ``sys.modules``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from caelo_graph.io.kitti import SAMPLE_ROOT

#: Loaded only where used; a one-frame run uses none of them.
NOT_LOADED = ("open3d", "numba", "gtsam", "torch", "matplotlib.pyplot")
#: What a one-frame run does load (so that the check above is not vacuous).
LOADED = ("matplotlib.figure", "caelo_graph.frontend.icp", "caelo_graph.frontend.description",
          "caelo_graph.models.numpy_inference")

# The modules are listed by an atexit handler: it runs last, also if the command ends the process
# without the interpreter's teardown.
_RUN = """
import atexit, json, runpy, sys
def modules():
    print("MODULES " + json.dumps(sorted(sys.modules)), flush=True)
atexit.register(modules)
runpy.run_module("caelo_graph.cli", run_name="__main__", alter_sys=True)
"""


def _modules(stdout: str) -> set[str]:
    line = next(x for x in stdout.splitlines() if x.startswith("MODULES "))
    return set(json.loads(line[len("MODULES "):]))


@pytest.mark.slow
def test_one_frame_odom_loads_no_torch_open3d_numba_or_gtsam(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-c", _RUN, "odom", "--kitti-root", str(SAMPLE_ROOT), "--seq", "00",
         "--frames", "0:1", "--no-progress", "--out", str(out)],
        capture_output=True, text=True, timeout=600, check=False,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    mods = _modules(res.stdout)
    assert [m for m in LOADED if m not in mods] == []
    assert [m for m in NOT_LOADED if m in mods] == []
    # The outputs of a one-frame run are all there: the lazy paths did not skip any.
    assert len((out / "poses.txt").read_text().splitlines()) == 1
    for name in ("map.ply", "trajectory.png", "metrics.json", "config.yaml", "keyframes.txt"):
        assert (out / name).stat().st_size > 0, name


def test_ground_extraction_and_registration_import_no_open3d() -> None:
    code = (
        "import sys, numpy as np\n"
        "from caelo_graph.frontend.voxels import extract_ground, voxel_centroids\n"
        "pts = np.random.default_rng(0).normal(size=(5000, 3)) * [20, 20, 1] - [0, 0, 1.7]\n"
        "assert len(extract_ground(pts)) > 100 and len(voxel_centroids(pts, 0.3)) > 100\n"
        "print(sorted(m for m in ('open3d', 'numba', 'torch') if m in sys.modules))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert res.stdout.strip() == "[]"



_HEAP = """
import numpy as np
from caelo_graph.runs import memory
print([memory.limit_if_asked(), memory.limit_heap_retention(), memory.limit_heap_retention()])
a = np.ones(2 << 20, np.uint8); del a    # glibc's own rule: the mmap threshold rises to 2 MiB
blocks = [np.ones(1 << 20, np.uint8) for _ in range(48)]
keep = np.ones(64 << 10, np.uint8)       # above them on the heap: the heap's top is not free
before = memory.rss_mib()
del blocks
print(before - memory.rss_mib())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's thresholds: Linux")
def test_heap_retention_limit_gives_freed_big_blocks_back() -> None:
    """48 freed 1 MiB arrays, after a 2 MiB one (which raises glibc's own threshold), are given
    back once the thresholds are fixed; the CLI's call fixes them only under
    CAELO_GRAPH_LOW_MEMORY=1; a second call reports the first's result; a user's
    MALLOC_MMAP_THRESHOLD_ stands (no call made). (Without the call this small
    case is given back too on this glibc; a whole run's peak is not: docs/results.md, Memory.)"""
    import os
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "CAELO_GRAPH_LOW_MEMORY")}

    def run(**extra: str) -> tuple[str, float]:
        res = subprocess.run([sys.executable, "-c", _HEAP], capture_output=True, text=True,
                             timeout=120, check=True, env={**env, **extra})
        flags, freed = res.stdout.splitlines()[:2]
        return flags, float(freed)

    flags, given_back = run()
    assert flags == "[False, True, True]" and given_back > 40
    assert run(CAELO_GRAPH_LOW_MEMORY="1")[0] == "[True, True, True]"
    assert run(CAELO_GRAPH_LOW_MEMORY="1", MALLOC_MMAP_THRESHOLD_="131072")[0] == "[False, False, False]"
