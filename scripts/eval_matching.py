#!/usr/bin/env python3
"""The paper's Table 3 protocol on the developer set: frame pairs (i, i+k), k = 1..K, per sequence.

    python scripts/eval_matching.py --kitti-root /tmp/kitti --max-gap 9 --json match.json
    python scripts/eval_matching.py --kitti-root /tmp/kitti --weights authors   # the ported Keras weights

Reports success rate (RTE < 0.5 m and RRE < 1 deg), RTE, RRE (the paper's summed-Euler definition;
geodesic beside it), inlier ratio and RANSAC iterations, per gap and pooled. Sequences 00 and 08
carry ground-truth artifacts (the shared data's README) and are pooled apart from the others.
Also prints keypoint repeatability: the share of frame i's keypoints that land, moved by the ground
truth relative pose, within 0.5 m of one of frame i+1's keypoints.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.io.kitti import available_sequences, resolve_root
from caelo_graph.pairs import match_pairs

ARTIFACT_SEQS = {"00", "08"}
AUTHORS = [
    "model.cae2d=anchors_ported/cae2d_authors.pt",
    "model.cae3d=anchors_ported/cae3d_authors.pt",
    "description.patch_layout=wrapped",
    "description.max_voxels=496",
]


def repeatability(seq, cfg, radius_m: float = 0.5) -> float:
    """Mean over consecutive pairs of the share of frame i's keypoints within radius of frame i+1's."""
    from caelo_graph.stages import build_detector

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti-root")
    ap.add_argument("--seqs", nargs="+")
    ap.add_argument("--frames", help="A:B slice of every sequence")
    ap.add_argument("--max-gap", type=int, default=1)
    ap.add_argument("--weights", choices=["ours", "authors"], default="ours")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    sets = (AUTHORS if a.weights == "authors" else []) + a.set
    cfg = load_config(None, sets)
    root = resolve_root(a.kitti_root, cfg.data.kitti_root)
    seqs = a.seqs or available_sequences(root)
    per_seq, rows_all = {}, {"clean": [], "artifact": []}
    for name in seqs:
        seq = open_sequence(name, cfg, root, parse_frames(a.frames))
        res = match_pairs(seq, cfg, a.max_gap)
        res["repeatability_pct"] = 100.0 * repeatability(seq, cfg)
        per_seq[name] = res
        group = "artifact" if name in ARTIFACT_SEQS else "clean"
        rows_all[group].append(res)
        print(f"seq {name}: {res['pairs']} pairs, success {res['success_pct']:.1f} %, "
              f"RTE {res['rte_mean_m'] or float('nan'):.3f} m, RRE {res['rre_mean_deg'] or float('nan'):.3f} deg, "
              f"inliers {res['inlier_ratio_pct']:.1f} %, iterations {res['iterations_mean']:.1f}, "
              f"gap-1 success {res['per_gap']['1']['success_pct']:.1f} %, repeatability {res['repeatability_pct']:.1f} %",
              flush=True)
    out = {"weights": a.weights, "max_gap": a.max_gap, "sequences": per_seq}
    for group, results in rows_all.items():
        if not results:
            continue
        pooled = {}
        for k in ["all", *[str(g) for g in range(1, a.max_gap + 1)]]:
            sel = [r if k == "all" else r["per_gap"][k] for r in results]
            n = sum(s["pairs"] for s in sel)
            w = lambda key: sum((s[key] or 0.0) * s["pairs"] for s in sel) / n if n else None  # noqa: E731
            pooled[k] = {"pairs": n, **{key: w(key) for key in ("success_pct", "rte_mean_m", "rre_mean_deg",
                                                                   "rre_geodesic_mean_deg", "inlier_ratio_pct", "iterations_mean")}}
        out[f"pooled_{group}"] = pooled
        print(f"\npooled {group} ({', '.join(r['sequence'] for r in results)}), pair-weighted:")
        print(f"{'gap':>5} {'pairs':>6} {'success%':>9} {'RTE m':>7} {'RRE deg':>8} {'geo deg':>8} {'inlier%':>8} {'iters':>7}")
        for k, s in pooled.items():
            print(f"{k:>5} {s['pairs']:>6} {s['success_pct']:>9.2f} {s['rte_mean_m']:>7.3f} {s['rre_mean_deg']:>8.3f} "
                  f"{s['rre_geodesic_mean_deg']:>8.3f} {s['inlier_ratio_pct']:>8.1f} {s['iterations_mean']:>7.1f}")
    print("paper (Table 3, CAE+CAE, KITTI 00-10, gap 1): success 99.80 %, RTE 0.054 m, RRE 0.178 deg, "
          "inliers 65.7 %, 100.8 iterations")
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
