#!/usr/bin/env python
"""Loop closure, measured: ATE with and without loops, loop precision and recall, KISS-SLAM on the
same scans, a figure of the trajectories and the loop edges.

    python scripts/eval_loops.py --out /tmp/eval_loops                       # loop + reverse, 900 frames
    python scripts/eval_loops.py --out /tmp/e --kitti-root /tmp/kitti        # + every KITTI snippet there
    python scripts/eval_loops.py --out /tmp/e --kiss-slam /opt/peers/bin/kiss_slam_pipeline

Drives: the synthetic ``loop`` and ``reverse`` routes (``--frames``, default 900: the loop passes
its start again after ~600 frames and drives on; the reverse drive comes back along the street
the other way), exported with :func:`caelo_graph.io.kitti_export.write_kitti_sequence` so that
every tool reads the same scans. KITTI snippets: every sequence of ``--kitti-root`` (the bundled
sample when not given); they hold no revisits, so nothing should be accepted there. They are short
(1-4 s), so ``skip_recent_s`` leaves no candidate in them; the cross-sequence check therefore
forces wrong candidates through verification: 3 scans of each sequence against every scan of the
other sequences, every pair a different place.

Ours: one run of ``odom --loops`` per drive (default config, graph back end); "without loops" is
the same run's graph solved again without the loop factors (same front end, same edges).

Ground truth of a loop (the issue's definitions): a *revisit* is a keyframe within 3 m of a
keyframe passed >= 30 s earlier, *same-direction* when their headings differ by < 90 deg, else
*opposite*. Recall: revisits whose keyframe's search accepted a loop that links two scans within
5 m. Precision: accepted loops within 5 m / accepted loops, the distance taken between the loop
edge's own two scans (a re-anchored loop joins a frame of the searching keyframe's window and a
database keyframe or satellite, caelo_graph.loops.detector step 5).

KISS-SLAM (PyPI ``kiss-slam``, default config) pins numpy < 2.3, so it lives in an environment of
its own (``pip install 'caelo-graph[peers]'`` there): pass its ``kiss_slam_pipeline`` with
``--kiss-slam`` (default: the one on PATH, else it is reported as not run). Its ATE is computed
here from its ``*_poses.npy`` against its own ``*_gt.npy`` with the same alignment as ours;
its closures come from its ``result_metrics.log``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.config import PipelineConfig, load_config
from caelo_graph.evaluation import ate
from caelo_graph.backend.trajectory import apply_backend
from caelo_graph.pipeline import RunResult, run

REVISIT_M = 3.0
REVISIT_AFTER_S = 30.0
CORRECT_M = 5.0


def revisits(keyframes: list[int], gt: np.ndarray, stamps: np.ndarray) -> dict[int, str]:
    """Revisit keyframes -> "same" or "opposite" (the heading of the nearest earlier keyframe)."""
    out: dict[int, str] = {}
    P = gt[:, :3, 3]
    for k in keyframes:
        earlier = [c for c in keyframes if stamps[c] <= stamps[k] - REVISIT_AFTER_S]
        if not earlier:
            continue
        d = np.linalg.norm(P[earlier] - P[k], axis=1)
        n = int(np.argmin(d))
        if d[n] <= REVISIT_M:
            c = earlier[n]
            cos = float(np.dot(gt[k, :3, 0], gt[c, :3, 0]))  # the sensors' forward axes
            out[k] = "same" if cos > 0 else "opposite"
    return out


def loop_scores(result: RunResult, gt: np.ndarray, stamps: np.ndarray) -> dict[str, Any]:
    accepted = [c for c in result.loops if c.accepted]
    # A loop's two scans are its edge's (a re-anchored loop joins frames of the searching
    # keyframe's window and of the database, loops step 5); a revisit is found when the search of
    # its keyframe accepted a loop whose two scans lie within CORRECT_M.
    gaps = [float(np.linalg.norm(gt[c.query, :3, 3] - gt[c.match, :3, 3])) for c in accepted]
    correct = {(c.keyframe if c.keyframe >= 0 else c.query) for c, g in zip(accepted, gaps) if g <= CORRECT_M}
    rev = revisits(result.keyframes, gt, stamps)
    recall = {}
    for kind in ("same", "opposite"):
        ks = [k for k, v in rev.items() if v == kind]
        recall[kind] = {"revisits": len(ks), "found": sum(k in correct for k in ks),
                        "recall": sum(k in correct for k in ks) / len(ks) if ks else None}
    return {
        "accepted": len(accepted),
        "re_anchored": sum(c.anchored for c in accepted),
        "precision": sum(g <= CORRECT_M for g in gaps) / len(gaps) if gaps else None,
        "max_gt_distance_m": max(gaps) if gaps else None,
        "recall": recall,
        "pairs": [[c.query, c.match, round(g, 2), c.inliers, round(c.overlap, 3), c.yaw_deg] for c, g in zip(accepted, gaps)],
    }


def without_loops(result: RunResult, cfg: PipelineConfig) -> np.ndarray:
    return apply_backend("graph", result.poses_f2f, result.keyframes, result.edges,
                         {e.j: e for e in result.keyframe_edges}, cfg)


def run_ours(seq, cfg: PipelineConfig) -> tuple[RunResult, float]:
    t = time.perf_counter()
    result = run((seq[i] for i in range(len(seq))), cfg)
    return result, time.perf_counter() - t


def run_kiss_slam(exe: str | None, root: Path, name: str, work: Path, gt_lidar: np.ndarray) -> dict[str, Any]:
    if exe is None or shutil.which(exe) is None:
        return {"note": f"not run: no kiss_slam_pipeline{f' at {exe}' if exe else ''} (install caelo-graph[peers] in an environment of its "
                        "own and pass --kiss-slam PATH)"}
    cwd = work / f"kiss_slam_{name}"
    cwd.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    try:
        proc = subprocess.run([exe, str(root), "--dataloader", "kitti", "--sequence", name], cwd=cwd,
                              capture_output=True, text=True)
    except OSError as err:
        return {"note": f"failed to start {exe}: {err}"}
    wall = time.perf_counter() - t
    out = cwd / "slam_output" / "latest"
    if proc.returncode != 0 or not (out / f"{name}_poses.npy").exists():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"note": f"failed (rc {proc.returncode}): {tail[0][:200]}"}
    poses = np.load(out / f"{name}_poses.npy")
    # KISS-ICP's KITTI loader reads ground truth for sequences 00-10 only; else ours (LiDAR frame,
    # as its poses: both start at the identity at scan 0).
    gt = np.load(out / f"{name}_gt.npy") if (out / f"{name}_gt.npy").exists() else gt_lidar
    log = (out / "result_metrics.log").read_text() if (out / "result_metrics.log").exists() else ""
    m = re.search(r"Number of closures found\s*\|\s*(\d+)", log)
    return {"ate_m": ate(gt[: len(poses)], poses), "closures": int(m.group(1)) if m else None,
            "frames_per_second": len(poses) / wall, "poses": poses, "gt": gt}


def cross_sequence(seqs: list, cfg: PipelineConfig, per_seq: int = 3) -> dict[str, Any]:
    """Wrong candidates on purpose: ``per_seq`` scans of every KITTI sequence, each verified against
    every scan of the other sequences (retrieval and the position prior bypassed: every pair is a
    candidate). Different places, so every acceptance is a false loop. The inlier gate is lowered to 3
    so that every pair also reaches the ICP: ``accepted`` counts the pairs that pass every default
    threshold, ``without_inlier_gate`` those that pass all but the inlier count."""
    import dataclasses as dc

    from caelo_graph.loops.detector import LoopDetector
    from caelo_graph.pipeline import Odometry

    odo = Odometry(cfg)
    lc = dc.replace(cfg.loops, skip_recent_s=0.0, prior_radius_m=1e9, max_context_distance=1.0,
                    retrieval_candidates=10**6, verify_candidates=10**6, min_inliers=3)
    items = []
    for seq in seqs:
        for i in np.linspace(0, len(seq) - 1, min(per_seq, len(seq))).astype(int):
            scan = seq[int(i)]
            items.append((seq.name, scan, odo.front_end(scan)))
    accepted, loose, tried, best = 0, 0, 0, {"inliers": 0, "overlap": 0.0}
    for q, (name_q, scan_q, fe_q) in enumerate(items):
        det = LoopDetector(lc, cfg.matching, cfg.registration, odo.describer)
        for n, (name_d, scan_d, fe_d) in enumerate(items):
            if name_d != name_q:
                det._store(n, 0.0, np.zeros(3), 0.0, det.context_of(scan_d, fe_d.eips),
                           np.zeros(lc.rings, np.float32), fe_d.keypoints, fe_d.descriptors, det._voxelised(fe_d.eips))
        query = dc.replace(scan_q, stamp=1e6)
        found = det.add_keyframe(len(items) + q, query, fe_q.keypoints, fe_q.descriptors, fe_q.eips, np.zeros(3), 0.0)
        tried += len(found)
        accepted += sum(c.accepted and c.inliers >= cfg.loops.min_inliers for c in found)
        loose += sum(c.accepted for c in found)
        for c in found:
            best["inliers"] = max(best["inliers"], c.inliers)
            best["overlap"] = max(best["overlap"], c.overlap)
    return {"scans": len(items), "pairs_verified": tried, "accepted": accepted, "without_inlier_gate": loose,
            "max_inliers": best["inliers"], "max_overlap": best["overlap"]}


def plot(path: Path, panels: list[dict[str, Any]]) -> None:
    from caelo_graph.viz.plots import _figure, save_figure

    fig = _figure((6.0 * len(panels), 5.6))
    for n, p in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), n + 1)
        gt = p["gt"]
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "k-", lw=2.2, label="ground truth")
        ax.plot(p["no_loops"][:, 0, 3], p["no_loops"][:, 1, 3], "--", color="tab:orange", lw=1.2,
                label=f"ours, no loops (ATE {p['ate_no_loops']:.2f} m)")
        est = p["loops"]
        ax.plot(est[:, 0, 3], est[:, 1, 3], "-", color="tab:red", lw=1.3, label=f"ours + loops (ATE {p['ate_loops']:.2f} m)")
        if p.get("kiss") is not None:
            k = p["kiss"]
            ax.plot(k[:, 0, 3], k[:, 1, 3], ":", color="tab:blue", lw=1.3, label=f"KISS-SLAM (ATE {p['ate_kiss']:.2f} m)")
        for m, (i, j) in enumerate(p["pairs"]):
            ax.plot(est[[i, j], 0, 3], est[[i, j], 1, 3], "-", color="tab:green", lw=2,
                    label=f"loops ({len(p['pairs'])})" if m == 0 else None)
        ax.set_title(p["title"])
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    save_figure(fig, path)


def align(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """``est`` moved by the rigid transform that best aligns its positions to ``gt``'s (for the plot)."""
    from caelo_graph.evaluation import align_umeyama

    return align_umeyama(est[:, :3, 3], gt[:, :3, 3]) @ est


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="folder for eval_loops.json and eval_loops.png (new or empty)")
    ap.add_argument("--drives", nargs="*", default=["loop", "reverse"], choices=["loop", "reverse", "open"])
    ap.add_argument("--frames", type=int, default=900, help="frames per synthetic drive (default 900)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kitti-root", help="also every KITTI sequence under this root (default: the bundled sample)")
    ap.add_argument("--kiss-slam", help="kiss_slam_pipeline executable (default: on PATH)")
    ap.add_argument("--no-cross", action="store_true",
                    help="skip the cross-sequence check (every KITTI sequence's scans verified against the others')")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for our runs")
    a = ap.parse_args(argv)
    if a.out.exists() and any(a.out.iterdir()):
        print(f"eval_loops: {a.out} is not empty; give a new or empty folder", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence
    from caelo_graph.io.kitti_export import write_kitti_sequence
    from caelo_graph.sim.synthetic import SyntheticSequence

    cfg = load_config(None, ["backend.kind=graph", "loops.enabled=true", *a.set])
    exe = a.kiss_slam or shutil.which("kiss_slam_pipeline")
    report: dict[str, Any] = {"config": a.set, "frames": a.frames, "seed": a.seed, "drives": {}, "kitti": {}}
    panels = []
    with tempfile.TemporaryDirectory(prefix="eval_loops_") as tmp:
        work = Path(tmp)
        for n, route in enumerate(a.drives):
            name = f"{91 + n}"
            syn = SyntheticSequence(frames=a.frames, seed=a.seed, route=route)
            print(f"[{route}] exporting {a.frames} frames ({syn.path_length_m:.0f} m)...", file=sys.stderr, flush=True)
            write_kitti_sequence(syn, work / "kitti", name, info={"route": route, "seed": a.seed, "frames": a.frames})
            seq = KittiSequence(work / "kitti", name)
            print(f"[{route}] ours...", file=sys.stderr, flush=True)
            result, wall = run_ours(seq, cfg)
            gt, stamps = seq.gt_poses, seq.stamps
            plain = without_loops(result, cfg)
            scores = loop_scores(result, gt, stamps)
            row = {"path_m": syn.path_length_m, "ate_no_loops_m": ate(gt, plain), "ate_loops_m": ate(gt, result.poses),
                   "frames_per_second": len(seq) / wall, **scores,
                   "loop_stats": result.loop_stats}
            row["ate_ratio"] = row["ate_loops_m"] / row["ate_no_loops_m"]
            print(f"[{route}] ours: ATE {row['ate_no_loops_m']:.3f} m without loops, {row['ate_loops_m']:.3f} m with "
                  f"{row['accepted']} loops ({wall:.0f} s)", file=sys.stderr, flush=True)
            print(f"[{route}] KISS-SLAM...", file=sys.stderr, flush=True)
            kiss = run_kiss_slam(exe, work / "kitti", name, work, gt)
            row["kiss_slam"] = {k: v for k, v in kiss.items() if k not in ("poses", "gt")}
            report["drives"][route] = row
            panels.append({"title": f"{route}: {len(seq)} frames, {syn.path_length_m:.0f} m", "gt": gt,
                           "no_loops": align(gt, plain), "loops": align(gt, result.poses),
                           "ate_no_loops": row["ate_no_loops_m"], "ate_loops": row["ate_loops_m"],
                           "pairs": [(c.query, c.match) for c in result.loops if c.accepted],
                           "kiss": align(kiss["gt"], kiss["poses"]) if "poses" in kiss else None,
                           "ate_kiss": kiss.get("ate_m")})
        root = Path(a.kitti_root) if a.kitti_root else SAMPLE_ROOT
        names = sorted(p.name for p in (root / "sequences").iterdir() if (p / "velodyne").is_dir())
        for name in names:
            seq = KittiSequence(root, name)
            if seq.gt_poses is None:
                continue
            print(f"[KITTI {name}] ours...", file=sys.stderr, flush=True)
            result, _ = run_ours(seq, cfg)
            report["kitti"][name] = {"frames": len(seq), "ate_no_loops_m": ate(seq.gt_poses, without_loops(result, cfg)),
                                     "ate_loops_m": ate(seq.gt_poses, result.poses),
                                     **loop_scores(result, seq.gt_poses, seq.stamps),
                                     "loop_stats": result.loop_stats}
        kitti_seqs = [KittiSequence(root, name) for name in names]
        if len(kitti_seqs) > 1 and not a.no_cross:
            print("[KITTI] cross-sequence candidates...", file=sys.stderr, flush=True)
            report["cross_sequence"] = cross_sequence(kitti_seqs, cfg)
    if panels:
        plot(a.out / "eval_loops.png", panels)
    (a.out / "eval_loops.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"{'drive':<10}{'frames':>7}{'ATE no loops':>14}{'ATE loops':>11}{'ratio':>7}{'accepted':>9}"
          f"{'prec':>6}{'max gt m':>9}{'rec same':>10}{'rec opp':>9}{'ms/frame':>9}{'KISS-SLAM ATE':>15}{'closures':>9}")
    rows = [(k, v) for k, v in report["drives"].items()] + [(f"KITTI {k}", v) for k, v in report["kitti"].items()]
    for key, v in rows:
        rec = v["recall"]

        def pct(x: float | None) -> str:
            return "-" if x is None else f"{100 * x:.0f}%"

        ks = v.get("kiss_slam", {})
        kate = f"{ks['ate_m']:.3f}" if "ate_m" in ks else "-"
        ratio = v["ate_loops_m"] / v["ate_no_loops_m"] if v["ate_no_loops_m"] else float("nan")
        mg = "-" if v["max_gt_distance_m"] is None else f"{v['max_gt_distance_m']:.1f}"
        print(f"{key:<10}{v.get('frames', a.frames):>7}{v['ate_no_loops_m']:>14.3f}{v['ate_loops_m']:>11.3f}{ratio:>7.2f}"
              f"{v['accepted']:>9}{pct(v['precision']):>6}{mg:>9}"
              f"{pct(rec['same']['recall']):>6} {rec['same']['found']}/{rec['same']['revisits']:<2}"
              f"{pct(rec['opposite']['recall']):>5} {rec['opposite']['found']}/{rec['opposite']['revisits']:<2}"
              f"{v['loop_stats']['ms_per_frame']:>9.1f}{kate:>15}{str(ks.get('closures', '-')):>9}")
    if "cross_sequence" in report:
        x = report["cross_sequence"]
        print(f"KITTI cross-sequence (wrong on purpose): {x['accepted']} of {x['pairs_verified']} pairs accepted, "
              f"{x['without_inlier_gate']} without the inlier gate ({x['scans']} scans; most inliers "
              f"{x['max_inliers']}, highest ICP overlap {x['max_overlap']:.2f})")
    for key, v in report["drives"].items():
        if "note" in v["kiss_slam"]:
            print(f"KISS-SLAM on {key}: {v['kiss_slam']['note']}")
    print(f"wrote {a.out / 'eval_loops.json'} and {a.out / 'eval_loops.png'}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("CAELO_GRAPH_QUIET", "1")
    sys.exit(main())
