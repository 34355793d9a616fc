"""The paper's Table 3 protocol on frame pairs (i, i+k), k = 1..K: RTE, RRE, success, inlier ratio,
RANSAC iterations, per gap and overall (section 4.2)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.io.datasets import Sequence


def match_pairs(
    seq: Sequence, cfg: PipelineConfig, max_gap: int = 1, on_frame: Any = None
) -> dict[str, Any]:
    """The paper's Table 3 protocol on frame pairs (i, i+k), k = 1..K: RTE, RRE, success, inliers."""
    from caelo_graph.evaluation import pair_errors
    from caelo_graph.matching import match_frames
    from caelo_graph.stages import build_describer, build_detector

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
