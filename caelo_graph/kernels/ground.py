"""Ground extraction kernels (section 4.3): candidates below the ground height, Open3D's voxel
centroids."""

from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel
def ground_points(points, z_max, r2_max):  # noqa: ANN001
    """The ground candidates of ``registration.extract_ground``: the rows of (N, 3) float64
    ``points`` with ``|p|^2 <= r2_max`` (finite and in range, as ``projection.in_range``: the
    squares summed x, y, z in that order) and ``z < z_max``, in input order: (G, 3) float64."""
    n = points.shape[0]
    keep = np.empty(n, np.bool_)
    g = 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        ok = (x * x + y * y + z * z) <= r2_max and z < z_max  # NaN compares False
        keep[i] = ok
        g += ok
    out = np.empty((g, 3), np.float64)
    r = 0
    for i in range(n):
        if keep[i]:
            out[r, 0], out[r, 1], out[r, 2] = points[i, 0], points[i, 1], points[i, 2]
            r += 1
    return out


@kernel
def voxel_grid_keys(pts, lo, v):  # noqa: ANN001
    """The voxel keys of ``registration._voxel_centroids``: (N,) int64 ``(i * n_j + j) * n_k + k``
    of the voxel ``floor((p - (lo - v * 0.5)) / v)`` of each point (Open3D's grid), computed as
    the numpy oracle does; and False instead when the grid's cell count reaches 2^62 (the caller
    takes the oracle's ``np.unique`` path). Sort the keys with numpy (numba's argsort is ~6x
    slower) and pass them to :func:`centroids_by_key`."""
    n = pts.shape[0]
    origin = np.empty(3, np.float64)
    for c in range(3):
        origin[c] = lo[c] - v * 0.5
    ijk = np.empty((n, 3), np.int64)
    size = np.zeros(3, np.int64)
    for i in range(n):
        for c in range(3):
            k = np.int64((pts[i, c] - origin[c]) / v)  # truncation = floor for q >= 0
            ijk[i, c] = k
            if k + 1 > size[c]:
                size[c] = k + 1
    keys = np.empty(n, np.int64)
    if float(size[0]) * float(size[1]) * float(size[2]) >= 2.0**62:
        return keys, False
    for i in range(n):
        keys[i] = (ijk[i, 0] * size[1] + ijk[i, 1]) * size[2] + ijk[i, 2]
    return keys, True


@kernel
def centroids_by_key(pts, keys, order):  # noqa: ANN001
    """(M, 3) float64 centroids of the points sharing a key, in key order (``order``: an argsort
    of ``keys``): a voxel's sum adds its points in input order, as ``np.bincount`` does, then is
    divided by their count, so the values are the numpy oracle's bit for bit."""
    n = pts.shape[0]
    inverse = np.empty(n, np.int64)
    m = -1
    prev = np.int64(0)
    for t in range(n):
        key = keys[order[t]]
        if t == 0 or key != prev:
            m += 1
            prev = key
        inverse[order[t]] = m
    m += 1
    sums = np.zeros((m, 3), np.float64)
    counts = np.zeros(m, np.int64)
    for i in range(n):
        u = inverse[i]
        counts[u] += 1
        for c in range(3):
            sums[u, c] += pts[i, c]
    for u in range(m):
        for c in range(3):
            sums[u, c] /= counts[u]
    return sums
