#!/usr/bin/env python
"""Benchmark the odometry stage by stage and against the peers on the same scans.

    python scripts/bench.py                                  # bundled sample + 60-frame synthetic drive
    python scripts/bench.py --json bench.json
    python scripts/bench.py --kitti-root /tmp/kitti --seq 00 --frames 0:20 --max-gap 3 --synthetic-frames 0
    python scripts/bench.py --set model.cae2d=/tmp/r2.pt --set model.cae3d=/tmp/r3.pt --frames 0:5 \\
        --synthetic-frames 20
    python scripts/bench.py --kitti-root /tmp/kitti --seq 00 --frames 0:40 --synthetic-frames 0 --max-gap 1

For every dataset (the KITTI sequence or bundled sample, then ``--synthetic-frames`` of the
simulated drive unless 0) it reports:

- milliseconds per frame of every stage of our odometry (``Odometry.register_frame`` + back end):
  load (reading / ray casting the scan, timed apart), projection, 2D CAE, scoring, selection, EIPs,
  voxel patches, 3D CAE, ground extraction, matching + RANSAC, keyframe ICP, back end. The pipeline
  times detection and description as a whole; patches vs 3D CAE are split here by calling
  ``Describer.distinct_patches`` and ``encode_patches`` again on the same scans and keypoints (the first
  ``--split-frames`` frames, outside the timed run);
- frames/s of the odometry end to end (register_frame + back end; scan loading excluded, and
  included in ``fps_with_load``; ``fps_after_first_frame`` leaves out the first frame, which
  compiles the kernels), with the run's config (1024 keypoints and keyframe refinement on
  by default);
- peak resident memory (``ru_maxrss``, the process's peak so far: after our run, and at the end),
  glibc's malloc thresholds fixed with ``--low-memory`` (or ``CAELO_GRAPH_LOW_MEMORY=1``, as the CLI);
  ``--tracemalloc`` adds the Python-heap peak of our run (slower);
- ``--kernels both`` (default): our odometry three times in the same process: with the compiled
  numba kernels (``caelo_graph/kernels.py``, the default), again with them (``ours_warm``: every
  numba kernel and oneDNN kernel shape is compiled by then, as in a long sequence after its first
  frames), and without them (``CAELO_GRAPH_NUMBA=0``: the numpy / torch paths they replaced, the
  "before"), with the same poses; ``on`` / ``off`` run one of them;
- the start-up of a one-frame ``caelo-graph odom`` run on the first scan, whole process, and its
  peak RSS: one cold run, then ``--startup-runs`` warm ones (median, min-max). Cold here means the
  first such process of the benchmark, with an empty numba cache (``NUMBA_CACHE_DIR`` a new empty
  folder); the OS file cache is left as it is (dropping it needs root and disturbs other work), so
  files read by the benchmark before are cached. Warm: the next runs, numba cache as the cold run
  left it. ``--no-startup`` skips them;
- a summary table: frames/s, the ratio to KISS-ICP in the same run, start-up, peak RSS;
- the peers on the same scans, in the same process: KISS-ICP (default config) frames/s and ATE;
  Open3D FPFH + RANSAC frames/s, success rate, inlier ratio on the pairs (i, i+k), k = 1..K
  (``--max-gap``); our own ``match_pairs`` figures on the same pairs beside them; and the ratios
  ours / peer of frames/s (the machines are noisy: the ratio is the figure to compare).

The peers' torch runs with ``--threads`` (default: the machine's cores); ours with
``model.frame_workers`` front ends at once x ``model.threads`` torch threads each (default on 2
cores: 2 x 1; ``--set model.frame_workers=1`` gives the serial loop). The stage times of
concurrent front ends overlap, so they sum to more than the wall time. KITTI metrics are in the
camera frame, as the devkit's. See ``caelo_graph/runs/baselines.py`` for the peers' settings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

STAGES: list[tuple[str, str]] = [
    ("load", "load (read / ray cast)"),
    ("projection", "projection"),
    ("response", "2D CAE"),
    ("scoring", "scoring"),
    ("selection", "selection"),
    ("eips", "EIPs"),
    ("patches", "voxel patches*"),
    ("cae3d", "3D CAE*"),
    ("describe", "describe (patches + 3D CAE)"),
    ("ground", "ground extraction"),
    ("match_ransac", "matching + RANSAC"),
    ("keyframe_icp", "keyframe ICP"),
    ("backend", "back end"),
]


KERNEL_SWITCH = "CAELO_GRAPH_NUMBA"  # caelo_graph.kernels.ENV_SWITCH (not imported: numba stays lazy)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MB; ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _RecordingDescriber:
    """Pass-through to the odometry's Describer that keeps the first frames' (points, keypoints)
    (as pairs: concurrent front ends may finish out of order)."""

    def __init__(self, inner: Any, limit: int) -> None:
        self.inner, self.limit = inner, limit
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []

    def describe(self, scan: Any, keypoints: Any) -> Any:
        if len(self.frames) < self.limit:
            self.frames.append((scan.points, np.array(keypoints.xyz, copy=True)))
        return self.inner.describe(scan, keypoints)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def split_describe(describer: Any, frames: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """ms per frame of ``Describer.distinct_patches`` and ``encode_patches`` on the recorded frames."""
    from caelo_graph.frontend.description import SparsePatches, encode_patches

    t_p = t_e = 0.0
    k = describer.path.kernels()  # the describer's path from its second scan on
    if frames:  # warm-up: compile the kernels for this thread count first
        pts, kp = frames[0]
        parts = [p for p, _ in describer.distinct_patches(pts, kp, kernels=k)]
        encode_patches(describer.encoder, SparsePatches.concatenate(parts), describer.cfg.batch_size,
                       describer.dtype, describer.device, kernels=k)
    for pts, kp in frames:
        t0 = time.perf_counter()
        parts = [p for p, _ in describer.distinct_patches(pts, kp, kernels=k)]  # as describe() builds them
        t1 = time.perf_counter()
        encode_patches(describer.encoder, SparsePatches.concatenate(parts), describer.cfg.batch_size,
                       describer.dtype, describer.device, kernels=k)
        t2 = time.perf_counter()
        t_p += t1 - t0
        t_e += t2 - t1
    n = max(len(frames), 1)
    return {"patches": 1e3 * t_p / n, "cae3d": 1e3 * t_e / n, "split_frames": len(frames)}


def bench_ours(seq: Any, cfg: Any, split_frames: int, trace: bool) -> dict[str, Any]:
    """Our odometry on ``seq``, streamed: stage ms/frame, frames/s, peak memory, metrics."""
    import tracemalloc

    from caelo_graph.runs.baselines import trajectory_metrics

    from caelo_graph.frontend.parallel import frame_workers, torch_threads
    from caelo_graph.pipeline import Odometry

    odo = Odometry(cfg)
    rec = _RecordingDescriber(odo.describer, split_frames)
    odo.describer = rec
    if trace:
        tracemalloc.start()
    first: float | None = None
    t_wall = time.perf_counter()
    # Scans are loaded first (timed apart), so that frames/s excludes loading as KISS-ICP's does;
    # the peak RSS below includes them.
    scans = list(seq)
    load = time.perf_counter() - t_wall
    t1 = time.perf_counter()
    stamps = []
    for _ in odo.register_frames(scans):
        stamps.append(time.perf_counter())
        if first is None:
            first = stamps[-1] - t1  # includes one-off kernel compilation (oneDNN JIT)
    reg = time.perf_counter() - t1
    del scans
    t0 = time.perf_counter()
    result = odo.finish()
    fin = time.perf_counter() - t0
    wall = time.perf_counter() - t_wall
    py_peak = tracemalloc.get_traced_memory()[1] / 2**20 if trace else None
    if trace:
        tracemalloc.stop()
    n = len(result.poses)
    rss_after = peak_rss_mb()
    stages = dict(result.timings_ms)
    stages["load"] = 1e3 * load / n
    stages.update(split_describe(rec.inner, rec.frames))
    out: dict[str, Any] = {
        "frames": n,
        "stages_ms_per_frame": stages,
        "frames_per_second": n / (reg + fin),
        "fps_with_load": n / wall,
        "fps_after_first_frame": (n - 1) / (reg - first + fin) if first is not None and n > 1 else None,
        # From the 4th pose on: each frame worker's first scan is behind it (the first scan runs
        # the numpy paths, the second loads the cached numba kernels, ~1.5 s once per process).
        "fps_sustained": (n - 4) / (stamps[-1] - stamps[3] + fin) if n > 8 else None,
        "first_frame_ms": 1e3 * first if first is not None else None,
        "pipeline_frames_per_second": result.frames_per_second,
        "frame_workers": frame_workers(cfg),
        "torch_threads_per_worker": torch_threads(cfg, frame_workers(cfg)),
        "peak_rss_mb_after_ours": rss_after,
        "python_heap_peak_mb": py_peak,
        "keyframes": len(result.keyframes),
        "failed_pairs": len(result.failed_frames),
        "backend": result.backend,
        "metrics": trajectory_metrics(seq, result.poses),
        "f2f_stats": {k: v for k, v in result.f2f_stats().items() if k in
                      ("ransac_success_pct", "inlier_ratio_pct", "iterations_mean", "keyframe_gap_mean")},
    }
    return out


def bench_dataset(seq: Any, cfg: Any, args: argparse.Namespace) -> dict[str, Any]:
    from caelo_graph.runs.baselines import (
        FpfhParams,
        consecutive_pairs,
        kiss_icp_odometry,
        run_fpfh_ransac,
        trajectory_metrics,
    )

    from caelo_graph.runs.pairs import match_pairs

    t0 = time.perf_counter()
    res: dict[str, Any] = {"sequence": seq.name, "frames": len(seq)}
    # The kernels' run first, so that its peak RSS is its own (ru_maxrss is the process's peak).
    variants = {"on": [("ours", "1")], "off": [("ours", "0")],
                "both": [("ours", "1"), ("ours_warm", "1"), ("ours_numpy", "0")]}[args.kernels]
    before = os.environ.get(KERNEL_SWITCH)
    try:
        for key, flag in variants:
            os.environ[KERNEL_SWITCH] = flag
            label = "compiled kernels" if flag == "1" else "numpy / torch paths"
            if key == "ours_warm":
                label += ", second pass (every numba kernel and oneDNN shape already compiled)"
            print(f"[{seq.name}] our odometry on {len(seq)} frames, {label} ...", file=sys.stderr, flush=True)
            res[key] = bench_ours(seq, cfg, args.split_frames, args.tracemalloc)
            res[key]["kernels"] = flag == "1"
    finally:
        if before is None:
            os.environ.pop(KERNEL_SWITCH, None)
        else:
            os.environ[KERNEL_SWITCH] = before
    if not args.no_peers:
        print(f"[{seq.name}] KISS-ICP ...", file=sys.stderr, flush=True)
        k = kiss_icp_odometry(seq, args.kiss_correction)
        res["kiss_icp"] = {"frames_per_second": k.frames_per_second,
                           "load_ms_per_frame": 1e3 * k.load_s / len(k.poses),
                           "metrics": trajectory_metrics(seq, k.poses),
                           "vertical_correction": args.kiss_correction}
        if seq.gt_poses is not None and len(seq) > 1:
            gap = min(args.max_gap, len(seq) - 1)
            print(f"[{seq.name}] our match_pairs, gaps 1..{gap} ...", file=sys.stderr, flush=True)
            res["ours_match"] = {k2: v for k2, v in match_pairs(seq, cfg, gap).items() if k2 != "failed_pairs"}
            print(f"[{seq.name}] FPFH + RANSAC, gaps 1..{gap} ...", file=sys.stderr, flush=True)
            f = run_fpfh_ransac(seq, consecutive_pairs(len(seq), gap), FpfhParams(voxel_m=args.fpfh_voxel))
            f.pop("failed_pairs", None)
            res["fpfh_ransac"] = f
        o = res["ours"]
        ratios = {"fps_ours_over_kiss": o["frames_per_second"] / res["kiss_icp"]["frames_per_second"]}
        if "ours_numpy" in res:
            ratios["fps_numpy_paths_over_kiss"] = (
                res["ours_numpy"]["frames_per_second"] / res["kiss_icp"]["frames_per_second"])
        if "fpfh_ransac" in res and res["fpfh_ransac"]["frames_per_second"]:
            ratios["fps_ours_over_fpfh"] = o["frames_per_second"] / res["fpfh_ransac"]["frames_per_second"]
        ko, kk = o["metrics"].get("ate_m"), res["kiss_icp"]["metrics"].get("ate_m")
        if ko is not None and kk:
            ratios["ate_ours_over_kiss"] = ko / kk
        res["ratios"] = ratios
    if "ours_numpy" in res:
        res.setdefault("ratios", {})["fps_kernels_over_numpy_paths"] = (
            res["ours"]["frames_per_second"] / res["ours_numpy"]["frames_per_second"])
    res["peak_rss_mb"] = peak_rss_mb()
    res["seconds"] = time.perf_counter() - t0
    return res


def one_frame_startup(seq: Any, args: argparse.Namespace, warm_runs: int = 3) -> dict[str, Any]:
    """Wall seconds and peak RSS of whole ``caelo-graph odom`` processes on the first scan of
    ``seq`` (``--frames A:A+1``): one cold run, then ``warm_runs`` warm ones (see the module
    docstring for what cold means here)."""
    import shutil
    import statistics
    import subprocess
    import tempfile

    from caelo_graph.io.datasets import parse_frames

    sl = parse_frames(args.frames) if args.frames else None
    a = (sl.start or 0) if isinstance(sl, slice) else 0
    if seq.name == "synthetic":
        data = ["--seq", "synthetic", "--set", f"synthetic.frames={max(a + 1, 2)}"]
    else:
        data = (["--kitti-root", args.kitti_root] if args.kitti_root else []) + (["--seq", args.seq] if args.seq else [])
    data += ["--config", args.config] if args.config else []
    for kv in args.set:
        data += ["--set", kv]
    # The child reports its own peak RSS (VmHWM of its address space: ru_maxrss of a child would
    # count the benchmark's pages that the fork shared with it), from an atexit handler: it runs
    # last, also when the command ends the process without the interpreter's teardown.
    report = ("import atexit, runpy, sys\n"
              "def hwm():\n"
              "    lines = [l for l in open('/proc/self/status') if l.startswith('VmHWM')]\n"
              "    sys.stderr.write('\\n' + (lines[0] if lines else 'VmHWM: 0 kB\\n'))\n"
              "    sys.stderr.flush()\n"
              "atexit.register(hwm)\n"
              "runpy.run_module('caelo_graph.cli', run_name='__main__', alter_sys=True)\n")
    times: list[float] = []
    rss: list[float] = []
    numba_cache = tempfile.mkdtemp(prefix="caelo-startup-numba-")  # empty: the cold run's
    env = {**os.environ, "NUMBA_CACHE_DIR": numba_cache}
    try:
        for _ in range(1 + max(0, warm_runs)):
            with tempfile.TemporaryDirectory() as tmp:
                args_ = ["odom", *data, "--frames", f"{a}:{a + 1}", "--no-progress", "--out", str(Path(tmp) / "o")]
                t0 = time.perf_counter()
                proc = subprocess.run([sys.executable, "-c", report, *args_], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, text=True, check=False, env=env)
                dt = time.perf_counter() - t0
                err = proc.stderr.strip().splitlines()
                if proc.returncode != 0:
                    return {"error": next((e for e in reversed(err) if e.strip() and not e.startswith("VmHWM")),
                                          f"exit {proc.returncode}")}
                times.append(dt)
                hwm = [e for e in err if e.startswith("VmHWM")]
                rss.append(float(hwm[-1].split()[1]) / 1024.0 if hwm else float("nan"))
    finally:
        shutil.rmtree(numba_cache, ignore_errors=True)
    warm = times[1:]
    return {"seconds": times, "cold_s": times[0], "warm_s": warm,
            "warm_median_s": statistics.median(warm) if warm else None,
            "warm_min_s": min(warm) if warm else None, "warm_max_s": max(warm) if warm else None,
            "cold_means": "first run, empty numba cache (NUMBA_CACHE_DIR), OS file cache as it was",
            "command": "caelo-graph " + " ".join(shlex.quote(c) for c in args_[:-1]) + " DIR",
            "peak_rss_mb": rss}


def startup_text(su: dict[str, Any]) -> str:
    """The start-up figures in one line: cold, then warm median (min-max, runs)."""
    if "cold_s" not in su:
        return su.get("error", "n/a")
    text = f"cold {su['cold_s']:.2f} s"
    if su.get("warm_s"):
        text += (f", warm median {su['warm_median_s']:.2f} s ({su['warm_min_s']:.2f}-{su['warm_max_s']:.2f}, "
                 f"{len(su['warm_s'])} runs)")
    return text


def _f(v: Any, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def print_report(res: dict[str, Any]) -> None:
    o = res["ours"]
    st = o["stages_ms_per_frame"]
    print(f"\n== {res['sequence']}: {res['frames']} frames ({res['seconds']:.0f} s) ==")
    print(f"{'stage':<30} {'ms/frame':>9}")
    for key, label in STAGES:
        if key in st:
            print(f"{label:<30} {st[key]:>9.1f}")
    print(f"  (* measured apart on the first {st.get('split_frames', 0)} frames)")
    m = o["metrics"]
    print(f"ours: {o['frames_per_second']:.2f} frames/s end to end (load excluded; {o['fps_with_load']:.2f} with load), "
          f"{o['frame_workers']} frame workers x {o['torch_threads_per_worker']} torch threads, back end {o['backend']}, "
          f"{o['keyframes']} keyframes, {o['failed_pairs']} failed pairs")
    if o.get("fps_after_first_frame"):
        print(f"      {o['fps_after_first_frame']:.2f} frames/s after the first frame "
              f"(which took {o['first_frame_ms']:.0f} ms: one-off kernel compilation)")
    if o.get("fps_sustained"):
        print(f"      {o['fps_sustained']:.2f} frames/s sustained (from the 4th frame on: the numba kernels loaded)")
    print(f"      ATE {_f(m.get('ate_m'), '.3f')} m, end-point drift {_f(m.get('endpoint_drift_pct'), '.2f')} %, "
          f"t_err {_f(m.get('t_err_pct'), '.2f')} %, peak RSS {o['peak_rss_mb_after_ours']:.0f} MB"
          + (f", Python heap peak {o['python_heap_peak_mb']:.0f} MB" if o["python_heap_peak_mb"] is not None else ""))
    if "kiss_icp" in res:
        k = res["kiss_icp"]
        print(f"KISS-ICP: {k['frames_per_second']:.2f} frames/s, ATE {_f(k['metrics'].get('ate_m'), '.3f')} m, "
              f"end-point drift {_f(k['metrics'].get('endpoint_drift_pct'), '.2f')} %")
    if "fpfh_ransac" in res:
        head = f"{'pairs (Table 3)':<16} {'gap':>4} {'pairs':>6} {'success%':>9} {'inlier%':>8} {'RTE m':>7} {'RRE deg':>8} {'ms/pair':>8}"
        print(head)
        for name, d in (("ours", res["ours_match"]), ("FPFH+RANSAC", res["fpfh_ransac"])):
            for g, s in [*d["per_gap"].items(), ("all", d)]:
                print(f"{name:<16} {g:>4} {s['pairs']:>6} {_f(s['success_pct'], '.1f'):>9} {_f(s['inlier_ratio_pct'], '.1f'):>8} "
                      f"{_f(s['rte_mean_m'], '.3f'):>7} {_f(s['rre_mean_deg'], '.3f'):>8} {_f(s['ransac_ms_mean'], '.0f'):>8}")
        f = res["fpfh_ransac"]
        print(f"FPFH+RANSAC: {_f(f['frames_per_second'], '.2f')} frames/s ({f['feature_ms_per_frame']:.0f} ms features/frame), "
              f"{_f(f['pairs_per_second'], '.2f')} pairs/s")
    if "ratios" in res:
        print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in res["ratios"].items()))
    print(f"peak RSS so far {res['peak_rss_mb']:.0f} MB")
    print_summary(res)


def print_summary(res: dict[str, Any]) -> None:
    """The before/after table: frames/s, ratio to KISS-ICP (same run), start-up, peak RSS, ATE."""
    kiss = res.get("kiss_icp", {}).get("frames_per_second")
    su = res.get("startup", {})
    start = startup_text(su)
    print(f"\n{'':<24} {'frames/s':>9} {'after 1st':>9} {'sustained':>9} {'/ KISS-ICP':>10} {'peak RSS MB':>12} {'ATE m':>7}")
    for key, name in (("ours_numpy", "ours, numpy/torch paths"), ("ours", "ours, compiled kernels"),
                      ("ours_warm", "ours, kernels, warm")):
        if key in res:
            o = res[key]
            ratio = _f(o["frames_per_second"] / kiss, ".2f") if kiss else "n/a"
            print(f"{name:<24} {o['frames_per_second']:>9.2f} {_f(o.get('fps_after_first_frame'), '.2f'):>9} "
                  f"{_f(o.get('fps_sustained'), '.2f'):>9} {ratio:>10} {o['peak_rss_mb_after_ours']:>12.0f} {_f(o['metrics'].get('ate_m'), '.3f'):>7}")
    if kiss:
        k = res["kiss_icp"]
        print(f"{'KISS-ICP':<24} {kiss:>9.2f} {'':>9} {'1.00':>10} {'':>12} {_f(k['metrics'].get('ate_m'), '.3f'):>7}")
    rss = su.get("peak_rss_mb")
    print(f"one-frame start-up (whole odom process, first scan): {start}"
          + (f", peak RSS {max(rss):.0f} MB" if rss else "") + (f"  [{su['command']}]" if "command" in su else ""))


def main(argv: list[str] | None = None) -> int:
    from caelo_graph.cli import add_data_args as add_common_args

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap)
    ap.add_argument("--synthetic-frames", type=int, default=60, help="frames of the synthetic drive (0: none)")
    ap.add_argument("--max-gap", type=int, default=1, help="pairs (i, i+k), k = 1..K, for the pair figures")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    ap.add_argument("--split-frames", type=int, default=10, help="frames on which patches / 3D CAE are split")
    ap.add_argument("--fpfh-voxel", type=float, default=0.5, help="FPFH voxel size, m")
    ap.add_argument("--kiss-correction", choices=["ours", "kiss"], default="ours",
                    help="KISS-ICP input: our 0.22 deg corrected scans, or raw + its own 0.205 deg fix")
    ap.add_argument("--no-peers", action="store_true", help="only our odometry")
    ap.add_argument("--no-kitti", action="store_true", help="only the synthetic drive")
    ap.add_argument("--tracemalloc", action="store_true", help="also the Python-heap peak (slower)")
    ap.add_argument("--kernels", choices=["both", "on", "off"], default="both",
                    help="our odometry with the numba kernels, without (CAELO_GRAPH_NUMBA=0), or both (default)")
    ap.add_argument("--no-startup", action="store_true", help="skip the one-frame start-up runs")
    ap.add_argument("--startup-runs", type=int, default=3,
                    help="warm one-frame start-up runs after the cold one (default 3)")
    ap.add_argument("--low-memory", action="store_true",
                    help="fix glibc's malloc thresholds, as caelo-graph does with CAELO_GRAPH_LOW_MEMORY=1")
    ap.add_argument("--json", default=None, help="write all figures here")
    args = ap.parse_args(argv)
    from caelo_graph.runs.memory import limit_heap_retention, limit_if_asked

    _ = limit_heap_retention() if args.low_memory else limit_if_asked()

    import torch

    from caelo_graph.config import config_to_dict, load_config
    from caelo_graph.io.datasets import open_sequence, parse_frames

    torch.set_num_threads(args.threads)
    t_all = time.perf_counter()
    cfg = load_config(args.config, args.set)
    seqs = []
    if not args.no_kitti and args.seq != "synthetic":
        seqs.append(open_sequence(args.seq, cfg, args.kitti_root, parse_frames(args.frames)))
    n_syn = args.synthetic_frames
    if args.seq == "synthetic":
        n_syn = n_syn or cfg.synthetic.frames
    if n_syn > 0:
        scfg = load_config(args.config, [*args.set, f"synthetic.frames={n_syn}"])
        seqs.append(open_sequence("synthetic", scfg, None, parse_frames(args.frames) if args.seq == "synthetic" else None))
    if cfg.detection.max_keypoints != 1024 or not cfg.registration.enabled:
        print(f"note: max_keypoints {cfg.detection.max_keypoints}, keyframe refinement "
              f"{'on' if cfg.registration.enabled else 'off'} (the target is 1024 and on)", file=sys.stderr)
    report: dict[str, Any] = {
        "command": " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "python": platform.python_version(), "torch": torch.__version__},
        "config": config_to_dict(cfg),
        "datasets": {},
    }
    for seq in seqs:
        res = bench_dataset(seq, cfg if seq.name != "synthetic" else scfg, args)
        if not args.no_startup:
            print(f"[{seq.name}] one-frame start-up ...", file=sys.stderr, flush=True)
            res["startup"] = one_frame_startup(seq, args, args.startup_runs)
        report["datasets"][f"{seq.name}"] = res
        print_report(res)
    report["peak_rss_mb"] = peak_rss_mb()
    report["seconds"] = time.perf_counter() - t_all
    print(f"\ntotal {report['seconds']:.0f} s, peak RSS {report['peak_rss_mb']:.0f} MB, "
          f"{torch.get_num_threads()} torch threads, {os.cpu_count()} cores")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
