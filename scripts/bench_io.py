#!/usr/bin/env python
"""Benchmark reading scans and the streamed map (targets: "reading adds <= 5 ms per frame"
and "the map of a 1,000-frame drive fits in <= 200 MB").

Reading: ``--scans`` scans of the bundled KITTI sample (or of ``--kitti-root``/``--seq``) are
written into a temporary folder as KITTI ``.bin``, ``.npy`` ((N, 4) float32), and, with Open3D's
writer (float32 positions, an ``intensity`` attribute), ``.pcd`` binary / ascii / binary_compressed
and ``.ply`` binary / ascii. Each file is then read ``--repeats`` times; the table has the median
ms per frame of

- ``fast``: :func:`caelo_graph.io.pointclouds.read_point_cloud` (the numpy readers);
- ``open3d``: the same through Open3D (``read_point_cloud(fast=False)``);
- ``scan``: ``FolderSequence(folder)[i]``, the whole :class:`~caelo_graph.types.Scan` that
  ``caelo-graph odom`` gets (reader, non-finite check, float64 points).

The map: a ``--map-frames``-frame synthetic drive (:class:`caelo_graph.sim.synthetic.SyntheticSequence`)
fused at ``--map-voxel`` m with its true poses into :class:`caelo_graph.io.maps.VoxelMap`
(``VoxelMap.add_scan``, as ``caelo-graph odom`` writes ``map.ply``; the compiled path, or the numpy
one with ``--map-numpy``); it reports the voxels, the map's own bytes at the end
(``VoxelMap.nbytes``), the most the map held while adding a scan or merging its buffer
(its arrays before, plus the most ``tracemalloc`` saw allocated on top while transforming,
reducing and merging: numpy reports its buffers to it), and the process RSS
before and after (``/proc/self/statm``) and its peak (``ru_maxrss``), which also holds the ray
caster generating the drive. It runs first, so that the reading part does not raise the peak.

The map build on real scans: :func:`caelo_graph.runs.outputs.build_map` (reading included, as after a
run) over the ``--scans`` KITTI scans at their true poses (the identity where the sequence has no
poses), ms per scan for the numpy path and the compiled one (the best of ``--repeats``), and
whether both wrote the same bytes.

    python scripts/bench_io.py                          # 10 sample scans, a 200-frame map
    python scripts/bench_io.py --map-frames 1000        # the issue's 1,000-frame drive (~1.5 min)
    python scripts/bench_io.py --json io.json --scans 20 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.io.folders import FolderSequence
from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence
from caelo_graph.io.pointclouds import read_point_cloud

_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20
#: (label, extension, Open3D writer options)
FORMATS = [("bin", "bin", None), ("npy", "npy", None), ("pcd binary", "pcd", {}),
           ("pcd ascii", "pcd", {"write_ascii": True}), ("pcd compressed", "pcd", {"compressed": True}),
           ("ply binary", "ply", {}), ("ply ascii", "ply", {"write_ascii": True})]


def rss_mb() -> float:
    """Current resident set size (MB) from /proc/self/statm; NaN where that file is missing."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * _PAGE_MB
    except (OSError, IndexError, ValueError):
        return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of the process so far (MB; ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_scans(folder: Path, ext: str, opts: dict[str, bool] | None, scans: list) -> None:
    """The scans as ``folder/000000.<ext>`` ...: float32 x, y, z, intensity."""
    folder.mkdir(parents=True)
    for k, s in enumerate(scans):
        xyzi = np.concatenate([s.points, s.intensity[:, None]], axis=1).astype(np.float32)
        path = folder / f"{k:06d}.{ext}"
        if ext == "bin":
            xyzi.tofile(path)
        elif ext == "npy":
            np.save(path, xyzi)
        else:
            import open3d as o3d

            cloud = o3d.t.geometry.PointCloud()
            cloud.point["positions"] = o3d.core.Tensor(xyzi[:, :3])
            cloud.point["intensity"] = o3d.core.Tensor(xyzi[:, 3:4])
            if not o3d.t.io.write_point_cloud(str(path), cloud, **(opts or {})):
                raise RuntimeError(f"Open3D could not write {path}")


def median_ms(fn: Any, items: list, repeats: int) -> float:
    """Median over ``repeats`` passes of the mean ms per item of ``fn(item)``."""
    passes = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for item in items:
            fn(item)
        passes.append((time.perf_counter() - t0) * 1e3 / len(items))
    return float(np.median(passes))


def bench_reading(scans: list, repeats: int) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_io_") as tmp:
        for label, ext, opts in FORMATS:
            folder = Path(tmp) / label.replace(" ", "_")
            write_scans(folder, ext, opts, scans)
            files = sorted(folder.iterdir())
            seq = FolderSequence(folder)
            seq[0]  # warm up (numba's LZF kernel loads on the first compressed file)
            row = {"MB_per_file": float(np.mean([f.stat().st_size for f in files]) / 2**20),
                   "scan_ms": median_ms(seq.__getitem__, list(range(len(seq))), repeats)}
            if ext in ("pcd", "ply"):
                readers = {read_point_cloud(f).reader for f in files}
                if readers != {"numpy"}:
                    raise RuntimeError(f"{label}: the fast path did not read every file ({readers})")
                row["fast_ms"] = median_ms(read_point_cloud, files, repeats)
                row["open3d_ms"] = median_ms(lambda f: read_point_cloud(f, fast=False), files, repeats)
            out[label] = row
    return out


def bench_map(frames: int, voxel_m: float, use_numba: bool | None = None) -> dict[str, Any]:
    from caelo_graph.config import ProjectionConfig
    from caelo_graph.io.maps import VoxelMap
    from caelo_graph.sim.synthetic import SyntheticSequence

    seq = SyntheticSequence(frames)
    poses, max_range = seq.gt_poses, ProjectionConfig().max_range_m
    first = seq[0]  # the kernels' first call (loading them) is not timed
    VoxelMap(voxel_m, use_numba=use_numba).add_scan(first.points[:100], first.intensity[:100], poses[0], max_range)
    del first
    rss0, peak0 = rss_mb(), peak_rss_mb()
    vmap = VoxelMap(voxel_m, use_numba=use_numba)
    t_add, map_peak = 0.0, 0
    tracemalloc.start()  # numpy reports its buffers: the map's arrays, its merges and the scan in hand
    for k in range(frames + 1):
        s = seq[k] if k < frames else None
        held, before = vmap.nbytes, tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        t0 = time.perf_counter()
        if s is None:
            vmap.flush()  # the last merge
        else:
            vmap.add_scan(s.points, s.intensity, poses[k], max_range)
        t_add += time.perf_counter() - t0
        # the map's arrays before, plus what adding (transform, reduce, merge) allocated at most
        map_peak = max(map_peak, held + tracemalloc.get_traced_memory()[1] - before)
    tracemalloc.stop()
    return {"frames": frames, "voxel_m": voxel_m, "path": "compiled" if vmap.compiled else "numpy",
            "voxels": len(vmap), "map_mb": vmap.nbytes / 2**20,
            "map_peak_mb": map_peak / 2**20, "add_ms_per_frame": t_add * 1e3 / frames,
            "rss_before_mb": rss0, "rss_after_mb": rss_mb(), "peak_rss_before_mb": peak0,
            "peak_rss_mb": peak_rss_mb()}


def bench_build_map(seq: KittiSequence, scans: int, voxel_m: float, repeats: int) -> dict[str, Any]:
    """ms per scan of ``outputs.build_map`` over the first ``scans`` scans of ``seq`` (reading
    included), numpy path and compiled path, best of ``repeats``; and whether the PLYs are equal."""
    from caelo_graph.config import ProjectionConfig
    from caelo_graph.runs.outputs import build_map

    n = min(scans, len(seq))
    poses = seq.gt_poses[:n] if seq.gt_poses is not None else np.repeat(np.eye(4)[None], n, axis=0)
    max_range = ProjectionConfig().max_range_m
    out: dict[str, Any] = {"scans": n}
    plys = []
    with tempfile.TemporaryDirectory(prefix="bench_map_") as tmp:
        for label, use in (("numpy", False), ("compiled", True)):
            build_map(seq, poses[:1], voxel_m, max_range, use_numba=use)  # warm up (kernel cache, files)
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                vmap = build_map(seq, poses, voxel_m, max_range, use_numba=use)
                best = min(best, time.perf_counter() - t0)
            out[f"{label}_ms_per_scan"] = best * 1e3 / n
            path = Path(tmp) / f"{label}.ply"
            vmap.write_ply(path)
            plys.append(path.read_bytes())
    out["voxels"] = len(vmap)
    out["same_ply"] = plys[0] == plys[1]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti-root", default=None, help="a KITTI tree to take the scans from (default: the bundled sample)")
    ap.add_argument("--seq", default="00", help="its sequence (default 00)")
    ap.add_argument("--scans", type=int, default=10, help="scans to write in each format (default 10)")
    ap.add_argument("--repeats", type=int, default=3, help="passes over the files; the median is reported (default 3)")
    ap.add_argument("--map-frames", type=int, default=200, help="synthetic drive length for the map, 0 = skip (default 200)")
    ap.add_argument("--map-voxel", type=float, default=0.2, help="map voxel edge, metres (default 0.2)")
    ap.add_argument("--map-numpy", action="store_true", help="the synthetic drive's map on the numpy path (the oracle)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = ap.parse_args(argv)
    if a.scans < 1 or a.repeats < 1 or a.map_frames < 0:
        ap.error("--scans and --repeats must be >= 1, --map-frames >= 0")

    report: dict[str, Any] = {}
    if a.map_frames:
        m = bench_map(a.map_frames, a.map_voxel, use_numba=False if a.map_numpy else None)
        report["map"] = m
        print(f"map of a {m['frames']}-frame synthetic drive at {m['voxel_m']:g} m ({m['path']}): {m['voxels']:,} voxels, "
              f"{m['map_mb']:.0f} MB of map arrays, {m['map_peak_mb']:.0f} MB at most while adding or merging; "
              f"process RSS {m['rss_before_mb']:.0f} -> {m['rss_after_mb']:.0f} MB, peak {m['peak_rss_mb']:.0f} MB "
              f"(the ray-cast drive beside the map); {m['add_ms_per_frame']:.1f} ms a frame to add a scan")

    root = Path(a.kitti_root).expanduser() if a.kitti_root else SAMPLE_ROOT
    seq = KittiSequence(root, a.seq, vertical_correction_deg=0.0)
    scans = [seq[i] for i in range(min(a.scans, len(seq)))]
    points = int(np.mean([len(s.points) for s in scans]))
    reading = bench_reading(scans, a.repeats)
    report["reading"] = {"scans": len(scans), "points_per_scan": points, "repeats": a.repeats, "formats": reading}
    print(f"\nreading {len(scans)} scans of {root.name}/{a.seq} (~{points:,} points), median ms per frame "
          f"over {a.repeats} passes")
    print(f"{'format':<16}{'MB/file':>8}{'fast':>9}{'open3d':>9}{'Scan':>9}")
    for label, row in reading.items():
        fast = f"{row['fast_ms']:.1f}" if "fast_ms" in row else "-"
        o3d = f"{row['open3d_ms']:.1f}" if "open3d_ms" in row else "-"
        print(f"{label:<16}{row['MB_per_file']:>8.1f}{fast:>9}{o3d:>9}{row['scan_ms']:>9.1f}")
    b = bench_build_map(seq, a.scans, a.map_voxel, a.repeats)
    report["build_map"] = b
    print(f"\nmap.ply of those {b['scans']} scans at their poses (outputs.build_map, reading included): "
          f"numpy {b['numpy_ms_per_scan']:.1f} ms a scan, compiled {b['compiled_ms_per_scan']:.1f}; "
          f"{b['voxels']:,} voxels, {'the same' if b['same_ply'] else 'DIFFERENT'} bytes")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
