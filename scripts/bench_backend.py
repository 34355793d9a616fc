#!/usr/bin/env python
"""Benchmark the factor-graph back end on a KITTI-00-sized chain.

A synthetic drive of ``--frames`` poses (4,541 = sequence 00) gets noisy frame-to-frame odometry
edges (kind "ransac", robust kernel) and accurate keyframe edges every ``--keyframe-every`` frames
(kind "icp", no kernel). It times

- iSAM2 fed frame by frame (``backend.graph.feed_isam2``: add the pose and the edges ending at
  it, one iSAM2 update), then read the newest estimate (``PoseGraph.estimate``); mean / median /
  max per frame;
- batch Levenberg-Marquardt over the whole graph (build + solve);
- the backward update (the paper's, eq. 9-14) over the same keyframes, for scale;

and prints a table (and writes JSON with ``--json FILE``). The ATE against the synthetic truth is
reported as a sanity check, not as a result. The kernel and the relinearisation threshold default
to the pipeline's (``BackendConfig``).

    python scripts/bench_backend.py --json bench_backend.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from caelo_graph import se3
from caelo_graph.backend.backward import apply_backward_updates
from caelo_graph.backend.graph import PoseGraph
from caelo_graph.backend.trajectory import feed_isam2
from caelo_graph.config import BackendConfig
from caelo_graph.frontend.information import information_from_sigmas
from caelo_graph.types import Edge


def make_drive(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) truth: ~1 m per frame, slowly varying yaw rate, a little pitch and roll."""
    k = np.arange(n - 1)
    yaw = 0.02 * np.sin(2 * np.pi * k / 600.0) + 0.005 * np.sin(2 * np.pi * k / 97.0)
    poses = [np.eye(4)]
    for i in range(n - 1):
        step = se3.exp(
            [0.0005 * np.sin(i / 50.0), 0.0005 * np.cos(i / 70.0), yaw[i], 1.0, 0.0, 0.0]
        )
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def noisy(
    T: np.ndarray, rot_sigma: float, trans_sigma: float, rng: np.random.Generator
) -> np.ndarray:
    xi = np.concatenate(
        [rng.normal(scale=rot_sigma, size=3), rng.normal(scale=trans_sigma, size=3)]
    )
    return T @ se3.exp(xi)


def build_edges(truth: np.ndarray, every: int, rng: np.random.Generator) -> list[Edge]:
    odo_rot, odo_trans = 0.002, 0.05
    kf_rot, kf_trans = 0.0005, 0.01
    odo_info = information_from_sigmas(odo_rot, odo_trans)
    kf_info = information_from_sigmas(kf_rot, kf_trans)
    edges = []
    for k in range(len(truth) - 1):
        T = noisy(se3.relative(truth[k], truth[k + 1]), odo_rot, odo_trans, rng)
        edges.append(Edge(k, k + 1, T, odo_info, kind="ransac"))
    for k in range(0, len(truth) - every, every):
        T = noisy(se3.relative(truth[k], truth[k + every]), kf_rot, kf_trans, rng)
        edges.append(Edge(k, k + every, T, kf_info, kind="icp"))
    return edges


def ate(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))


def odometry(edges: list[Edge], n: int) -> np.ndarray:
    poses = [np.eye(4)]
    for e in edges[: n - 1]:
        poses.append(poses[-1] @ e.T_i_j)
    return np.stack(poses)


def bench_isam2(odom, edges, kernel, k, thr):
    g = PoseGraph(robust_kernel=kernel, robust_k=k, solver="isam2", relinearize_threshold=thr)
    frames = feed_isam2(g, odom, edges)
    times = np.empty(len(odom))
    cpu = np.empty(len(odom))
    for f in range(len(odom)):
        t0 = time.perf_counter()
        c0 = time.process_time()
        next(frames)  # frame f: its pose, the edges ending at it, one iSAM2 update
        g.estimate(f)
        times[f] = time.perf_counter() - t0
        cpu[f] = time.process_time() - c0
    t0 = time.perf_counter()
    online = g.update()  # the estimate of every frame at the end of the drive, no extra iterations
    t_final = time.perf_counter() - t0
    return times, cpu, online, t_final


