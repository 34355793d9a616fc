"""The keyframe ICP's Gauss-Newton normal equations summed in one pass over the kept pairs."""

from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel
def gn_accumulate(
    moved: np.ndarray,
    tgt: np.ndarray,
    normals: np.ndarray,
    idx: np.ndarray,
    weight: float,
    point: bool,
    H: np.ndarray,
    g: np.ndarray,
) -> None:
    """Add the pairs ``(moved[i], tgt[idx[i]])`` with
    ``idx[i] >= 0`` to the Gauss-Newton system ``H`` (6, 6; upper triangle only), ``g`` (6,) of
    ``frontend.icp._gn_step``, in place, each term weighted by ``weight``.

    point=False: the point-to-plane residual ``e = n . (p' - q)``, ``n = normals[idx[i]]``,
    ``J = [p' x n, n]``; point=True: the three point-to-point residuals of ``p' - q``, which are
    point-to-plane residuals with the unit axes as normals (row k of ``[-[p']x, I]`` is
    ``[p' x e_k, e_k]``). The same sums as ``frontend.icp._gn_step``'s, in another order (equal to rounding).
    """
    jac = np.empty(6)
    for i in range(moved.shape[0]):
        j = idx[i]
        if j < 0:
            continue
        px, py, pz = moved[i, 0], moved[i, 1], moved[i, 2]
        rx, ry, rz = px - tgt[j, 0], py - tgt[j, 1], pz - tgt[j, 2]
        for k in range(3 if point else 1):
            if point:
                nx = 1.0 if k == 0 else 0.0
                ny = 1.0 if k == 1 else 0.0
                nz = 1.0 if k == 2 else 0.0
            else:
                nx, ny, nz = normals[j, 0], normals[j, 1], normals[j, 2]
            e = (nx * rx + ny * ry) + nz * rz
            jac[0] = py * nz - pz * ny
            jac[1] = pz * nx - px * nz
            jac[2] = px * ny - py * nx
            jac[3], jac[4], jac[5] = nx, ny, nz
            for a in range(6):
                wa = weight * jac[a]
                g[a] += wa * e
                for b in range(a, 6):
                    H[a, b] += wa * jac[b]
