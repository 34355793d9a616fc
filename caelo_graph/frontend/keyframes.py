"""Keyframe selection by matching-pair transfer (CAE-LO section 3.4, eq. 6).

Frame 0 is the first keyframe. From a keyframe k, the set of keypoints that are still matched is
carried forward frame by frame through the RANSAC inlier pairs of the consecutive edges:

    S_{k+1} = { b : (a, b) in inliers(k, k+1) }                       (all inliers of the first edge)
    S_{m+1} = { b : (a, b) in inliers(m, m+1), a in S_m },  m > k     (eq. 6)

An index of frame m survives when it is the first element of an inlier pair of edge (m, m+1), and
it maps to that pair's second element. When the transfer into frame m+1 leaves an empty set, frame
m - the frame before the failed transfer - is the next keyframe, and the procedure restarts from
it. A failed edge (``success`` False) has no inlier pairs, so it always breaks the transfer.

Gap bounds (``KeyframeConfig``): the gap to the next keyframe is at least ``min_gap`` (default 1)
and at most ``max_gap`` (default 20, the authors' value, kept here): when the set is still
non-empty at frame k + max_gap, that frame is a keyframe. The last frame of a run is always a
keyframe.

Two equivalent front doors: :func:`select_keyframes` on a list of edges (batch) and
:class:`KeyframeSelector` for the streaming pipeline.
"""

from __future__ import annotations

import logging

import numpy as np

from caelo_graph.config import KeyframeConfig
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.types import Edge

log = logging.getLogger(__name__)


def _check_cfg(cfg: KeyframeConfig) -> None:
    if cfg.min_gap < 1 or cfg.max_gap < cfg.min_gap:
        raise ConfigError(
            f"keyframes: need 1 <= min_gap <= max_gap, got min_gap={cfg.min_gap}, max_gap={cfg.max_gap}"
        )


def _pairs(edge: Edge) -> np.ndarray:
    """The edge's inlier pairs as (P, 2) int64; empty for a failed edge."""
    if not edge.success:
        return np.zeros((0, 2), dtype=np.int64)
    p = np.asarray(edge.inlier_pairs, dtype=np.int64)
    return p.reshape(-1, 2)


def _start(edge: Edge) -> np.ndarray:
    """S in frame k+1 from keyframe k's first edge: the second elements of all its inlier pairs."""
    return np.unique(_pairs(edge)[:, 1])


def _transfer(S: np.ndarray, edge: Edge) -> np.ndarray:
    """eq. 6: the second elements of the edge's inlier pairs whose first element is in S."""
    p = _pairs(edge)
    if len(S) == 0 or len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(p[np.isin(p[:, 0], S), 1])


def _check_edge(edge: Edge, expect_i: int) -> None:
    if edge.i != expect_i or edge.j != edge.i + 1:
        raise GeometryError(
            f"keyframes: expected the consecutive edge ({expect_i}, {expect_i + 1}), "
            f"got ({edge.i}, {edge.j})"
        )


def select_keyframes(edges: list[Edge], n_frames: int, cfg: KeyframeConfig) -> list[int]:
    """Keyframe indices of a run of ``n_frames`` frames (eq. 6, batch form).

    Args:
        edges: the n_frames - 1 consecutive frame-to-frame edges, ``edges[m]`` = edge (m, m+1)
            with ``inlier_pairs`` (P, 2) int64 of (index in m, index in m+1).
        n_frames: number of frames (>= 1).
        cfg: ``max_gap`` / ``min_gap`` bounds on the keyframe gap.

    Returns:
        Sorted frame indices, starting with 0 and ending with n_frames - 1.

    Raises:
        GeometryError: the edges are not the consecutive chain (0, 1), (1, 2), ...
        ConfigError: bad gap bounds.
    """
    _check_cfg(cfg)
    if n_frames < 1:
        raise GeometryError(f"select_keyframes: n_frames must be >= 1, got {n_frames}")
    if len(edges) != n_frames - 1:
        raise GeometryError(
            f"select_keyframes: {n_frames} frames need {n_frames - 1} edges, got {len(edges)}"
        )
    for m, e in enumerate(edges):
        _check_edge(e, m)
    last = n_frames - 1
    keyframes = [0]
    c = 0
    while c < last:
        S = _start(edges[c])
        m = c + 1  # S lives in frame m
        if len(S) == 0:
            nxt = c  # the very first transfer failed: frame c itself is "the frame before"
        else:
            while True:
                if m - c >= cfg.max_gap or m == last:
                    nxt = m
                    break
                S = _transfer(S, edges[m])
                if len(S) == 0:
                    nxt = m
                    break
                m += 1
        nxt = min(max(nxt, c + cfg.min_gap), last)
        keyframes.append(nxt)
        c = nxt
    return keyframes


class KeyframeSelector:
    """Streaming form of :func:`select_keyframes` (same decisions, edge by edge).

    Push the consecutive edges (0, 1), (1, 2), ... in order; :meth:`finish` closes the run.

    Note: one edge can decide two keyframes at once - when a live transfer dies at a *failed*
    edge (m, m+1), both m (the frame before the failed transfer) and m+1 (the failed edge cannot
    start a transfer either) become keyframes. :meth:`push` then returns the later one; all
    decisions are in :attr:`keyframes` (streaming callers should diff that list).
    """

    def __init__(self, cfg: KeyframeConfig) -> None:
        _check_cfg(cfg)
        self._cfg = cfg
        self._keyframes: list[int] = [0]
        self._c = 0  # current keyframe
        self._S: np.ndarray | None = None  # live set, in frame self._next_i; None: not started
        self._dead_at: int | None = None  # frame before a failed transfer, waiting on min_gap
        self._next_i = 0

    @property
    def keyframes(self) -> list[int]:
        """Keyframes decided so far (a copy), ascending."""
        return list(self._keyframes)

    def _decide(self, k: int) -> None:
        self._keyframes.append(k)
        self._c = k
        self._S = None
        self._dead_at = None

    def _step(self, edge: Edge) -> None:
        m = edge.i
        c = self._c
        cfg = self._cfg
        if self._dead_at is None:
            S = _start(edge) if m == c else _transfer(self._S, edge)
            if len(S) == 0:
                # The transfer into m+1 failed: m is the next keyframe (at least c + min_gap).
                target = max(m, c + cfg.min_gap)
                if target == m:
                    self._decide(m)
                    self._step(edge)  # restart from keyframe m with this same edge
                    return
                self._dead_at = target
            else:
                self._S = S
                if m + 1 - c >= cfg.max_gap:
                    self._decide(m + 1)
                    return
        if self._dead_at is not None and m + 1 >= self._dead_at:
            self._decide(m + 1)

    def push(self, edge: Edge) -> int | None:
        """Feed edge (m, m+1) (m = 0, 1, ... in order); return the newest keyframe this edge
        decided, or None. Raises GeometryError on an out-of-order edge."""
        _check_edge(edge, self._next_i)
        self._next_i += 1
        before = len(self._keyframes)
        self._step(edge)
        return self._keyframes[-1] if len(self._keyframes) > before else None

    def finish(self, n_frames: int) -> list[int]:
        """All keyframes of a run of ``n_frames`` frames; the last frame is always one."""
        last = n_frames - 1
        if n_frames < 1 or last < self._keyframes[-1] or last > self._next_i:
            raise GeometryError(
                f"KeyframeSelector.finish: n_frames={n_frames} does not fit {self._next_i} edges "
                f"pushed and keyframes up to {self._keyframes[-1]}"
            )
        out = list(self._keyframes)
        if out[-1] != last:
            out.append(last)
        return out
