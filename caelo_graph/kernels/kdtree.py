"""The compiled k-d tree of the keyframe ICP: an implicit balanced tree and a nearest-neighbour
search that tracks a moving query cloud (``frontend.kdtree._KdTracker``)."""

from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel
def tree_depth(m, leaf):  # noqa: ANN001
    """Depth of the :func:`kd_build` tree over ``m`` points with leaves of at most ``leaf``."""
    depth = 0
    s = m
    while s > leaf:
        s = (s + 1) // 2
        depth += 1
    return depth


@kernel
def point_d2(pts, t, qx, qy, qz):  # noqa: ANN001
    """Squared distance from ``(qx, qy, qz)`` to row ``t`` of (M, 3) ``pts``, with ``d = q - p`` summed
    ``(dx^2 + dy^2) + dz^2`` (Open3D's order, so the same bits)."""
    dx = qx - pts[t, 0]
    dy = qy - pts[t, 1]
    dz = qz - pts[t, 2]
    return (dx * dx + dy * dy) + dz * dz


@kernel
def push_children(st_i, sp, node, lo, mid, hi, left_near):  # noqa: ANN001
    """Push the children of ``node`` (``[lo, mid)`` and ``[mid, hi)``) onto the search stack at
    ``sp`` and ``sp + 1``: the near one (left where ``left_near``) last, so that it pops first."""
    if left_near:
        st_i[sp, 0], st_i[sp, 1], st_i[sp, 2] = 2 * node + 2, mid, hi
        st_i[sp + 1, 0], st_i[sp + 1, 1], st_i[sp + 1, 2] = 2 * node + 1, lo, mid
    else:
        st_i[sp, 0], st_i[sp, 1], st_i[sp, 2] = 2 * node + 1, lo, mid
        st_i[sp + 1, 0], st_i[sp + 1, 1], st_i[sp + 1, 2] = 2 * node + 2, mid, hi


