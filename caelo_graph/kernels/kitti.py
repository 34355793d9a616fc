"""KITTI's vertical-angle correction (``io.kitti.correct_vertical_angle``)."""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel


@kernel
def vertical_correction(points, cos_t, sin_t):  # noqa: ANN001
    """``io.kitti.correct_vertical_angle``: each point rotated about ``k = p x z / |p x z|`` by
    the angle of ``cos_t``, ``sin_t`` (Rodrigues with k orthogonal to p: ``p cos + (k x p) sin``),
    points on the z axis (``|p x z| <= 1e-12``) left as they are.

    points: (N, 3) float64. Returns a new (N, 3) float64 array. Every product and sum is the
    oracle's, in its order (``np.cross`` with ``(0, 0, 1)``, the norm, the division): the same bits.
    """
    n = points.shape[0]
    out = np.empty((n, 3), np.float64)
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        k0 = y * 1.0 - z * 0.0  # p x (0, 0, 1)
        k1 = z * 0.0 - x * 1.0
        k2 = x * 0.0 - y * 0.0
        norm = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
        if not norm > 1e-12:
            out[i, 0] = x
            out[i, 1] = y
            out[i, 2] = z
            continue
        k0 /= norm
        k1 /= norm
        k2 /= norm
        out[i, 0] = x * cos_t + (k1 * z - k2 * y) * sin_t  # k x p
        out[i, 1] = y * cos_t + (k2 * x - k0 * z) * sin_t
        out[i, 2] = z * cos_t + (k0 * y - k1 * x) * sin_t
    return out
