#!/usr/bin/env python
"""Odometry accuracy per sequence: every back end on one front-end run, and KISS-ICP beside it.

    python scripts/eval_odometry.py --kitti-root /tmp/kitti --json eval.json
    python scripts/eval_odometry.py --kitti-root /tmp/kitti --seqs 01 05 --frames 0:5
    python scripts/eval_odometry.py --synthetic-frames 500 --no-kitti        # the long drive

For each sequence (``--seqs``, default: all under ``--kitti-root``; the bundled sample without a
root) the front end runs once (``Odometry.register_frame`` over the scans), then
``comparison.run_backends`` applies every back end to that output (``f2f``: the frame-to-frame
chain, no keyframe refinement; ``none``: refined keyframes, frames between moved rigidly;
``backward``: eq. 9-14; ``graph_batch``, ``graph_isam2``: the factor graph), and KISS-ICP (default
config, ``scripts/peers.py``) runs on the same scans. Printed per sequence and method: ATE (m),
end-point drift (%), KITTI devkit t_err (%) / r_err (deg/100 m) where a 100 m segment exists.

KITTI metrics are in the camera frame as the devkit's (GT ``gt_poses_camera``, estimates
``seq.to_camera(poses)``); the synthetic drive in its LiDAR frame. Sequences 00 and 08 have
ground-truth artifacts at their starts (``/work/shared/data/README.md``): they are marked and pooled
apart from the clean ones in the summary. ``--synthetic-frames N`` adds the synthetic drive; on a
drive of >= 500 frames the devkit drift of ``f2f`` vs ``backward``/``graph_*`` is the "with and
without keyframe refinement" figure of issue 4.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

GT_ARTIFACT_SEQUENCES = ("00", "08")
METHODS = ["f2f", "none", "backward", "graph_batch", "graph_isam2"]


def _gt_and_frame(seq: Any) -> tuple[np.ndarray | None, Any]:
    """(GT in the evaluation frame, LiDAR poses -> evaluation frame)."""
    gt_cam = getattr(seq, "gt_poses_camera", None)
    if gt_cam is not None and hasattr(seq, "to_camera"):
        return gt_cam, seq.to_camera
    return seq.gt_poses, lambda p: p


def evaluate_sequence(
    seq: Any, cfg: Any, kiss: bool = True
) -> tuple[dict[str, Any], tuple[np.ndarray | None, dict[str, np.ndarray]]]:
    """Front end once, all back ends, KISS-ICP; per-method metrics and the estimates (eval frame)."""
    from caelo_graph.comparison import run_backends
    from caelo_graph.evaluation import evaluate
    from caelo_graph.pipeline import Odometry

    gt, to_eval = _gt_and_frame(seq)
    odo = Odometry(cfg)
    t0 = time.perf_counter()
    for i, _ in enumerate(odo.register_frames(seq)):
        if (i + 1) % 50 == 0:
            print(f"  [{seq.name}] {i + 1}/{len(seq)} frames", file=sys.stderr, flush=True)
    result = odo.finish()
    front_s = time.perf_counter() - t0
    runs = run_backends(result, None, cfg, METHODS)
    est = {name: to_eval(r.poses) for name, r in runs.items()}
    secs = {name: r.seconds for name, r in runs.items()}
    if kiss:
        from peers import kiss_icp_odometry

        k = kiss_icp_odometry(seq)
        est["kiss_icp"] = to_eval(k.poses)
        secs["kiss_icp"] = k.register_s
    out: dict[str, Any] = {
        "sequence": seq.name,
        "frames": len(seq),
        "gt_artifact": seq.name in GT_ARTIFACT_SEQUENCES,
        "front_end_seconds": front_s,
        "frames_per_second": result.frames_per_second,
        "keyframes": result.keyframes,
        "failed_frames": result.failed_frames,
        "rejected_refinements": [list(p) for p in result.rejected_refinements],
        "methods": {},
    }
    for name, P in est.items():
        m = evaluate(gt, P).to_dict() if gt is not None else {}
        m["seconds"] = secs[name]
        out["methods"][name] = m
    return out, (gt, est)


def _f(v: Any, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def table(methods: dict[str, dict[str, Any]]) -> str:
    head = f"  {'method':<12} {'ATE m':>8} {'end %':>7} {'t_err %':>8} {'r_err':>8} {'segs':>5} {'RTE m':>7} {'succ %':>7}"
    rows = [head]
    for name, m in methods.items():
        rows.append(
            f"  {name:<12} {_f(m.get('ate_m'), '.3f'):>8} {_f(m.get('endpoint_drift_pct'), '.2f'):>7} "
            f"{_f(m.get('t_err_pct'), '.3f'):>8} {_f(m.get('r_err_deg_per_100m'), '.4f'):>8} {m.get('segments', 0):>5} "
            f"{_f(m.get('rte_mean_all_m'), '.3f'):>7} {_f(m.get('success_pct'), '.1f'):>7}"
        )
    return "\n".join(rows)


def pooled(group: list[tuple[np.ndarray, dict[str, np.ndarray]]]) -> dict[str, dict[str, Any]]:
    """Per method, ``evaluate`` over the sequences of ``group`` pooled (devkit segments, ATE frames)."""
    from caelo_graph.evaluation import evaluate

    if not group:
        return {}
    names = list(group[0][1])
    return {n: evaluate([g for g, _ in group], [e[n] for _, e in group]).to_dict() for n in names}


def main(argv: list[str] | None = None) -> int:
    from peers import add_common_args

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap)
    ap.add_argument("--seqs", nargs="+", default=None, help="KITTI sequences (default: all present)")
    ap.add_argument("--synthetic-frames", type=int, default=0, help="add a synthetic drive of N frames")
    ap.add_argument("--no-kitti", action="store_true", help="only the synthetic drive")
    ap.add_argument("--no-kiss", action="store_true", help="skip KISS-ICP")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--json", default=None, help="write all figures here")
    args = ap.parse_args(argv)

    from caelo_graph.config import load_config
    from caelo_graph.io.datasets import open_sequence, parse_frames
    from caelo_graph.io.kitti import SAMPLE_ROOT, available_sequences, resolve_root

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.set)
    frames = parse_frames(args.frames)
    jobs: list[tuple[Any, Any]] = []
    if not args.no_kitti:
        root = resolve_root(args.kitti_root, cfg.data.kitti_root)
        names = args.seqs or ([args.seq] if args.seq else None)
        if names is None:
            names = [None] if root == SAMPLE_ROOT else available_sequences(root)
        for name in names:
            jobs.append((open_sequence(name, cfg, args.kitti_root, frames), cfg))
    if args.synthetic_frames > 0:
        scfg = load_config(args.config, [*args.set, f"synthetic.frames={args.synthetic_frames}"])
        jobs.append((open_sequence("synthetic", scfg), scfg))

    t_all = time.perf_counter()
    report: dict[str, Any] = {"command": " ".join(shlex.quote(a) for a in sys.argv), "sequences": {}}
    clean, artifact = [], []
    for seq, c in jobs:
        print(f"[{seq.name}] {len(seq)} frames ...", file=sys.stderr, flush=True)
        res, (gt, est) = evaluate_sequence(seq, c, kiss=not args.no_kiss)
        report["sequences"][seq.name] = res
        mark = " (GT artifact: see /work/shared/data/README.md)" if res["gt_artifact"] else ""
        print(f"\nsequence {seq.name}: {res['frames']} frames, {len(res['keyframes'])} keyframes, "
              f"{len(res['failed_frames'])} failed pairs, {res['frames_per_second']:.2f} frames/s{mark}")
        print(table(res["methods"]))
        if gt is not None and seq.name != "synthetic":
            (artifact if res["gt_artifact"] else clean).append((gt, est))
    summary = {"clean": pooled(clean), "gt_artifact": pooled(artifact)}
    report["summary"] = summary
    for key, label in (("clean", "clean KITTI sequences"), ("gt_artifact", "KITTI sequences with GT artifacts (00, 08)")):
        if summary[key]:
            n = len(clean if key == "clean" else artifact)
            print(f"\npooled over {n} {label}:")
            print(table(summary[key]))
    syn = report["sequences"].get("synthetic")
    if syn:
        m = syn["methods"]
        print(f"\nsynthetic drive ({syn['frames']} frames): devkit t_err without refinement (f2f) "
              f"{_f(m['f2f'].get('t_err_pct'), '.3f')} %, with (backward) {_f(m['backward'].get('t_err_pct'), '.3f')} %, "
              f"(graph_batch) {_f(m['graph_batch'].get('t_err_pct'), '.3f')} %")
    report["seconds"] = time.perf_counter() - t_all
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
