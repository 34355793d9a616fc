"""The paper's Table 3 protocol on frame pairs (i, i+k), k = 1..K: RTE, RRE, success, inlier ratio,
RANSAC iterations, per gap and overall (section 4.2).

:func:`match_sequence_task` is one sequence of ``match --seqs`` (one after another, or one Ray task
each: :func:`caelo_graph.runs.batch.ray_map`); :func:`pool_summaries` pools their summaries.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import CaeloError, ConfigError, DatasetError
from caelo_graph.io.datasets import Sequence


def match_pairs(
    seq: Sequence, cfg: PipelineConfig, max_gap: int = 1, on_frame: Any = None
) -> dict[str, Any]:
    """The paper's Table 3 protocol on frame pairs (i, i+k), k = 1..K: RTE, RRE, success, inliers."""
    from caelo_graph.evaluation import pair_errors
    from caelo_graph.frontend.matching import match_frames
    from caelo_graph.frontend.stages import build_describer, build_detector

    if seq.gt_poses is None:
        raise DatasetError(f"sequence {seq.name} has no ground truth: match needs it")
    if max_gap < 1:
        raise ConfigError(f"--max-gap must be >= 1, got {max_gap}")
    det, des = build_detector(cfg), build_describer(cfg)
    feats = []
    for i in range(len(seq)):
        scan = seq[i]
        kp, _ = det.detect(scan)
        feats.append((kp, des.describe(scan, kp)))
        if on_frame:
            on_frame(i)
    gt = seq.gt_poses
    rng = np.random.default_rng(cfg.matching.seed)
    rows = []
    for k in range(1, max_gap + 1):
        for i in range(len(seq) - k):
            j = i + k
            t0 = time.perf_counter()
            e = match_frames(i, j, feats[i][0], feats[i][1], feats[j][0], feats[j][1], cfg.matching, rng)
            ms = (time.perf_counter() - t0) * 1e3
            rte, rre, geo = pair_errors(se3.relative(gt[i], gt[j])[None], e.T_i_j[None])
            rows.append(dict(i=i, j=j, gap=k, rte=float(rte[0]), rre=float(rre[0]), geo=float(geo[0]),
                             inlier_ratio=e.inlier_ratio, iterations=e.iterations, ransac_ok=e.success, ms=ms))
    return summarize_pairs(rows, seq.name, max_gap)


def summarize_pairs(rows: list[dict[str, Any]], name: str, max_gap: int) -> dict[str, Any]:
    from caelo_graph.evaluation import RRE_SUCCESS_DEG, RTE_SUCCESS_M

    def summary(sel: list[dict[str, Any]]) -> dict[str, Any]:
        ok = [r for r in sel if r["ransac_ok"] and r["rte"] < RTE_SUCCESS_M and r["rre"] < RRE_SUCCESS_DEG]
        mean = lambda key, s: float(np.mean([r[key] for r in s])) if s else None  # noqa: E731
        return {
            "pairs": len(sel),
            "success_pct": 100.0 * len(ok) / len(sel) if sel else None,
            "rte_mean_m": mean("rte", ok),
            "rre_mean_deg": mean("rre", ok),
            "rre_geodesic_mean_deg": mean("geo", ok),
            "inlier_ratio_pct": 100.0 * mean("inlier_ratio", sel) if sel else None,
            "iterations_mean": mean("iterations", sel),
            "ransac_ms_mean": mean("ms", sel),
        }

    out = {"sequence": name, "max_gap": max_gap, **summary(rows)}
    out["per_gap"] = {str(k): summary([r for r in rows if r["gap"] == k]) for k in range(1, max_gap + 1)}
    out["failed_pairs"] = [
        {"i": r["i"], "j": r["j"], "rte_m": r["rte"], "rre_deg": r["rre"]}
        for r in rows if not (r["ransac_ok"] and r["rte"] < RTE_SUCCESS_M and r["rre"] < RRE_SUCCESS_DEG)
    ]
    out["note"] = "RTE/RRE are means over successful pairs (RTE < 0.5 m, RRE < 1 deg), as in the paper's Table 3"
    return out


MEANS_OVER_SUCCESSES = ("rte_mean_m", "rre_mean_deg", "rre_geodesic_mean_deg")
MEANS_OVER_PAIRS = ("inlier_ratio_pct", "iterations_mean", "ransac_ms_mean")


