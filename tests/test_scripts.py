"""Smoke tests of the benchmark scripts (``scripts/``): they start, and the peers' functions run.

Light on purpose (a few frames of the bundled sample); the figures themselves are benchmark output.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.io.datasets import open_sequence

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up here
    sys.path.insert(0, str(SCRIPTS))
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(SCRIPTS))
    return mod


@pytest.fixture(scope="module")
def peers():
    return _load("peers")


@pytest.fixture(scope="module")
def sample3():
    return open_sequence(None, load_config(), None, slice(0, 3))


@pytest.mark.parametrize("script", ["bench", "peers", "eval_odometry", "memory_scale"])
def test_help(script: str) -> None:
    out = subprocess.run([sys.executable, str(SCRIPTS / f"{script}.py"), "--help"], check=False,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "--set" in out.stdout and "--frames" in out.stdout and "--seq" in out.stdout


def test_consecutive_pairs_follow_match_protocol(peers) -> None:
    pairs = peers.consecutive_pairs(5, 2)
    assert pairs == [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2), (1, 3), (2, 4)]
    with pytest.raises(ValueError):
        peers.consecutive_pairs(5, 0)


def test_feature_matches_mutual(peers) -> None:
    src = np.array([[0.0], [1.0], [5.0]])
    tgt = np.array([[0.1], [4.0]])
    one_way = peers._feature_matches(src, tgt, mutual=False)
    np.testing.assert_array_equal(one_way, [[0, 0], [1, 0], [2, 1]])
    mutual = peers._feature_matches(src, tgt, mutual=True)
    np.testing.assert_array_equal(mutual, [[0, 0], [2, 1]])


def test_kiss_icp_follows_ground_truth(peers, sample3) -> None:
    poses, fps = peers.run_kiss_icp(sample3)
    assert poses.shape == (3, 4, 4) and fps > 0
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    gt = sample3.gt_poses
    est_rel = se3.relative(poses[0], poses[-1])
    gt_rel = se3.relative(gt[0], gt[-1])
    assert np.linalg.norm(gt_rel[:3, 3]) > 1.0  # the car moves
    assert np.linalg.norm(est_rel[:3, 3] - gt_rel[:3, 3]) < 0.3


def test_fpfh_ransac_on_three_frames(peers, sample3) -> None:
    pairs = peers.consecutive_pairs(len(sample3), 1)
    res = peers.run_fpfh_ransac(sample3, pairs)
    assert res["pairs"] == 2 and res["per_gap"]["1"]["pairs"] == 2
    assert 0.0 < res["inlier_ratio_pct"] <= 100.0
    assert res["matches_mean"] > 100
    assert res["frames_per_second"] > 0 and res["pairs_per_second"] > 0
    # success: RTE < 0.5 m and RRE < 1 deg; each failed pair's own figures say it failed
    failed = res["failed_pairs"]
    assert all(f["rte_m"] >= 0.5 or f["rre_deg"] >= 1.0 for f in failed), failed
    assert {(f["i"], f["j"]) for f in failed} <= set(pairs)
    n_failed = len(failed)
    assert res["success_pct"] == pytest.approx(100.0 * (2 - n_failed) / 2)
    # A consecutive KITTI pair at 0.5 m voxels is easy for FPFH: at least one succeeds.
    assert n_failed < 2
