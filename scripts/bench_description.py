#!/usr/bin/env python3
"""Benchmark the description stage (section 3.3) on one real KITTI scan.

    python scripts/bench_description.py [--kitti-root /tmp/kitti] [--seq 00] [--frame 0]
                                        [--keypoints 1024] [--threads 1 2] [--repeats 5]

Keypoints come from the shipped 2D CAE (``Detector(load_cae2d())``, at most ``--keypoints``), the
encoder is the shipped 3D CAE (``load_cae3d()``), or seeded random Table 2 weights with
``--random-weights``. For each torch thread count it prints milliseconds (best of ``--repeats``,
process CPU time, summed over threads, and wall time; on a shared machine the CPU column is the
steadier one with 1 thread, the wall column tells what 2 threads buy) for

- building the voxel patches at each scale,
- the dense torch reference ``encoder(dense 16^3 patches)`` (fp32, and bf16 autocast), once,
- the fast path ``encode_patches`` (sparse layers 1-2, dedup, pool-before-activation tail), by
  torch and with the numba kernels (``kernels``: layers 1-2 and the bf16 pooling compiled), fp32
  and bf16, and the whole ``Describer.describe`` call,

with the max abs difference of every path's codes to the fp32 dense reference.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from caelo_graph.config import DescriptionConfig
from caelo_graph.frontend.description import (
    Describer,
    SparsePatches,
    unique_patches as _unique_patches,
    encode_dense,
    encode_patches,
    voxel_patches,
)
from caelo_graph.frontend.compiled import select
from caelo_graph.frontend.detection import Detector
from caelo_graph.models.cae3d import Encoder3D
from caelo_graph.models.loading import load_cae2d, load_cae3d
from caelo_graph.types import Scan


def _best(fn: Callable[[], Any], repeats: int) -> tuple[float, float, Any]:
    """(best CPU ms, best wall ms, last output) over ``repeats`` calls."""
    cpu, wall, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        c, w = time.process_time(), time.perf_counter()
        out = fn()
        cpu = min(cpu, (time.process_time() - c) * 1e3)
        wall = min(wall, (time.perf_counter() - w) * 1e3)
    return cpu, wall, out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--kitti-root", default="/tmp/kitti")
    ap.add_argument("--seq", default="00")
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--keypoints", type=int, default=1024)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--layout", default="centred", choices=["centred", "wrapped"])
    ap.add_argument("--random-weights", action="store_true", help="seeded random ReLU encoder")
    ap.add_argument("--skip-dense", action="store_true", help="skip the slow dense reference")
    a = ap.parse_args()

    path = Path(a.kitti_root) / "sequences" / a.seq / "velodyne" / f"{a.frame:06d}.bin"
    raw = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    scan = Scan(a.frame, 0.0, raw[:, :3].astype(np.float64), raw[:, 3].copy())
    torch.set_num_threads(max(a.threads))
    kp, _ = Detector(load_cae2d()).detect(scan)
    if len(kp.xyz) > a.keypoints:
        order = np.argsort(-kp.score, kind="stable")[: a.keypoints]
        kp = type(kp)(xyz=kp.xyz[order], pixel=kp.pixel[order], score=kp.score[order])
    if a.random_weights:
        torch.manual_seed(0)
        enc = Encoder3D("relu").eval()
    else:
        enc = load_cae3d().encoder.eval()
    pts, centers = scan.points, kp.xyz
    patches = SparsePatches.concatenate(
        [voxel_patches(pts, centers, s, layout=a.layout) for s in (0.02, 0.16, 0.64)]
    )
    uniq, _ = _unique_patches(patches)
    print(
        f"scan {path} ({len(pts)} points), {len(centers)} keypoints (shipped 2D CAE), encoder "
        f"{'random' if a.random_weights else 'shipped cae3d.pt'} ({enc.activation}), layout "
        f"{a.layout}; {patches.count} patches, {uniq.count} distinct; torch {torch.__version__}, "
        f"CPU capability {torch.backends.cpu.get_cpu_capability()}"
    )

    ref = None
    for threads in a.threads:
        torch.set_num_threads(threads)
        rows: list[tuple[str, float, float, str]] = []

        def diff(out: np.ndarray, ref: np.ndarray | None = ref) -> str:
            return "" if ref is None else f"max |diff| {np.abs(out - ref).max():.2e}"

        for use, tag in ((False, "numpy"), (True, "kernels")):
            total_cpu = total_wall = 0.0
            for s in (0.02, 0.16, 0.64):
                c, w, p = _best(
                    lambda s=s, u=use: voxel_patches(pts, centers, s, layout=a.layout, kernels=select(u).kernels()), a.repeats
                )
                total_cpu, total_wall = total_cpu + c, total_wall + w
                rows.append((f"patches {s:.2f} m, {tag}", c, w, f"mean {p.occupancy().mean():.1f} voxels/patch"))
            rows.append((f"patches, 3 scales, {tag}", total_cpu, total_wall, ""))
        if not a.skip_dense:
            c, w, out = _best(lambda: encode_dense(enc, patches, batch_size=256), 1)
            ref = out if ref is None else ref
            rows.append(("encode dense reference fp32", c, w, diff(out, ref)))
            with torch.autocast("cpu", dtype=torch.bfloat16):
                c, w, out = _best(lambda: encode_dense(enc, patches, batch_size=256), 1)
            rows.append(("encode dense reference bf16", c, w, diff(out, ref)))
        for dtype in ("float32", "bfloat16"):
            for use, tag in ((False, "torch"), (True, "kernels")):
                c, w, out = _best(
                    lambda d=dtype, u=use: encode_patches(enc, patches, dtype=d, kernels=select(u).kernels()), a.repeats
                )
                rows.append((f"encode fast {dtype}, {tag}", c, w, diff(out, ref)))
        for dtype in ("float32", "bfloat16"):
            desc = Describer(enc, DescriptionConfig(dtype=dtype), patch_layout=a.layout)
            c, w, _ = _best(lambda desc=desc: desc.describe(scan, kp), a.repeats)
            rows.append((f"Describer.describe {dtype}", c, w, "patches + encode"))
        print(f"\ntorch threads {threads}")
        print(f"{'stage':32s} {'cpu ms':>9s} {'wall ms':>9s}  note")
        for name, c, w, note in rows:
            print(f"{name:32s} {c:9.1f} {w:9.1f}  {note}")
    if ref is not None:
        print(f"\n(reference max |code| {np.abs(ref).max():.3f})")


if __name__ == "__main__":
    main()