def keypoint_repeatability(seq: Sequence, cfg: PipelineConfig, radius_m: float = 0.5) -> float | None:
    """Mean over consecutive pairs of the share of frame i's keypoints that land, moved by the
    ground-truth relative pose, within ``radius_m`` of one of frame i+1's keypoints (0 for a pair
    with no keypoints on either side). None for fewer than two frames or no ground truth."""
    from scipy.spatial import cKDTree

    from caelo_graph import se3
    from caelo_graph.frontend.stages import build_detector

    if seq.gt_poses is None or len(seq) < 2:
        return None
    det = build_detector(cfg)
    kps = [det.detect(seq[i])[0].xyz for i in range(len(seq))]
    shares = []
    for i in range(len(seq) - 1):
        a, b = kps[i], kps[i + 1]
        if len(a) == 0 or len(b) == 0:
            shares.append(0.0)
            continue
        T_b_a = se3.relative(seq.gt_poses[i + 1], seq.gt_poses[i])
        d, _ = cKDTree(b).query(se3.transform_points(T_b_a, a))
        shares.append(float(np.mean(d < radius_m)))
    return float(np.mean(shares))


def pool_summaries(results: list[dict[str, Any]], max_gap: int) -> dict[str, Any]:
    """:func:`caelo_graph.runs.pairs.match_pairs` summaries of several sequences pooled as one set of pairs.

    Success % over all pairs; RTE/RRE means over the successful pairs of all sequences (each
    sequence's mean weighted by its number of successes); inlier ratio, iterations and RANSAC ms
    over all pairs (weighted by pairs). Overall and per gap 1..``max_gap``.
    """

    def pool(sel: list[dict[str, Any]]) -> dict[str, Any]:
        n = sum(s["pairs"] for s in sel)
        ok = [round(s["success_pct"] * s["pairs"] / 100.0) if s["pairs"] else 0 for s in sel]
        n_ok = sum(ok)

        def weighted(key: str, weights: list[int]) -> float | None:
            parts = [(s.get(key), w) for s, w in zip(sel, weights) if w]
            if not parts or any(v is None for v, _ in parts):
                return None
            return sum(v * w for v, w in parts) / sum(w for _, w in parts)

        pairs = [s["pairs"] for s in sel]
        return {
            "pairs": n,
            "successes": n_ok,
            "success_pct": 100.0 * n_ok / n if n else None,
            **{key: weighted(key, ok) for key in MEANS_OVER_SUCCESSES},
            **{key: weighted(key, pairs) for key in MEANS_OVER_PAIRS},
        }

    out = {"sequences": [r["sequence"] for r in results], **pool(results)}
    out["per_gap"] = {str(k): pool([r["per_gap"][str(k)] for r in results if str(k) in r["per_gap"]])
                      for k in range(1, max_gap + 1)}
    out["note"] = ("RTE/RRE: means over the successful pairs of all sequences; inlier ratio, iterations: "
                   "over all pairs")
    return out


@dataclass(frozen=True)
class MatchTask:
    """One sequence of ``match --seqs``: everything a worker needs (picklable; paths absolute,
    since a Ray worker runs in another folder).

    cfg: the resolved config (weights files as absolute paths); kitti_root: the resolved root.
    """

    seq: str
    cfg: PipelineConfig
    kitti_root: str | None = None
    frames: slice | None = None
    max_gap: int = 1
    repeatability: bool = False


@dataclass
class MatchResult:
    """A sequence's :func:`match_pairs` summary (``ok``), or its one-line ``error``.

    summary: with ``repeatability_pct`` when asked for; gt_artifact: the sequence has known
    ground-truth artifacts (:func:`caelo_graph.io.kitti.has_gt_artifacts`).
    """

    seq: str
    ok: bool
    summary: dict[str, Any] = field(default_factory=dict)
    gt_artifact: bool = False
    error: str = ""


def match_sequence_task(
    task: MatchTask,
    on_open: Callable[[Sequence], None] | None = None,
    on_frame: Callable[[int], None] | None = None,
) -> MatchResult:
    """Open ``task.seq`` (then ``on_open(seq)``) and run the Table 3 protocol on it (``on_frame(i)``
    per scan described); a :class:`CaeloError` (a sequence that does not open, one without ground
    truth) becomes a failed result, so the other sequences of a batch complete."""
    from caelo_graph.io.datasets import open_sequence
    from caelo_graph.io.kitti import has_gt_artifacts

    try:
        seq = open_sequence(task.seq, task.cfg, task.kitti_root, task.frames)
        if on_open:
            on_open(seq)
        res = match_pairs(seq, task.cfg, task.max_gap, on_frame=on_frame)
        if task.repeatability:
            share = keypoint_repeatability(seq, task.cfg)
            res["repeatability_pct"] = None if share is None else 100.0 * share
        return MatchResult(seq.name, True, res, has_gt_artifacts(seq))
    except CaeloError as err:
        return MatchResult(task.seq, False, error=str(err))
