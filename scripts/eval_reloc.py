"""Relocalisation on short synthetic pairs: success rate, keyframes to the fix, the fix's pose
error, query cost, and false fixes in other scenes.

The map: drive A (``--route``, ``--seed``), keyframes every ``--step`` frames at their true
poses in the loop database (:class:`caelo_graph.loops.detector.LoopDetector`), held as a session
(:func:`caelo_graph.loops.session.entries_in_map`). Each second drive starts at a place along A's
mapped stretch, forward or backward, with other sensor noise, and queries its keyframes (every
``--step`` frames, at most ``--queries``) with :class:`caelo_graph.loops.session.Relocaliser`
until the first fix; a fix is true when its pose of the drive's frame in A's frame is within
0.5 m and 2 deg of the truth (the drives' origins). Drives through other scenes (other seeds)
count a fix as false.

    .venv/bin/python scripts/eval_reloc.py --frames 80 --starts 6 --others 2

``--replicate N``: the map's entries copied until the database holds N keyframes (contexts
permuted and the descriptors shuffled: other places, none verifies), for the timing of a
query against a large map. ``--full``: the map is drive A's own run (the pipeline with loops, its
session at its final poses, as ``odom --loops --save-map``), each second drive is a whole run
placed by :func:`caelo_graph.loops.prior_map.relocalise_run` (as ``odom --prior-map``); its ATE
in the map frame (no alignment, against its truth in A's frame) is compared with its own
single-session ATE with loops (SE(3)-aligned).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--route", default="reverse", choices=["loop", "reverse"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=80, help="drive A's frames (the map)")
    ap.add_argument("--step", type=int, default=8, help="frames between keyframes")
    ap.add_argument("--starts", type=int, default=6, help="start points, alternately forward and backward")
    ap.add_argument("--queries", type=int, default=5, help="keyframes a drive may take to be fixed")
    ap.add_argument("--others", type=int, default=2, help="drives through other scenes (seeds seed+1...)")
    ap.add_argument("--replicate", type=int, default=0, help="copy the map's entries up to N keyframes")
    ap.add_argument("--full", action="store_true", help="whole runs: map-frame ATE against single-session ATE")
    ap.add_argument("--drive-frames", type=int, default=0, help="--full: each second drive's frames")
    ap.add_argument("--query-keypoints", type=int, default=448,
                    help="a query's best keypoints kept (0: all; odom --prior-map: loops.database_keypoints, 448)")
    ap.add_argument("--ransac-iterations", type=int, default=1000,
                    help="RANSAC iterations a candidate gets (0: the matching section's; odom --prior-map: 1000)")
    ap.add_argument("--max-distance", type=float, default=10.0,
                    help="a verified pair's farthest sensors (m; 0: loops.max_distance_m, 4.5; odom --prior-map: 10)")
    a = ap.parse_args()
    if a.full:
        return full(a)

    from caelo_graph import se3
    from caelo_graph.config import load_config
    from caelo_graph.loops.detector import LoopDetector
    from caelo_graph.loops.session import Relocaliser, Session, entries_in_map
    from caelo_graph.pipeline import Odometry
    from caelo_graph.sim.synthetic import SyntheticSequence

    cfg = load_config(None, [])
    odo = Odometry(cfg)
    ref = SyntheticSequence(frames=a.frames, seed=a.seed, route=a.route)
    det = LoopDetector(cfg.loops, cfg.matching, cfg.registration, odo.describer)
    gt = ref.gt_poses
    for k in range(0, a.frames, a.step):
        fe = odo.front_end(ref[k])
        det.add_keyframe(k, ref[k], fe.keypoints, fe.descriptors, fe.eips, gt[k][:3, 3], 0.0, pose=gt[k])
    session = Session(replicated(entries_in_map(det.database, gt), a.replicate), {})
    span = float(ref.arc_length_m[a.frames - 1])
    nbytes = np.mean([e.nbytes for e in session.entries])

    def drive(seq: SyntheticSequence) -> tuple[Relocaliser, int | None]:
        rel = Relocaliser(session, cfg.loops, cfg.matching, cfg.registration, odo.describer,
                          query_keypoints=a.query_keypoints, ransac_iterations=a.ransac_iterations,
                          max_distance_m=a.max_distance)
        frames = list(range(0, len(seq), a.step))[: a.queries]
        for n, f in enumerate(frames):
            fe = odo.front_end(seq[f])
            rel.query(f, seq[f], fe.keypoints, fe.descriptors, fe.eips, seq.gt_poses[f])
            if rel.first_fix is not None:
                return rel, n + 1
        return rel, None

    rows, ms, stages = [], [], []
    n_b = a.step * (a.queries - 1) + 1
    for i in range(a.starts):
        direction = "forward" if i % 2 == 0 else "backward"
        start = span * (i + 0.5) / a.starts
        b = SyntheticSequence(frames=n_b, seed=a.seed, route=a.route, start_m=start, direction=direction,
                              drive_seed=1000 + i)
        rel, took = drive(b)
        ms += rel.query_ms
        stages.append(rel.summary()["stage_ms_per_query"])
        row = {"start_m": round(start, 1), "direction": direction, "keyframes_to_fix": took,
               "rejected_by": rel.rejected}
        if took is not None:
            err = se3.relative(se3.inverse(ref.origin_pose) @ b.origin_pose, rel.T_map_o)
            row["error_m"] = round(float(np.linalg.norm(err[:3, 3])), 3)
            row["error_deg"] = round(float(np.degrees(se3.rotation_angle(err[:3, :3]))), 2)
            row["true"] = row["error_m"] < 0.5 and row["error_deg"] < 2.0
        rows.append(row)
        print(json.dumps(row), flush=True)
    false_fixes = 0
    for s in range(a.seed + 1, a.seed + 1 + a.others):
        rel, took = drive(SyntheticSequence(frames=n_b, seed=s, route=a.route))
        ms += rel.query_ms
        false_fixes += took is not None
        print(json.dumps({"other_scene_seed": s, "fixed": took is not None, "rejected_by": rel.rejected}), flush=True)
    fixed = [r for r in rows if r.get("true")]
    print(json.dumps({
        "map_keyframes": len(session.entries), "map_span_m": round(span, 1),
        "bytes_per_keyframe": int(nbytes), "success_rate": len(fixed) / max(len(rows), 1),
        "keyframes_to_fix": [r["keyframes_to_fix"] for r in rows],
        "wrong_fixes_in_scene": sum(1 for r in rows if r.get("keyframes_to_fix") and not r.get("true")),
        "false_fixes_other_scenes": false_fixes, "other_scene_drives": a.others,
        "ms_per_query_median": round(float(np.median(ms)), 1) if ms else None,
        "ms_per_query_max": round(float(np.max(ms)), 1) if ms else None,
        "stage_ms_per_query_mean": {k: round(float(np.mean([s[k] for s in stages])), 1) for k in stages[0]}
        if stages else None,
    }))


def replicated(entries: list, n: int) -> list:
    """``entries`` and copies of them up to ``n`` as other places (the context's rings permuted and
    its columns rolled, the descriptors shuffled against the keypoints, poses 10 km away, frame
    indices past the originals'): a large map for timing the search."""
    import dataclasses

    rng = np.random.default_rng(0)
    out = list(entries)
    while len(out) < n:
        e = entries[len(out) % len(entries)]
        rings = rng.permutation(e.context.shape[0])  # another place: its rings in another order
        ctx = np.roll(e.context[rings], int(rng.integers(e.context.shape[1])), axis=1).astype(np.float32)
        pose = e.pose.copy()
        pose[:3, 3] += [1e4, 1e4 * rng.uniform(), 0.0]
        desc = e.descriptors[rng.permutation(len(e.descriptors))]  # other descriptors: none verifies
        out.append(dataclasses.replace(e, index=100000 + len(out), context=ctx, key=ctx.mean(axis=1),
                                       descriptors=desc, pose=pose, position=pose[:3, 3].copy()))
    return out


def full(a: argparse.Namespace) -> None:
    """``--full``: whole runs (see the module docstring); one JSON line per drive and a summary."""
    from caelo_graph import se3
    from caelo_graph.config import load_config
    from caelo_graph.evaluation import evaluate
    from caelo_graph.loops.prior_map import relocalise_run
    from caelo_graph.loops.session import Session, entries_in_map
    from caelo_graph.pipeline import Odometry, run
    from caelo_graph.sim.synthetic import SyntheticSequence

    cfg = load_config(None, ["loops.enabled=true", "backend.kind=graph"])
    ref = SyntheticSequence(frames=a.frames, seed=a.seed, route=a.route)
    odo = Odometry(cfg)
    res = run(ref, cfg, odometry=odo)
    session = Session(entries_in_map(odo.loops.database, res.poses), {})
    span = float(ref.arc_length_m[a.frames - 1])
    n_b = a.drive_frames or a.frames // 2
    rows = []
    for i in range(a.starts):
        direction = "forward" if i % 2 == 0 else "backward"
        start = span * (i + 0.5) / a.starts
        b = SyntheticSequence(frames=n_b, seed=a.seed, route=a.route, start_m=start, direction=direction,
                              drive_seed=1000 + i)
        ob = Odometry(cfg)
        rb = run(b, cfg, odometry=ob)
        own_ate = evaluate(b.gt_poses, rb.poses).ate_m
        placed = relocalise_run(session, ob, b, rb, cfg, max_distance_m=a.max_distance)
        row = {"start_m": round(start, 1), "direction": direction, "own_ate_m": round(own_ate, 4),
               "keyframes": len(rb.keyframes), **{k: placed.summary[k] for k in ("fixed", "first_fix_frame",
                                                                                 "inter_session_loops", "rejected")}}
        if placed.poses is not None:
            truth = se3.inverse(ref.origin_pose) @ b.origin_pose @ b.gt_poses
            row["map_ate_m"] = round(evaluate(truth, placed.poses, align="none").ate_m, 4)
            row["ratio"] = round(row["map_ate_m"] / max(own_ate, 1e-9), 2)
            row["keyframes_to_fix"] = rb.keyframes.index(placed.summary["first_fix_frame"]) + 1
        row["ms_per_query"] = round(placed.summary["ms_per_query"], 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    fixed = [r for r in rows if r["fixed"] and r.get("keyframes_to_fix", 99) <= 5]
    print(json.dumps({"map_keyframes": len(session.entries), "map_span_m": round(span, 1),
                      "fixed_within_5_keyframes": f"{len(fixed)}/{len(rows)}",
                      "ratio_max": max((r["ratio"] for r in rows if "ratio" in r), default=None)}))


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"# {time.perf_counter() - t0:.0f} s")
