"""The peers (``caelo_graph.runs.baselines``): KISS-ICP and Open3D FPFH + RANSAC on a few frames of the
bundled sample; the pairs protocol they share with ``caelo-graph match``; the missing-extra error."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.runs import baselines
from caelo_graph.config import load_config
from caelo_graph.errors import CaeloError, ConfigError, DatasetError
from caelo_graph.io.datasets import open_sequence


@pytest.fixture(scope="module")
def sample3():
    return open_sequence(None, load_config(), None, slice(0, 3))


def test_consecutive_pairs_follow_match_protocol() -> None:
    pairs = baselines.consecutive_pairs(5, 2)
    assert pairs == [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2), (1, 3), (2, 4)]
    with pytest.raises(ConfigError, match="max_gap must be >= 1"):
        baselines.consecutive_pairs(5, 0)


def test_feature_matches_mutual() -> None:
    src = np.array([[0.0], [1.0], [5.0]])
    tgt = np.array([[0.1], [4.0]])
    one_way = baselines._feature_matches(src, tgt, mutual=False)
    np.testing.assert_array_equal(one_way, [[0, 0], [1, 0], [2, 1]])
    mutual = baselines._feature_matches(src, tgt, mutual=True)
    np.testing.assert_array_equal(mutual, [[0, 0], [2, 1]])
    assert baselines._feature_matches(src[:0], tgt, mutual=True).shape == (0, 2)


def test_kiss_icp_follows_ground_truth(sample3) -> None:
    r = baselines.kiss_icp_odometry(sample3)
    assert r.name == "kiss-icp" and r.poses.shape == (3, 4, 4) and r.frames_per_second > 0
    assert r.config["vertical_correction"] == "ours"
    np.testing.assert_allclose(r.poses[0], np.eye(4), atol=1e-9)
    gt = sample3.gt_poses
    est_rel = se3.relative(r.poses[0], r.poses[-1])
    gt_rel = se3.relative(gt[0], gt[-1])
    assert np.linalg.norm(gt_rel[:3, 3]) > 1.0  # the car moves
    assert np.linalg.norm(est_rel[:3, 3] - gt_rel[:3, 3]) < 0.3
    m = baselines.trajectory_metrics(sample3, r.poses)
    assert m["frames"] == 3 and m["ate_m"] < 0.1  # in the camera frame, as the devkit's


def test_kiss_icp_correction_is_checked(sample3) -> None:
    with pytest.raises(ConfigError, match="'ours' or 'kiss'"):
        baselines.kiss_icp_odometry(sample3, "both")  # type: ignore[arg-type]


def test_missing_kiss_icp_is_one_line_error(monkeypatch: pytest.MonkeyPatch, sample3) -> None:
    for name in [m for m in sys.modules if m == "kiss_icp" or m.startswith("kiss_icp.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "kiss_icp", None)  # import kiss_icp -> ImportError
    with pytest.raises(CaeloError) as err:
        baselines.kiss_icp_odometry(sample3)
    text = str(err.value)
    assert "\n" not in text and "pip install caelo-graph[peers]" in text and "pip install kiss-icp" in text


@pytest.mark.slow
def test_fpfh_ransac_on_three_frames(sample3) -> None:
    pairs = baselines.consecutive_pairs(len(sample3), 1)
    res = baselines.run_fpfh_ransac(sample3, pairs)
    assert res["pairs"] == 2 and res["per_gap"]["1"]["pairs"] == 2 and res["max_gap"] == 1
    assert 0.0 < res["inlier_ratio_pct"] <= 100.0
    assert res["matches_mean"] > 100 and 0.0 < res["fitness_pct"] <= 100.0
    assert res["iterations_mean"] is None  # Open3D does not report them
    assert res["frames_per_second"] > 0 and res["pairs_per_second"] > 0
    # success: RTE < 0.5 m and RRE < 1 deg; each failed pair's own figures say it failed
    failed = res["failed_pairs"]
    assert all(f["rte_m"] >= 0.5 or f["rre_deg"] >= 1.0 for f in failed), failed
    assert {(f["i"], f["j"]) for f in failed} <= set(pairs)
    n_failed = len(failed)
    assert res["success_pct"] == pytest.approx(100.0 * (2 - n_failed) / 2)
    # A consecutive KITTI pair at 0.5 m voxels is easy for FPFH: at least one succeeds.
    assert n_failed < 2
    assert res["rte_mean_m"] < 0.5 and res["rre_mean_deg"] < 1.0  # means over the successes


def test_fpfh_summary_is_the_match_summary() -> None:
    """The FPFH figures are ``pairs.summarize_pairs``'s: the same success rule and the same means."""
    from caelo_graph.runs.pairs import summarize_pairs

    rows = [
        dict(i=0, j=1, gap=1, rte=0.1, rre=0.2, geo=0.1, inlier_ratio=0.5, ms=10.0, ransac_ok=True,
             iterations=0, fitness=0.4, matches=100),
        dict(i=1, j=2, gap=1, rte=0.7, rre=0.2, geo=0.1, inlier_ratio=0.1, ms=30.0, ransac_ok=True,
             iterations=0, fitness=0.2, matches=50),
        dict(i=0, j=2, gap=2, rte=0.3, rre=0.4, geo=0.3, inlier_ratio=0.3, ms=20.0, ransac_ok=True,
             iterations=0, fitness=0.3, matches=80),
    ]
    got = baselines._fpfh_summary(rows, "x")
    ref = summarize_pairs(rows, "x", 2)
    for key in ("pairs", "success_pct", "rte_mean_m", "rre_mean_deg", "inlier_ratio_pct", "ransac_ms_mean"):
        assert got[key] == ref[key]
        assert got["per_gap"]["1"][key] == ref["per_gap"]["1"][key]
    assert got["success_pct"] == pytest.approx(200.0 / 3)
    assert got["rte_mean_m"] == pytest.approx(0.2)  # over the two successes
    assert got["fitness_pct"] == pytest.approx(30.0) and got["per_gap"]["1"]["matches_mean"] == 75.0
    assert got["failed_pairs"] == [{"i": 1, "j": 2, "rte_m": 0.7, "rre_deg": 0.2}]


def test_fpfh_needs_ground_truth() -> None:
    class NoGT:
        name, gt_poses = "nogt", None

    with pytest.raises(DatasetError, match="no ground truth"):
        baselines.run_fpfh_ransac(NoGT(), [(0, 1)])  # type: ignore[arg-type]
