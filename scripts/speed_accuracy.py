#!/usr/bin/env python
"""Speed against accuracy over ``detection.max_keypoints``: frames/s, Table 3 inliers and RTE at
gaps 1 and 5, ATE; a table and a plot.

    python scripts/speed_accuracy.py --kitti-root /tmp/kitti
    python scripts/speed_accuracy.py --kitti-root /tmp/kitti --keypoints 256 1024 --plot out.png

Frames/s: ``odom`` (default config otherwise, refinement on) on ``--speed-seq`` (default 00,
frames 0-39), scans preloaded, the first frame left out; after one untimed warm-up run (so that
no row pays the process's one-off kernel loads), the rows are timed in ``--repeats`` interleaved
rounds and each row's median is reported (the machine's drift then falls on every row alike).
Table 3 and ATE:
the clean developer sequences (01 02 03 05 09, ``--seqs``), pooled as ``caelo-graph match --seqs``
pools them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from caelo_graph.config import load_config
from caelo_graph.evaluation import evaluate
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.runs.outputs import gt_output_frame, to_output_frame
from caelo_graph.runs.pairs import match_pairs, pool_summaries
from caelo_graph.pipeline import Odometry


def frames_per_second(seq, cfg) -> float:
    scans = [seq[i] for i in range(len(seq))]
    odo = Odometry(cfg)
    times = []
    for _ in odo.register_frames(scans):
        times.append(time.perf_counter())
    odo.finish()
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti-root", required=True)
    ap.add_argument("--keypoints", type=int, nargs="+", default=[256, 512, 768, 1024])
    ap.add_argument("--seqs", nargs="+", default=["01", "02", "03", "05", "09"])
    ap.add_argument("--speed-seq", default="00")
    ap.add_argument("--speed-frames", default="0:40")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing rounds (median per row)")
    ap.add_argument("--plot", type=Path, default=None, help="write the plot here (PNG)")
    a = ap.parse_args(argv)
    cfgs = {k: load_config(None, [f"detection.max_keypoints={k}"]) for k in a.keypoints}
    speed_seq = open_sequence(a.speed_seq, load_config(), a.kitti_root, parse_frames(a.speed_frames))
    frames_per_second(speed_seq, load_config())  # warm-up: numba kernels and oneDNN shapes loaded
    timed: dict[int, list[float]] = {k: [] for k in a.keypoints}
    for r in range(max(1, a.repeats)):
        for k in a.keypoints:
            timed[k].append(frames_per_second(speed_seq, cfgs[k]))
        print(f"[timing round {r + 1}] " + " ".join(f"{k}: {timed[k][-1]:.2f}" for k in a.keypoints),
              file=sys.stderr, flush=True)
    rows = []
    for k in a.keypoints:
        cfg = cfgs[k]
        fps = float(np.median(timed[k]))
        seqs = [open_sequence(s, cfg, a.kitti_root) for s in a.seqs]
        pooled = pool_summaries([match_pairs(s, cfg, 5) for s in seqs], 5)
        gts, ests = [], []
        for s in seqs:
            odo = Odometry(cfg)
            for _ in odo.register_frames(s):
                pass
            res = odo.finish()
            gts.append(gt_output_frame(s))
            ests.append(to_output_frame(s, res.poses))
        ate = evaluate(gts, ests).ate_m
        g1, g5 = pooled["per_gap"]["1"], pooled["per_gap"]["5"]
        rows.append((k, fps, g1["inlier_ratio_pct"], g1["rte_mean_m"], g5["inlier_ratio_pct"], g5["rte_mean_m"],
                     g5["success_pct"], ate))
        print(f"[{k}] done", file=sys.stderr, flush=True)
    print(f"{'keypoints':>9} {'frames/s':>9} {'inl% g1':>8} {'RTE g1':>7} {'inl% g5':>8} {'RTE g5':>7} "
          f"{'succ% g5':>8} {'ATE m':>6}")
    for r in rows:
        print(f"{r[0]:>9} {r[1]:>9.2f} {r[2]:>8.1f} {r[3]:>7.3f} {r[4]:>8.1f} {r[5]:>7.3f} {r[6]:>8.1f} {r[7]:>6.3f}")
    if a.plot:
        from caelo_graph.viz.plots import _figure, save_figure

        fig = _figure((7.0, 4.0))
        ax = fig.add_subplot(1, 2, 1)
        ax.plot([r[1] for r in rows], [r[7] for r in rows], "o-")
        for r in rows:
            ax.annotate(str(r[0]), (r[1], r[7]), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.set_xlabel("frames/s (KITTI 00, 2 cores)")
        ax.set_ylabel("ATE m (pooled clean)")
        ax.grid(alpha=0.3)
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.plot([r[0] for r in rows], [r[3] for r in rows], "o-", label="RTE gap 1")
        ax2.plot([r[0] for r in rows], [r[5] for r in rows], "s-", label="RTE gap 5")
        ax2.set_xlabel("max keypoints")
        ax2.set_ylabel("RTE m (Table 3)")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=8)
        fig.tight_layout()
        save_figure(fig, a.plot)
        print(f"wrote {a.plot}")
    return 0 if np.all(np.isfinite([r[1] for r in rows])) else 1


if __name__ == "__main__":
    sys.exit(main())
