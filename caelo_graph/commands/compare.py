"""``caelo-graph compare``: every back end on one front-end run per sequence, KISS-ICP on the same
scans; ATE, end-point drift and devkit drift per sequence and pooled.

For each sequence the front end runs once (:func:`caelo_graph.pipeline.run`), then
:func:`caelo_graph.runs.comparison.run_backends` applies every back end to that output (``f2f``: the
frame-to-frame chain, no keyframe refinement; ``none``: refined keyframes, frames between moved
rigidly; ``backward``: eq. 9-14; ``graph_batch``, ``graph_isam2``: the factor graph), and KISS-ICP
(default config, :func:`caelo_graph.runs.baselines.kiss_icp_odometry`) runs on the same scans.

KITTI figures are in the camera frame, as the devkit's; the synthetic drive in its LiDAR frame.
KITTI sequences are pooled (devkit segments and ATE frames of all of them) in two groups: the clean
ones, and those that cover frames with known ground-truth artifacts (00 frames 0-15, 08 frames 0-9:
:data:`caelo_graph.io.kitti.GT_ARTIFACT_FRAMES`), which are reported apart.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.commands.common import command_line, config_from_args, json_target, kitti_data
from caelo_graph.commands.options import add_data_args, command_parser
from caelo_graph.io.kitti import has_gt_artifacts
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import ConfigError
from caelo_graph.io.datasets import SYNTHETIC, Sequence, open_sequence, parse_frames

KISS = "kiss_icp"


DESCRIPTION = """\
For each sequence: the front end once, every back end on its output (f2f: the
frame-to-frame chain; none: refined keyframes; backward: eq. 9-14; graph_batch, graph_isam2:
the factor graph), and KISS-ICP (default config; pip install '.[peers]') on the same
scans. Prints ATE, end-point drift and KITTI devkit drift per sequence and pooled: the clean
KITTI sequences apart from those with known ground-truth artifacts (00 frames 0-15, 08 frames
0-9). KITTI figures are in the camera frame, as the devkit's."""
EXAMPLES = """\
caelo-graph compare                                       # the bundled sample
caelo-graph compare --kitti-root ~/kitti --seqs 01 02 --json compare.json
caelo-graph compare --seqs synthetic --set synthetic.frames=500   # the long drive"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph compare``'s options: the data, KISS-ICP or not, the outputs."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    add_data_args(p, seq=False, seqs="; default: all (the bundled sample without a root)")
    p.add_argument("--no-kiss", action="store_true", help="without KISS-ICP")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON (a new file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file (never an input)")
    p.add_argument("--no-progress", action="store_true")


def compare_sequence(
    seq: Sequence, cfg: PipelineConfig, kiss: bool = True, on_frame: Any = None
) -> tuple[dict[str, Any], np.ndarray | None, dict[str, np.ndarray]]:
    """Front end once, every back end, KISS-ICP: (figures, GT and estimates in the evaluation frame).

    Figures: ``methods`` maps each method to :meth:`Metrics.to_dict` (empty without ground truth)
    plus ``seconds`` (the back end's, or KISS-ICP's ``register_frame`` total).
    """
    from caelo_graph.runs.outputs import gt_output_frame, to_output_frame
    from caelo_graph.runs.comparison import BACKENDS, run_backends
    from caelo_graph.evaluation import evaluate
    from caelo_graph.pipeline import run

    t0 = time.perf_counter()
    result = run(seq, cfg, on_frame=on_frame)
    if result.interrupted:
        raise KeyboardInterrupt
    front_s = time.perf_counter() - t0
    runs = run_backends(result, None, cfg, list(BACKENDS))
    est = {name: to_output_frame(seq, r.poses) for name, r in runs.items()}
    secs = {name: r.seconds for name, r in runs.items()}
    if kiss:
        from caelo_graph.runs.baselines import kiss_icp_odometry

        k = kiss_icp_odometry(seq)
        est[KISS] = to_output_frame(seq, k.poses)
        secs[KISS] = k.register_s
    gt = gt_output_frame(seq)
    out: dict[str, Any] = {
        "sequence": seq.name,
        "frames": len(seq),
        "gt_artifact": has_gt_artifacts(seq),
        "front_end_seconds": front_s,
        "frames_per_second": result.frames_per_second,
        "keyframes": [int(k) for k in result.keyframes],
        "failed_frames": [int(f) for f in result.failed_frames],
        "rejected_refinements": [list(p) for p in result.rejected_refinements],
        "methods": {},
    }
    for name, P in est.items():
        m = evaluate(gt, P).to_dict() if gt is not None else {}
        m["seconds"] = secs[name]
        out["methods"][name] = m
    return out, gt, est


def pooled(group: list[tuple[np.ndarray, dict[str, np.ndarray]]]) -> dict[str, dict[str, Any]]:
    """Per method, ``evaluate`` of the sequences of ``group`` pooled (devkit segments, ATE frames)."""
    from caelo_graph.evaluation import evaluate

    if not group:
        return {}
    names = list(group[0][1])
    return {n: evaluate([g for g, _ in group], [e[n] for _, e in group]).to_dict() for n in names}


def _f(v: Any, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def table(methods: dict[str, dict[str, Any]]) -> str:
    """ATE, end-point drift, devkit t_err / r_err and segments, mean RTE over all pairs, success %."""
    rows = [f"  {'method':<12} {'ATE m':>8} {'end %':>7} {'t_err %':>8} {'r_err':>8} {'segs':>5} "
            f"{'RTE m':>7} {'succ %':>7}"]
    for name, m in methods.items():
        rows.append(
            f"  {name:<12} {_f(m.get('ate_m'), '.3f'):>8} {_f(m.get('endpoint_drift_pct'), '.2f'):>7} "
            f"{_f(m.get('t_err_pct'), '.3f'):>8} {_f(m.get('r_err_deg_per_100m'), '.4f'):>8} "
            f"{m.get('segments', 0):>5} {_f(m.get('rte_mean_all_m'), '.3f'):>7} {_f(m.get('success_pct'), '.1f'):>7}"
        )
    return "\n".join(rows)


def _sequence_names(args: argparse.Namespace, cfg: PipelineConfig) -> list[str | None]:
    """``--seqs`` (``all``: every sequence under the KITTI root); none given: all of them too."""
    from caelo_graph.io.kitti import SAMPLE_ROOT, available_sequences, resolve_root

    root = resolve_root(args.kitti_root, cfg.data.kitti_root)
    names: list[str | None] = []
    for name in args.seqs or ["all"]:
        if name == "all":
            names += [None] if root == SAMPLE_ROOT else available_sequences(root)
        else:
            names.append(name)
    if not names:
        raise ConfigError(f"no sequences under the KITTI root {root}")
    return list(dict.fromkeys(names))


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.io.files import write_text_atomic

    cfg = config_from_args(args)
    from caelo_graph.io.kitti import resolve_root

    names = _sequence_names(args, cfg)
    json_path = json_target(args, cfg, kitti_data(resolve_root(args.kitti_root, cfg.data.kitti_root), names))
    frames = parse_frames(args.frames)
    # Every sequence is opened (and so checked) before the first one runs.
    seqs = [open_sequence(name, cfg, args.kitti_root, frames) for name in names]
    t_all = time.perf_counter()
    if not args.no_kiss:
        from caelo_graph.runs.baselines import require_kiss_icp

        require_kiss_icp()  # before the first front end, not after it
    report: dict[str, Any] = {"command": command_line(), "with_kiss_icp": not args.no_kiss, "sequences": {}}
    groups: dict[str, dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]] = {"clean": {}, "gt_artifact": {}}
    for seq in seqs:
        bar = bar_cls(len(seq), f"{seq.name} front end", "frame", not args.no_progress)
        try:
            res, gt, est = compare_sequence(seq, cfg, kiss=not args.no_kiss,
                                            on_frame=lambda i, info: bar.update(1, kf=info["keyframes"]))
        finally:
            bar.close()
        report["sequences"][seq.name] = res
        mark = " (ground-truth artifacts: pooled apart)" if res["gt_artifact"] else ""
        print(f"\nsequence {seq.name}: {res['frames']} frames, {len(res['keyframes'])} keyframes, "
              f"{len(res['failed_frames'])} failed pairs, {res['frames_per_second']:.2f} frames/s{mark}")
        print(table(res["methods"]), flush=True)
        if gt is not None and seq.name != SYNTHETIC:
            groups["gt_artifact" if res["gt_artifact"] else "clean"][seq.name] = (gt, est)
    report["pooled"] = {key: pooled(list(group.values())) for key, group in groups.items()}
    for key, label in (("clean", "clean KITTI sequences"), ("gt_artifact", "KITTI sequences with GT artifacts")):
        if report["pooled"][key]:
            print(f"\npooled over {len(groups[key])} {label} ({' '.join(groups[key])}):")
            print(table(report["pooled"][key]))
    report["seconds"] = time.perf_counter() - t_all
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(report, indent=2, default=float) + "\n", replace=args.overwrite)
        print(f"wrote {json_path}")
    return 0
