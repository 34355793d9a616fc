#!/usr/bin/env python
"""Memory against sequence length: peak RSS after 200 frames and at the end.

    python scripts/memory_scale.py                          # 2,000-frame synthetic drive (long)
    python scripts/memory_scale.py --frames 300 --every 50 --set detection.max_keypoints=256
    python scripts/memory_scale.py --kitti-root /tmp/kitti --seq 00 --frames 0:40 --every 10

The odometry is fed the scans one at a time (streamed, as ``caelo-graph odom`` does). Every
``--every`` frames it prints the frame count, frames/s so far, the current RSS (``/proc/self/statm``)
and the peak RSS (``ru_maxrss``), and how many frames still hold their EIPs (the keyframe window).
The report has the peak RSS after ``--mark`` (200) frames, at the end of the front end and after the
back end, and the growth per frame between the mark and the end (what the poses and the graph cost
is a few KB a frame; anything more is a leak).

``--frames N`` (an integer) is the length of the synthetic drive (``--seq synthetic``, the default);
for a KITTI sequence ``--frames A:B`` slices it, as in ``odom``. Speed it up with overrides such as
``--set detection.max_keypoints=256`` or ``--set registration.enabled=false``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import sys
import time
from pathlib import Path
from typing import Any

_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def rss_mb() -> float:
    """Current resident set size (MB) from /proc/self/statm; NaN where that file is missing."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * _PAGE_MB
    except (OSError, IndexError, ValueError):
        return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of the process so far (MB; ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti-root", default=None, help="KITTI root (with --seq SS)")
    ap.add_argument("--seq", default="synthetic", help="'synthetic' (default) or a KITTI sequence id")
    ap.add_argument("--frames", default="2000", help="N synthetic frames, or A:B scan positions")
    ap.add_argument("--config", default=None, help="YAML config file")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable")
    ap.add_argument("--every", type=int, default=100, help="print progress every N frames")
    ap.add_argument("--mark", type=int, default=200, help="report the peak RSS after this many frames")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)

    from caelo_graph.config import load_config
    from caelo_graph.errors import ConfigError
    from caelo_graph.io.datasets import open_sequence, parse_frames
    from caelo_graph.pipeline import Odometry

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    overrides = list(args.set)
    frames = None
    if ":" in args.frames:
        frames = parse_frames(args.frames)
    elif args.seq == "synthetic":
        try:
            overrides.append(f"synthetic.frames={int(args.frames)}")
        except ValueError as err:
            raise ConfigError(f"--frames expects N or A:B, got '{args.frames}'") from err
    else:
        frames = slice(0, int(args.frames))
    cfg = load_config(args.config, overrides)
    seq = open_sequence(args.seq, cfg, args.kitti_root, frames)
    n = len(seq)
    print(f"memory_scale: sequence {seq.name}, {n} frames, {cfg.detection.max_keypoints} keypoints, "
          f"refinement {'on' if cfg.registration.enabled else 'off'}, back end {cfg.backend.kind}", flush=True)
    rss0, peak0 = rss_mb(), peak_rss_mb()
    odo = Odometry(cfg)
    rows: list[dict[str, Any]] = []
    at_mark: dict[str, float] | None = None
    t0 = time.perf_counter()
    print(f"{'frame':>6} {'fps':>6} {'RSS MB':>8} {'peak MB':>8} {'window':>7} {'keyframes':>9}", flush=True)
    for i, _ in enumerate(odo.register_frames(seq)):
        k = i + 1
        if k == args.mark:
            at_mark = {"frames": k, "rss_mb": rss_mb(), "peak_rss_mb": peak_rss_mb()}
        if k % args.every == 0 or k == n:
            row = {"frames": k, "fps": k / (time.perf_counter() - t0), "rss_mb": rss_mb(),
                   "peak_rss_mb": peak_rss_mb(), "window": len(odo.window), "keyframes": len(odo.keyframes)}
            rows.append(row)
            print(f"{k:>6} {row['fps']:>6.2f} {row['rss_mb']:>8.0f} {row['peak_rss_mb']:>8.0f} "
                  f"{row['window']:>7} {row['keyframes']:>9}", flush=True)
    front = {"frames": n, "rss_mb": rss_mb(), "peak_rss_mb": peak_rss_mb()}
    t1 = time.perf_counter()
    result = odo.finish()
    end = {"frames": n, "rss_mb": rss_mb(), "peak_rss_mb": peak_rss_mb(), "backend_seconds": time.perf_counter() - t1}
    out: dict[str, Any] = {
        "command": " ".join(shlex.quote(a) for a in sys.argv),
        "sequence": seq.name,
        "frames": n,
        "before_odometry": {"rss_mb": rss0, "peak_rss_mb": peak0},
        "at_mark": at_mark,
        "end_of_front_end": front,
        "after_backend": end,
        "frames_per_second": result.frames_per_second,
        "keyframes": len(result.keyframes),
        "failed_pairs": len(result.failed_frames),
        "progress": rows,
    }
    if at_mark and n > at_mark["frames"]:
        out["growth_kb_per_frame_after_mark"] = (
            1024.0 * (front["rss_mb"] - at_mark["rss_mb"]) / (n - at_mark["frames"])
        )
    mark_txt = (f"peak RSS after {at_mark['frames']} frames {at_mark['peak_rss_mb']:.0f} MB, "
                if at_mark else f"(fewer than {args.mark} frames) ")
    print(f"{mark_txt}after {n} frames {front['peak_rss_mb']:.0f} MB, after the back end "
          f"{end['peak_rss_mb']:.0f} MB (current {end['rss_mb']:.0f} MB); "
          f"{result.frames_per_second:.2f} frames/s")
    if "growth_kb_per_frame_after_mark" in out:
        print(f"current-RSS growth after frame {at_mark['frames']}: {out['growth_kb_per_frame_after_mark']:.1f} KB/frame")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
