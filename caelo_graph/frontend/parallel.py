"""The front ends of the next scans in worker threads, yielded in scan order.

Detection, description and ground extraction depend on the scan alone (steps 1-2 of Fig. 1,
:meth:`caelo_graph.pipeline.Odometry.front_end`), so several scans can be worked on at once while
the consuming thread matches and refines in order. The results do not depend on the number of
workers, given the same torch thread count.
"""

from __future__ import annotations

import itertools
import os
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from caelo_graph.config import PipelineConfig
from caelo_graph.types import Descriptors, Keypoints, Scan


@dataclass
class FrontEnd:
    """What the front end computes for a scan (independent of every other frame); the odometry
    keeps it for the frames since the last keyframe."""

    keypoints: Keypoints
    descriptors: Descriptors
    eips: np.ndarray  # (M, 3) float64 LiDAR frame
    ground: np.ndarray | None  # (G, 3) float64 LiDAR frame
    points_digest: tuple[int, float]
    times: dict[str, float]  # ms per stage
    flags: tuple[str, ...] = ()  # what the front end noticed about the scan
    eip_index: np.ndarray | None = None  # (M,) int64, each EIP's point in Scan.points (deskewing's times)


def peek(scans: Iterable[Scan]) -> tuple[Scan | None, Iterable[Scan]]:
    """The first scan of ``scans`` (None if there is none) and the scans, that one included; a
    list is returned as it is, an iterator is not consumed past its first item."""
    if isinstance(scans, (list, tuple)):
        return (scans[0] if scans else None), scans
    it = iter(scans)
    first = next(it, None)
    return first, (it if first is None else itertools.chain((first,), it))


def frame_workers(cfg: PipelineConfig) -> int:
    """``cfg.model.frame_workers``, or for 0: 2 on a CPU device with >= 2 cores, else 1."""
    if cfg.model.frame_workers > 0:
        return cfg.model.frame_workers
    return 2 if cfg.model.device == "cpu" and (os.cpu_count() or 1) >= 2 else 1


def torch_threads(cfg: PipelineConfig, workers: int) -> int:
    """``cfg.model.threads``, or for 0: the CPU count / ``workers`` (at least 1)."""
    if cfg.model.threads > 0:
        return cfg.model.threads
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _set_torch_threads(n: int) -> int:
    """Set torch's intra-op thread count; returns the previous one (``n`` where torch is not
    imported: the CPU defaults run without it, and it is not imported for this)."""
    if "torch" not in sys.modules:
        return n
    import torch

    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(n)
    return before


#: Scans queued to the front-end workers beyond one each. The consuming thread refines a keyframe
#: edge by ICP (~0.3-0.5 s, one core) about every 10-20 frames; with only ``workers`` scans in
#: flight the workers then finish theirs and wait, and a core idles; with more queued they go on
#: through the next scans. The results do not depend on it.
FRONT_END_LOOKAHEAD = 4


def parallel_front_ends(
    front_end: Callable[[Scan], FrontEnd],
    scans: Iterable[Scan],
    workers: int,
    threads: int,
    lookahead: int = FRONT_END_LOOKAHEAD,
) -> Iterator[tuple[Scan, FrontEnd]]:
    """``(scan, front_end(scan))`` in scan order, computing up to ``workers`` front ends at once in
    threads, each torch op on ``threads`` threads (restored afterwards), with up to
    ``workers + lookahead`` scans taken from ``scans`` and not yet yielded.

    On Ctrl-C (KeyboardInterrupt in the consuming thread) the scans already read (at most
    ``workers + lookahead``, well under a second of work) are finished and yielded in order, up to
    the first that failed, then the interrupt is raised again.
    """
    if workers < 1:
        from caelo_graph.errors import ConfigError

        raise ConfigError(f"frame workers must be >= 1, got {workers}")
    before = _set_torch_threads(threads)
    try:
        if workers == 1:
            for scan in scans:
                yield scan, front_end(scan)
            return
        pool = ThreadPoolExecutor(workers, thread_name_prefix="front-end")
        pending: deque[tuple[Scan, Future[FrontEnd]]] = deque()
        try:
            for scan in scans:
                pending.append((scan, pool.submit(front_end, scan)))
                if len(pending) >= workers + max(0, lookahead):
                    done, fut = pending.popleft()
                    yield done, fut.result()
            while pending:
                done, fut = pending.popleft()
                yield done, fut.result()
        except KeyboardInterrupt:
            pool.shutdown(wait=True)  # the scans already read: their front ends finish
            while pending and not pending[0][1].cancelled():
                done, fut = pending.popleft()
                if fut.exception() is not None:
                    break
                yield done, fut.result()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    finally:
        _set_torch_threads(before)
