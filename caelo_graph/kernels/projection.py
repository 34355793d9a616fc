"""Ring projection kernels (eq. 1-2): the pixel of each point, last point wins."""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel


@kernel
def _pixel_xyz(points, index):  # noqa: ANN001
    """(P, 3) float32: the point ``index[p]`` of each pixel (float64 ``points`` cast), zero where -1."""
    npix = index.shape[0]
    xyz = np.zeros((npix, 3), np.float32)
    for p in range(npix):
        j = index[p]
        if j >= 0:
            xyz[p, 0] = np.float32(points[j, 0])
            xyz[p, 1] = np.float32(points[j, 1])
            xyz[p, 2] = np.float32(points[j, 2])
    return xyz


@kernel
def ring_index(points, rho, elev, azim, up, dv, dh, rows, cols, max_r2, clamp):  # noqa: ANN001
    """Pixel assignment of :func:`caelo_graph.frontend.projection.project_scan`, last point wins.

    points: (N, 3) float64; rho = hypot(x, y), elev = atan2(z, rho), azim = atan2(y, x): (N,)
    float64 (computed by numpy, so that the angles are numpy's, bit for bit). up, dv, dh: radians.
    max_r2: squared range limit; clamp: rows above the top row go to row 0 (else dropped).
    Returns (index (rows * cols,) int64: the last kept point of each pixel or -1, xyz
    (rows * cols, 3) float32: that point, zero where empty, n_kept).
    """
    n = points.shape[0]
    npix = rows * cols
    index = np.full(npix, -1, np.int64)
    kept = 0
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        r2 = x * x + y * y + z * z
        if not (r2 <= max_r2):  # NaN and inf fail
            continue
        if not (rho[i] > 0.0 or z != 0.0):
            continue
        row = np.floor((up - elev[i]) / dv + 0.5)
        if not (row < rows):
            continue
        if row < 0.0:
            if clamp:
                row = 0.0
            else:
                continue
        col = int(np.floor((math.pi - azim[i]) / dh)) % cols
        index[int(row) * cols + col] = i  # ascending i: the last point of a pixel wins
        kept += 1
    return index, _pixel_xyz(points, index), kept


@kernel
def ring_index_rows(points, row, azim, dh, rows, cols):  # noqa: ANN001
    """:func:`ring_index` with the rows given (``projection.ring_rows``, per-point beam rows).

    points: (N, 3) float64; row: (N,) int64 row of each point, -1 for a dropped one; azim =
    atan2(y, x): (N,) float64 (numpy's); dh: radians. Returns (index, xyz, n_kept) as
    :func:`ring_index`.
    """
    n = points.shape[0]
    npix = rows * cols
    index = np.full(npix, -1, np.int64)
    kept = 0
    for i in range(n):
        if row[i] < 0:
            continue
        col = int(np.floor((math.pi - azim[i]) / dh)) % cols
        index[row[i] * cols + col] = i  # ascending i: the last point of a pixel wins
        kept += 1
    return index, _pixel_xyz(points, index), kept
