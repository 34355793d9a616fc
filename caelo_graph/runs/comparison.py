"""Back ends side by side on the same front-end output: the notebook and benchmarks call this."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.config import PipelineConfig
from caelo_graph.evaluation import evaluate, pair_errors
from caelo_graph.backend.trajectory import apply_backend
from caelo_graph.pipeline import RunResult

BACKENDS: dict[str, dict[str, str]] = {
    "f2f": {},
    "none": {"kind": "none"},
    "backward": {"kind": "backward"},
    "graph_batch": {"kind": "graph", "solver": "batch"},
    "graph_isam2": {"kind": "graph", "solver": "isam2"},
}


@dataclass(frozen=True)
class BackendRun:
    """One back end's trajectory and figures. Poses: (N, 4, 4) float64, the sequence's LiDAR frame."""

    name: str
    poses: np.ndarray
    seconds: float
    metrics: dict[str, Any]
    rte_per_frame: np.ndarray  # (N-1,) m, consecutive pairs against ground truth
    rre_per_frame: np.ndarray  # (N-1,) deg, paper definition
    keyframe_jump_m: float  # mean RTE of the pairs (k-1, k) that end at a keyframe
    keyframe_jump_max_m: float
    extra: dict[str, Any] = field(default_factory=dict)


def run_backends(result: RunResult, gt: np.ndarray | None, cfg: PipelineConfig,
                 names: list[str] | None = None) -> dict[str, BackendRun]:
    """Apply every back end to the same frame-to-frame chain and keyframe edges, and evaluate.

    ``f2f`` is the chain before refinement; ``none`` snaps keyframes to the refined chain and
    moves the frames between rigidly; ``backward`` is eq. 9-14; ``graph_*`` the factor graph.
    """
    import dataclasses

    kfe = {e.j: e for e in result.keyframe_edges}
    out: dict[str, BackendRun] = {}
    for name in names or list(BACKENDS):
        spec = BACKENDS[name]
        t0 = time.perf_counter()
        if name == "f2f":
            poses = result.poses_f2f.copy()
        else:
            bcfg = dataclasses.replace(cfg.backend, kind=spec["kind"], graph_solver=spec.get("solver", cfg.backend.graph_solver))
            poses = apply_backend(spec["kind"], result.poses_f2f, result.keyframes, result.edges, kfe,
                                  dataclasses.replace(cfg, backend=bcfg))
        secs = time.perf_counter() - t0
        metrics: dict[str, Any] = {}
        rte = rre = np.zeros(0)
        jump = jump_max = float("nan")
        if gt is not None:
            g = gt[: len(poses)]
            metrics = evaluate(g, poses).to_dict()
            rte, rre, _ = pair_errors(se3.relative(g[:-1], g[1:]), se3.relative(poses[:-1], poses[1:]))
            ks = [k for k in result.keyframes if k >= 1]
            if ks:
                jumps = rte[np.asarray(ks) - 1]
                jump, jump_max = float(np.mean(jumps)), float(np.max(jumps))
        out[name] = BackendRun(name, poses, secs, metrics, rte, rre, jump, jump_max)
    return out


def summary_table(runs: dict[str, BackendRun]) -> str:
    """A plain-text table: ATE, devkit drift, end-point drift, mean RTE/RRE, keyframe jump, time."""
    f = lambda v, p: "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{p}f}"  # noqa: E731
    head = f"{'back end':<12} {'ATE m':>8} {'t_err %':>8} {'r_err':>8} {'end %':>7} {'RTE m':>7} {'RRE deg':>8} {'kf jump m':>9} {'time s':>8}"
    rows = [head, "-" * len(head)]
    for r in runs.values():
        m = r.metrics
        rows.append(
            f"{r.name:<12} {f(m.get('ate_m'), 3):>8} {f(m.get('t_err_pct'), 3):>8} {f(m.get('r_err_deg_per_100m'), 4):>8} "
            f"{f(m.get('endpoint_drift_pct'), 2):>7} {f(float(np.mean(r.rte_per_frame)) if r.rte_per_frame.size else None, 3):>7} "
            f"{f(float(np.mean(r.rre_per_frame)) if r.rre_per_frame.size else None, 3):>8} {f(r.keyframe_jump_m, 3):>9} {f(r.seconds, 3):>8}"
        )
    return "\n".join(rows)