@kernel
def kd_build(pts: np.ndarray, leaf: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An implicit, balanced k-d tree over (M, 3) float64 ``pts``.

    Node n covers ``perm[lo:hi]`` and splits it at ``mid = (lo + hi) // 2`` along ``dims[n]`` (the
    widest axis of its points): its children 2n + 1 (``[lo, mid)``, coordinates <= ``splits[n]``) and
    2n + 2 (``[mid, hi)``, coordinates >= ``splits[n]``); nodes of at most ``leaf`` points are
    leaves. Returns (perm (M,) int64, dims, splits, ``pts[perm]``).
    """
    m = pts.shape[0]
    depth = tree_depth(m, leaf)
    n_nodes = (1 << (depth + 1)) - 1
    dims = np.zeros(n_nodes, np.int64)
    splits = np.zeros(n_nodes, np.float64)
    perm = np.arange(m)
    stack = np.empty((2 * depth + 2, 3), np.int64)
    stack[0, 0], stack[0, 1], stack[0, 2] = 0, 0, m
    sp = 1
    while sp > 0:
        sp -= 1
        node, lo, hi = stack[sp, 0], stack[sp, 1], stack[sp, 2]
        if hi - lo <= leaf:
            continue
        dim = 0
        widest = -1.0
        for c in range(3):
            a = pts[perm[lo], c]
            b = a
            for t in range(lo + 1, hi):
                v = pts[perm[t], c]
                a = min(a, v)
                b = max(b, v)
            if b - a > widest:
                widest = b - a
                dim = c
        mid = (lo + hi) // 2
        left, right = lo, hi - 1  # Hoare's selection: perm[mid] to its place along dim
        while left < right:
            pivot = pts[perm[(left + right) // 2], dim]
            a, b = left, right
            while a <= b:
                while pts[perm[a], dim] < pivot:
                    a += 1
                while pts[perm[b], dim] > pivot:
                    b -= 1
                if a <= b:
                    t = perm[a]
                    perm[a] = perm[b]
                    perm[b] = t
                    a += 1
                    b -= 1
            if mid <= b:
                right = b
            elif mid >= a:
                left = a
            else:
                break
        dims[node] = dim
        splits[node] = pts[perm[mid], dim]
        stack[sp, 0], stack[sp, 1], stack[sp, 2] = 2 * node + 1, lo, mid
        stack[sp + 1, 0], stack[sp + 1, 1], stack[sp + 1, 2] = 2 * node + 2, mid, hi
        sp += 2
    ordered = np.empty((m, 3), np.float64)
    for t in range(m):
        for c in range(3):
            ordered[t, c] = pts[perm[t], c]
    return perm, dims, splits, ordered


@kernel
def _two_nearest(dims, splits, ordered, leaf, qx, qy, qz, r2, st_i, st_b):  # noqa: ANN001
    """The search of :func:`kd_track`: (the position in ``ordered`` of the nearest tree point to
    ``(qx, qy, qz)`` with squared distance below ``r2``, -1 where none; the second-smallest squared
    distance below ``r2``, else ``r2``), pruned by the second. ``st_i``, ``st_b``: the stack."""
    m = ordered.shape[0]
    best1 = r2
    best2 = r2
    b1 = -1
    st_i[0, 0], st_i[0, 1], st_i[0, 2] = 0, 0, m
    st_b[0] = 0.0
    sp = 1
    while sp > 0:
        sp -= 1
        if st_b[sp] >= best2:
            continue
        node, lo, hi = st_i[sp, 0], st_i[sp, 1], st_i[sp, 2]
        if hi - lo <= leaf:
            for t in range(lo, hi):
                d2 = point_d2(ordered, t, qx, qy, qz)
                if d2 < best1:
                    best2 = best1
                    best1 = d2
                    b1 = t
                elif d2 < best2:
                    best2 = d2
            continue
        dim = dims[node]
        diff = (qx if dim == 0 else qy if dim == 1 else qz) - splits[node]
        mid = (lo + hi) // 2
        bound = st_b[sp]
        push_children(st_i, sp, node, lo, mid, hi, diff < 0.0)
        st_b[sp] = max(bound, diff * diff)
        st_b[sp + 1] = bound
        sp += 2
    return b1, best2


@kernel
def kd_track(
    perm: np.ndarray,
    dims: np.ndarray,
    splits: np.ndarray,
    ordered: np.ndarray,
    leaf: int,
    query: np.ndarray,
    r2: float,
    eps: float,
    prev: np.ndarray,
    nearest: np.ndarray,
    others: np.ndarray,
) -> np.ndarray:
    """Each (Q, 3) ``query`` point's nearest tree point among those
    at squared distance ``(dx*dx + dy*dy) + dz*dz < r2`` (Open3D's sum, bit for bit): (Q,) int64
    index into the tree's cloud, -1 where none. A query is searched only when the state of the last
    calls cannot prove its answer; the state, updated in place:

    prev (Q, 3): the queries of the last call (the same cloud, moved since);
    nearest (Q,) int64: the nearest point found by the query's last search (-1: none within it);
    others (Q,) float64: a lower bound on the distance (m) from the query, where it is now, to every
        tree point but ``nearest``: at a search, the second-nearest distance, or sqrt(r2) when
        no second point lies within sqrt(r2); then less each call's displacement of the query.

    A query with ``nearest`` j whose distance now, ``r``, is below ``others`` (by 2 ``eps``, a
    margin far above rounding) still has j as its nearest (every other point is at ``>= others``);
    a query with ``others >= sqrt(r2)`` (by ``eps``) and j beyond ``r2`` (or none) has no point
    within ``sqrt(r2)``. The others are searched (2 nearest within ``sqrt(r2)``, pruned by the
    second) and their state reset. Ties of equal distance keep the first point found.
    """
    m = ordered.shape[0]
    nq = query.shape[0]
    out = np.full(nq, -1, np.int64)
    r = np.sqrt(r2)
    depth = tree_depth(m, leaf)
    st_i = np.empty((depth + 2, 3), np.int64)
    st_b = np.empty(depth + 2, np.float64)
    for i in range(nq):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        moved2 = point_d2(prev, i, qx, qy, qz)
        prev[i, 0], prev[i, 1], prev[i, 2] = qx, qy, qz
        lower = others[i] - np.sqrt(moved2)
        others[i] = lower
        j = nearest[i]
        if j >= 0:
            d2 = point_d2(ordered, j, qx, qy, qz)  # ``nearest`` holds positions in ``ordered``
            if np.sqrt(d2) < lower - 2.0 * eps:  # j is still the nearest
                if d2 < r2:
                    out[i] = perm[j]
                continue
            if lower - eps >= r and not d2 < r2:  # nothing within r
                continue
        elif lower - eps >= r:
            continue
        b1, best2 = _two_nearest(dims, splits, ordered, leaf, qx, qy, qz, r2, st_i, st_b)
        nearest[i] = b1
        others[i] = np.sqrt(best2)
        if b1 >= 0:
            out[i] = perm[b1]
    return out
