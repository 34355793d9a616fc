"""Information matrices (inverse covariances) of relative-pose measurements, GTSAM tangent order.

The tangent is GTSAM's ``xi = [rx, ry, rz, tx, ty, tz]`` (rotation first) and the perturbation is on
the right, ``T exp(xi)``, which is how ``gtsam.BetweenFactorPose3`` and ``gtsam.Pose3.retract``
read a (6, 6) information matrix. This is the one place where point correspondences (RANSAC
inliers, ICP correspondences) become a noise model: the front end (:mod:`caelo_graph.frontend.matching`,
:mod:`caelo_graph.frontend.icp`) builds its edges' information here, and the back end
(:mod:`caelo_graph.backend`) consumes it; neither imports the other. Pure numpy.
"""

from __future__ import annotations

import logging

import numpy as np

from caelo_graph import se3
from caelo_graph.errors import GeometryError

log = logging.getLogger(__name__)


def _positive_triplet(values: np.ndarray | float, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise GeometryError(f"{name}: expected 3 values (or one scalar), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise GeometryError(f"{name}: sigmas must be finite and > 0, got {arr.tolist()}")
    return arr


def information_from_sigmas(
    rot_sigmas_rad: np.ndarray | float, trans_sigmas_m: np.ndarray | float
) -> np.ndarray:
    """Diagonal (6, 6) float64 information ``diag(1/sigma^2)``, rotation first.

    rot_sigmas_rad: (3,) or scalar, standard deviations of [rx, ry, rz] in radians.
    trans_sigmas_m: (3,) or scalar, standard deviations of [tx, ty, tz] in metres (in the
    measured frame, i.e. frame j of an edge ``T_i_j``, because the perturbation is on the right).
    """
    rot = _positive_triplet(rot_sigmas_rad, "information_from_sigmas: rot_sigmas_rad")
    trans = _positive_triplet(trans_sigmas_m, "information_from_sigmas: trans_sigmas_m")
    return np.diag(1.0 / np.concatenate([rot, trans]) ** 2)


def information_from_point_pairs(
    src: np.ndarray,
    tgt: np.ndarray,
    T_tgt_src: np.ndarray,
    point_sigma_m: float | None,
    min_sigma_m: float = 1e-3,
) -> np.ndarray:
    """Gauss-Newton information of a rigid fit from point pairs, (6, 6) float64, rotation first.

    Residual of pair k (metres, in tgt's frame): ``r_k = R p_k + t - q_k`` with ``p_k = src[k]``,
    ``q_k = tgt[k]`` and ``T_tgt_src = [R, t]``. Perturbing the estimate on the right,
    ``T exp(xi)`` with ``xi = [w, v]``, gives to first order

        T exp(xi) p = R (p + w x p + v) + t = R p + t + R (-[p]x w + v),

    so ``d r_k / d xi = R [-[p_k]x, I]`` (3, 6) (:func:`caelo_graph.se3.point_jacobians`). With
    isotropic point noise sigma the information is

        Lambda = sum_k J_k^T J_k / sigma^2 = sum_k [[-[p]x^2, [p]x], [-[p]x, I]] / sigma^2,

    where R has cancelled (``R^T R = I``): the information lives in src's frame (frame j of an edge
    ``T_i_j`` whose src cloud is frame j and tgt cloud is frame i), as GTSAM's BetweenFactorPose3
    expects. Points spread along one line leave the rotation about that line unobserved (a zero
    row/column): such an information is singular and the pose graph rejects it.

    Args:
        src: (P, 3) float64 points in the source frame (metres), P >= 3.
        tgt: (P, 3) float64 corresponding points in the target frame (metres).
        T_tgt_src: (4, 4) float64 estimate mapping src points into tgt.
        point_sigma_m: standard deviation of each residual coordinate (metres); ``None`` estimates
            it from the residuals as their RMS per coordinate, ``sqrt(mean(r^2))`` over all 3P
            coordinates, floored at ``min_sigma_m``.
        min_sigma_m: floor for the estimated sigma (metres).

    Raises:
        GeometryError: mismatched or too few points, NaNs, non-SE(3) T_tgt_src, sigma <= 0.
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or tgt.shape != src.shape:
        raise GeometryError(
            f"information_from_point_pairs: src and tgt must both be (P, 3), got {src.shape} and "
            f"{tgt.shape}"
        )
    if len(src) < 3:
        raise GeometryError(f"information_from_point_pairs: need at least 3 pairs, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(tgt))):
        raise GeometryError("information_from_point_pairs: points contain NaN or infinite values")
    T = np.asarray(T_tgt_src, dtype=np.float64)
    if T.shape != (4, 4):
        raise GeometryError(
            f"information_from_point_pairs: T_tgt_src must be (4, 4), got {T.shape}"
        )
    se3.check_se3(T, name="information_from_point_pairs: T_tgt_src")
    if point_sigma_m is None:
        residuals = se3.transform_points(T, src) - tgt
        sigma = max(float(np.sqrt(np.mean(residuals**2))), float(min_sigma_m))
    else:
        sigma = float(point_sigma_m)
    if not np.isfinite(sigma) or sigma <= 0:
        raise GeometryError(f"information_from_point_pairs: point sigma must be > 0, got {sigma}")
    # the sum in closed form, from S = sum p p^T and m = sum p: -[p]x^2 = |p|^2 I - p p^T (its
    # diagonal y^2 + z^2, ... summed as such: no cancellation), sum [p]x = [m]x
    S, m = src.T @ src, src.sum(axis=0)
    info = np.zeros((6, 6))
    info[:3, :3] = -S
    info[0, 0], info[1, 1], info[2, 2] = S[1, 1] + S[2, 2], S[0, 0] + S[2, 2], S[0, 0] + S[1, 1]
    mx = np.array([[0.0, -m[2], m[1]], [m[2], 0.0, -m[0]], [-m[1], m[0], 0.0]])
    info[:3, 3:], info[3:, :3] = mx, mx.T
    info[3:, 3:] = len(src) * np.eye(3)
    return info / sigma**2


def information_from_correspondences(
    src: np.ndarray,
    tgt: np.ndarray,
    T_tgt_src: np.ndarray,
    sigma_floor_m: float,
    what: str = "edge",
) -> np.ndarray:
    """The noise model of a RANSAC or ICP edge, from its final correspondences (the one place).

    :func:`information_from_point_pairs` with the point sigma estimated from the residuals
    ``T src - tgt`` (their RMS per coordinate) and floored at ``sigma_floor_m``: the front end's
    floors are ``MatchingConfig.point_sigma_floor_m`` and
    ``RegistrationConfig.point_sigma_floor_m``.
    Input that gives no information (fewer than 3 pairs, NaNs) gives a zero matrix and a logged
    warning naming ``what``; collinear points give a singular one (the pose graph refuses it).

    src, tgt: (P, 3) float64 paired points; T_tgt_src: (4, 4). Returns (6, 6), GTSAM order.
    """
    try:
        return information_from_point_pairs(src, tgt, T_tgt_src, None, min_sigma_m=sigma_floor_m)
    except GeometryError as err:
        log.warning("%s: information failed (%s); using zeros", what, err)
        return np.zeros((6, 6))
