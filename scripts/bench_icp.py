#!/usr/bin/env python
"""Benchmark the keyframe ICP (``registration.icp_decaying``, eq. 7): the compiled path (default)
against the numpy / Open3D path it replaces (``kernels=None``), on real keyframe pairs.

The pairs are the ``icp_decaying`` calls of odometry runs (:class:`caelo_graph.pipeline.Odometry`,
captured with their arguments) on ``--frames`` frames of each ``--seq`` of a KITTI tree
(``--kitti-root``, default: the bundled sample), with ``keyframes.max_gap`` = ``--max-gap`` so
that a few frames give several pairs; ``--cases`` caches them in a pickle. Each pair is run
``--repeats`` times per path; the table gives ms per call (best of the repeats), the iterations,
whether the correspondences are the same bit for bit, and max |T_new - T_old|.

    python scripts/bench_icp.py                                        # the sample, 20 frames
    python scripts/bench_icp.py --kitti-root /tmp/kitti --seq 00 01 02 --frames 10 --max-gap 3
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.frontend import icp as registration
from caelo_graph.config import load_config
from caelo_graph.frontend.compiled import select
from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence
from caelo_graph.pipeline import Odometry

Case = tuple[tuple[Any, ...], dict[str, Any]]


def capture(root: Path, seqs: list[str], frames: int, max_gap: int) -> list[Case]:
    """The arguments of every icp_decaying call of an odometry run over each sequence."""
    cases: list[Case] = []
    original = registration.icp_decaying

    def spy(*args: Any, **kwargs: Any) -> registration.IcpResult:
        cases.append((args, kwargs))
        return original(*args, **kwargs)

    registration.icp_decaying = spy
    try:
        for s in seqs:
            seq = KittiSequence(root, s)
            odo = Odometry(load_config(None, [f"keyframes.max_gap={max_gap}"]))
            for _ in odo.register_frames([seq[i] for i in range(min(frames, len(seq)))]):
                pass
    finally:
        registration.icp_decaying = original
    return cases


def best_ms(case: Case, use_numba: bool, repeats: int) -> tuple[float, registration.IcpResult]:
    args, kwargs = case
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        res = registration.icp_decaying(*args, **{**kwargs, "kernels": select(use_numba).kernels()})
        times.append(time.perf_counter() - t)
    return 1e3 * min(times), res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kitti-root", type=Path, default=SAMPLE_ROOT)
    ap.add_argument("--seq", nargs="+", default=["00"])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--max-gap", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", type=Path, help="pickle of captured pairs: read if it exists, else written")
    a = ap.parse_args()
    if a.cases is not None and a.cases.is_file():
        cases = pickle.loads(a.cases.read_bytes())
    else:
        cases = capture(a.kitti_root, a.seq, a.frames, a.max_gap)
        if a.cases is not None:
            a.cases.write_bytes(pickle.dumps(cases))
    if not cases:
        raise SystemExit("no keyframe pair: more --frames or a smaller --max-gap")
    best_ms(cases[0], True, 1)  # compile (or load the numba cache) outside the timings
    old_ms, new_ms, worst = [], [], 0.0
    print(f"{'pair':>4} {'src':>6} {'tgt':>6} {'iter':>4} {'same':>5} {'max|dT|':>8} {'old ms':>7} {'new ms':>7}")
    for k, case in enumerate(cases):
        t_old, ref = best_ms(case, False, a.repeats)
        t_new, res = best_ms(case, True, a.repeats)
        same = (res.iterations == ref.iterations and np.array_equal(res.src_corr, ref.src_corr)
                and np.array_equal(res.tgt_corr, ref.tgt_corr))
        dT = float(np.abs(res.T - ref.T).max())
        worst = max(worst, dT)
        old_ms.append(t_old)
        new_ms.append(t_new)
        print(f"{k:4d} {len(case[0][0]):6d} {len(case[0][1]):6d} {ref.iterations:4d} {str(same):>5} "
              f"{dT:8.1e} {t_old:7.1f} {t_new:7.1f}")
    print(f"median ms per call: old {np.median(old_ms):.1f}, new {np.median(new_ms):.1f} "
          f"({np.median(old_ms) / np.median(new_ms):.1f}x); max |dT| {worst:.1e} over {len(cases)} pairs")


if __name__ == "__main__":
    main()
