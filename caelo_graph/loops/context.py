"""The place signature of a keyframe and its yaw: a polar context of the keyframe's EIPs.

As Scan Context (Kim & Kim, IROS 2018) builds one from a whole scan, the context is ``rings`` x
``sectors`` bins over the ground plane out to ``max_range_m``, each holding the highest EIP above
the road (``z + sensor_height_m``, 0 where empty). Its ring key (the mean of each ring) does not
change with yaw; the best column shift between two contexts gives the yaw of one sensor in the
other's axes (60 sectors: 6 deg steps). When RANSAC fails at that yaw, the best shift at least
90 deg from it is the second hypothesis (:func:`other_shift`). Why EIPs, why a second yaw:
``docs/design/loops.md``.

Frames: points in the LiDAR frame (x forward, y left, z up), metres; yaw in radians,
counter-clockwise about z.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np



def polar_context(
    points: np.ndarray, rings: int, sectors: int, max_range_m: float, sensor_height_m: float
) -> np.ndarray:
    """Scan Context of ``points`` (N, 3) LiDAR frame: (rings, sectors) float32.

    Bin (r, s) covers ranges ``[r, r + 1) * max_range_m / rings`` in the ground plane and azimuths
    ``[s, s + 1) * 2 pi / sectors`` counter-clockwise from +x; it holds the highest
    ``z + sensor_height_m`` among its points (clipped at 0), 0 where empty. A yaw of the sensor by
    ``+d`` moves the content ``d / (2 pi / sectors)`` columns towards lower sector indices.
    """
    p = np.asarray(points, dtype=np.float64)
    ctx = np.zeros((rings, sectors), dtype=np.float32)
    if len(p) == 0:
        return ctx
    rng = np.hypot(p[:, 0], p[:, 1])
    keep = np.isfinite(rng) & (rng < max_range_m) & np.isfinite(p[:, 2])
    p, rng = p[keep], rng[keep]
    ring = np.minimum((rng * (rings / max_range_m)).astype(np.int64), rings - 1)
    az = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
    sector = np.minimum((az * (sectors / (2 * np.pi))).astype(np.int64), sectors - 1)
    height = np.maximum(p[:, 2] + sensor_height_m, 0.0).astype(np.float32)
    np.maximum.at(ctx.reshape(-1), ring * sectors + sector, height)
    return ctx


def ring_key(context: np.ndarray) -> np.ndarray:
    """(rings,) float32 mean of each ring of a context: invariant to yaw (column shifts)."""
    return context.mean(axis=1).astype(np.float32)


def context_distances(query: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """(sectors,) Scan Context distance at every column shift (Kim & Kim 2018, eq. 5): entry
    ``s`` is the mean over sector columns with content in both of ``1 - cos`` between the query's
    columns rolled by ``s`` and the candidate's; 1.0 where no columns overlap."""
    S = query.shape[1]
    q = query / np.maximum(np.linalg.norm(query, axis=0, keepdims=True), 1e-9)
    c = candidate / np.maximum(np.linalg.norm(candidate, axis=0, keepdims=True), 1e-9)
    q_on = np.any(query > 0, axis=0)
    c_on = np.any(candidate > 0, axis=0)
    # rolled[s] = np.roll(q, s, axis=1) for every s: index (s, :, col) = q[:, (col - s) % S].
    idx = (np.arange(S)[None, :] - np.arange(S)[:, None]) % S
    rolled = q[:, idx].transpose(1, 0, 2)  # (S shifts, rings, S)
    cos = np.einsum("krc,rc->kc", rolled, c)
    both = q_on[idx] & c_on[None, :]
    n = both.sum(axis=1)
    return np.where(n > 0, np.sum(np.where(both, 1.0 - cos, 0.0), axis=1) / np.maximum(n, 1), 1.0)


def align_contexts(query: np.ndarray, candidate: np.ndarray) -> tuple[float, int]:
    """Scan Context distance and the best column shift (Kim & Kim 2018, eq. 5-6).

    Returns ``(d, shift)``: ``d`` in [0, 1], the minimum over all shifts of
    :func:`context_distances`; ``np.roll(query, shift, axis=1)`` then lines up with
    ``candidate``. 1.0 when no columns overlap.
    """
    dist = context_distances(query, candidate)
    best = int(np.argmin(dist))
    return float(dist[best]), best


def other_shift(query: np.ndarray, candidate: np.ndarray, shift: int, min_apart_deg: float = 90.0) -> int:
    """The best column shift at least ``min_apart_deg`` of yaw away from ``shift``: the second yaw
    hypothesis (step 3). A straight street seen from the other lane the other way looks much the
    same, facades on both sides, so the context's best shift can be off by ~180 deg."""
    S = query.shape[1]
    dist = context_distances(query, candidate)
    apart = np.abs(((np.arange(S) - shift + S / 2) % S) - S / 2) * (360.0 / S)
    dist = np.where(apart >= min_apart_deg, dist, np.inf)
    return int(np.argmin(dist))


def yaw_of_shift(shift: int, sectors: int) -> float:
    """Yaw (rad, in (-pi, pi]) of the query sensor in the candidate's axes from the best column
    shift of :func:`align_contexts`: rolling the query by ``shift`` columns undoes its yaw."""
    yaw = shift * (2 * np.pi / sectors)
    return float(np.arctan2(np.sin(yaw), np.cos(yaw)))


def yaw_pose(yaw: float) -> np.ndarray:
    """(4, 4) rotation about z by ``yaw`` (rad)."""
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def best_by_context(ctx: np.ndarray, contexts: list[np.ndarray], order: Iterable[int], max_distance: float,
                    keep: int) -> list[tuple[int, float, int]]:
    """Of the candidates ``order`` (indices into ``contexts``), the ``keep`` nearest to ``ctx`` by
    context distance (:func:`align_contexts`) below ``max_distance``: ``(index, distance, shift)``,
    nearest first."""
    scored = []
    for n in order:
        dist, shift = align_contexts(ctx, contexts[n])
        if dist <= max_distance:
            scored.append((int(n), dist, shift))
    scored.sort(key=lambda t: t[1])
    return scored[:keep]