def bench_batch(odom, edges, kernel, k):
    t0, c0 = time.perf_counter(), time.process_time()
    g = PoseGraph(robust_kernel=kernel, robust_k=k, solver="batch")
    for f, T in enumerate(odom):
        g.add_pose(f, T)
    g.add_prior(0, odom[0])
    for e in edges:
        g.add_edge_obj(e)
    t_build, c_build = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    out = g.optimize()
    t_solve, c_solve = time.perf_counter() - t0, time.process_time() - c0
    return out, (t_build, c_build), (t_solve, c_solve)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--frames", type=int, default=4541, help="chain length (default: KITTI 00's 4541)"
    )
    ap.add_argument("--keyframe-every", type=int, default=8, help="keyframe edge spacing (frames)")
    defaults = BackendConfig()
    ap.add_argument(
        "--kernel",
        choices=["none", "huber", "cauchy"],
        default=defaults.robust_kernel,
        help="robust kernel on the odometry edges (default: the pipeline's, %(default)s)",
    )
    ap.add_argument("--robust-k", type=float, default=defaults.robust_k)
    ap.add_argument("--relinearize-threshold", type=float, default=defaults.relinearize_threshold)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    truth = make_drive(args.frames, rng)
    edges = build_edges(truth, args.keyframe_every, rng)
    odom = odometry(edges, args.frames)
    n_kf_edges = sum(e.kind == "icp" for e in edges)

    times, cpu, online, t_final = bench_isam2(
        odom, edges, args.kernel, args.robust_k, args.relinearize_threshold
    )
    batch, (t_build, c_build), (t_solve, c_solve) = bench_batch(
        odom, edges, args.kernel, args.robust_k
    )

    # The paper's backward update over the same keyframes (keyframe poses chained from the
    # keyframe edges), for scale.
    keyframes = list(range(0, args.frames - args.keyframe_every, args.keyframe_every))
    kf_edges = {e.i: e for e in edges if e.kind == "icp"}
    t0, c0 = time.perf_counter(), time.process_time()
    refined: dict[int, np.ndarray] = {}
    current = odom[0]
    for k0 in keyframes:
        current = current @ kf_edges[k0].T_i_j
        refined[k0 + args.keyframe_every] = current
    kfs = sorted(set(keyframes) | set(refined))
    backward = apply_backward_updates(odom, kfs, refined, form="paper")
    t_backward, c_backward = time.perf_counter() - t0, time.process_time() - c0

    fig = {
        "frames": args.frames,
        "odometry_edges": args.frames - 1,
        "keyframe_edges": n_kf_edges,
        "keyframe_every": args.keyframe_every,
        "kernel": args.kernel,
        "relinearize_threshold": args.relinearize_threshold,
        "isam2_per_frame_mean_ms": 1e3 * float(times.mean()),
        "isam2_per_frame_median_ms": 1e3 * float(np.median(times)),
        "isam2_per_frame_p99_ms": 1e3 * float(np.percentile(times, 99)),
        "isam2_per_frame_max_ms": 1e3 * float(times.max()),
        "isam2_total_s": float(times.sum()),
        "isam2_per_frame_cpu_mean_ms": 1e3 * float(cpu.mean()),
        "isam2_per_frame_cpu_max_ms": 1e3 * float(cpu.max()),
        "isam2_total_cpu_s": float(cpu.sum()),
        "isam2_final_full_estimate_s": t_final,
        "batch_build_s": t_build,
        "batch_solve_s": t_solve,
        "batch_build_cpu_s": c_build,
        "batch_solve_cpu_s": c_solve,
        "backward_total_s": t_backward,
        "backward_total_cpu_s": c_backward,
        "ate_odometry_m": ate(odom, truth),
        "ate_backward_m": ate(backward, truth),
        "ate_isam2_online_m": ate(online, truth),
        "ate_batch_m": ate(batch, truth),
        "isam2_vs_batch_max_m": float(
            np.max(np.linalg.norm(online[:, :3, 3] - batch[:, :3, 3], axis=1))
        ),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
    }
    rows = [
        (
            "frames / odometry edges / keyframe edges",
            f"{args.frames} / {args.frames - 1} / {n_kf_edges}",
        ),
        (
            "iSAM2 per frame mean / median (ms)",
            f"{fig['isam2_per_frame_mean_ms']:.3f} / {fig['isam2_per_frame_median_ms']:.3f}",
        ),
        (
            "iSAM2 per frame p99 / max (ms)",
            f"{fig['isam2_per_frame_p99_ms']:.3f} / {fig['isam2_per_frame_max_ms']:.3f}",
        ),
        (
            "iSAM2 per frame CPU mean / max (ms)",
            f"{fig['isam2_per_frame_cpu_mean_ms']:.3f} / {fig['isam2_per_frame_cpu_max_ms']:.3f}",
        ),
        (
            "iSAM2 total wall / CPU (s)",
            f"{fig['isam2_total_s']:.3f} / {fig['isam2_total_cpu_s']:.3f}",
        ),
        ("batch LM build wall / CPU (s)", f"{t_build:.3f} / {c_build:.3f}"),
        ("batch LM solve wall / CPU (s)", f"{t_solve:.3f} / {c_solve:.3f}"),
        ("backward update, all segments wall / CPU (s)", f"{t_backward:.3f} / {c_backward:.3f}"),
        (
            "ATE odometry / backward (m)",
            f"{fig['ate_odometry_m']:.3f} / {fig['ate_backward_m']:.3f}",
        ),
        (
            "ATE iSAM2 online / batch (m)",
            f"{fig['ate_isam2_online_m']:.3f} / {fig['ate_batch_m']:.3f}",
        ),
        ("max |iSAM2 - batch| position (m)", f"{fig['isam2_vs_batch_max_m']:.2e}"),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"{'figure':<{width}}  value")
    print("-" * (width + 24))
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(fig, fh, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
