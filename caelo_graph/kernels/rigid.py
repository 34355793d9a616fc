"""Rigid fits on paired points: the Cauchy-weighted refit of an edge in one compiled call."""

from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel
def cauchy_refit(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, scale: float, iterations: int,
                 tol: float, out: np.ndarray) -> int:
    """``T`` (``T_tgt_src``, 4x4) refit on the pairs ``src[k] <-> tgt[k]`` by iteratively reweighted
    least squares with Cauchy weights ``w_k = 1 / (1 + (r_k / scale)^2)``, ``r_k = |T src_k - tgt_k|``
    at the current ``T``; each round a weighted Kabsch fit (``caelo_graph.se3.kabsch``: centroids,
    ``H = sum w_k (src_k - c_s)(tgt_k - c_t)^T = U S V^T``, ``R = V diag(1, 1, d) U^T``). Up to
    ``iterations`` rounds (one unweighted fit where ``scale`` is 0), ending once no entry of
    ``[R | t]`` moves by ``tol`` or more. The same fit as the numpy loop of
    ``frontend.deskew.refit_edge`` (sums in another order: equal to rounding). Writes ``out``
    (4, 4); returns the rounds run."""
    n = src.shape[0]
    R = T[:3, :3].copy()
    t = T[:3, 3].copy()
    w = np.ones(n)
    H = np.zeros((3, 3))
    rounds = max(iterations, 1) if scale > 0 else 1
    done = 0
    for _ in range(rounds):
        done += 1
        sw, cs, ct = 0.0, np.zeros(3), np.zeros(3)
        for k in range(n):
            if scale > 0:
                r2 = 0.0
                for a in range(3):
                    e = R[a, 0] * src[k, 0] + R[a, 1] * src[k, 1] + R[a, 2] * src[k, 2] + t[a] - tgt[k, a]
                    r2 += e * e
                w[k] = 1.0 / (1.0 + r2 / (scale * scale))
            sw += w[k]
            for a in range(3):
                cs[a] += w[k] * src[k, a]
                ct[a] += w[k] * tgt[k, a]
        cs /= sw
        ct /= sw
        H[:, :] = 0.0
        for k in range(n):
            wk = w[k] / sw
            for a in range(3):
                da = src[k, a] - cs[a]
                for b in range(3):
                    H[a, b] += da * (tgt[k, b] - ct[b]) * wk
        U, _, Vt = np.linalg.svd(H)
        V, Ut = Vt.T.copy(), U.T.copy()
        D = np.eye(3)
        if np.linalg.det(V @ Ut) < 0:
            D[2, 2] = -1.0
        R_new = V @ D @ Ut
        t_new = ct - R_new @ cs
        step = max(np.abs(R_new - R).max(), np.abs(t_new - t).max())
        R, t = R_new, t_new
        if step < tol:
            break
    out[:, :] = 0.0
    out[:3, :3] = R
    out[:3, 3] = t
    out[3, 3] = 1.0
    return done
