"""Descriptor matching and RANSAC rigid fits between two frames (CAE-LO sections 3.4 and 4.2).

Pipeline of one frame-to-frame edge (:func:`match_frames`):

1. nearest neighbours in the 60-D descriptor space (L2), one-way by default as in the authors'
   code (for every keypoint of frame i its nearest keypoint of frame j), optionally mutual;
2. RANSAC on 3-point minimal samples with the paper's parameters: inlier threshold 1.0 m, at least
   100 and at most 10,000 hypotheses, early stop on the standard confidence criterion;
3. a least-squares (Kabsch) refit on the inliers, re-scored and refitted once more;
4. an information matrix from the inlier pairs (Gauss-Newton, :mod:`caelo_graph.frontend.information`).

Frames: ``T_i_j`` maps points of frame j into frame i (``p_i = T_i_j p_j``); in the rigid fits the
*source* cloud is frame j and the *target* cloud is frame i, so ``T_tgt_src = T_i_j``. Every rigid
fit is :func:`caelo_graph.se3.kabsch`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from caelo_graph import se3
from caelo_graph.config import MatchingConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.information import information_from_correspondences
from caelo_graph.frontend.projection import MAX_RANGE_M, in_range
from caelo_graph.frontend.voxels import check_cloud
from caelo_graph.types import Descriptors, Edge, Keypoints

log = logging.getLogger(__name__)

#: Hypotheses evaluated per vectorised batch in :func:`ransac_rigid`.
RANSAC_BATCH = 100
_CHUNK = 128  # query rows a block in _nearest (1 MB of float64 products for 1,024 data rows)


# ---------------------------------------------------------------------------------------------
# descriptor matching
# ---------------------------------------------------------------------------------------------


def _nearest(query: np.ndarray, data: np.ndarray) -> np.ndarray:
    """(Q,) int64 index of the nearest row of ``data`` (L2) for every row of ``query``.

    The nearest row maximises ``q.d - |d|^2 / 2`` (``|q|^2`` is constant per query row), computed
    in float64, ``_CHUNK`` query rows at a time into one reused buffer: the product is written
    there by BLAS and the offset subtracted in place, so no (Q, D) temporaries are made (~2.5x
    faster than ``argmin(|d|^2 - 2 q.d)`` with its two temporaries, on 1024 x 1024 x 60). The
    same choices as that form, bit for bit: halving is exact in binary floating point, so
    ``q.d - |d|^2/2`` is exactly ``-(|d|^2 - 2 q.d) / 2``. Ties go to the lowest index
    (``argmax``), so the result is deterministic.
    """
    half = 0.5 * np.einsum("ij,ij->i", data, data)
    out = np.empty(len(query), dtype=np.int64)
    buf = np.empty((min(_CHUNK, len(query)), len(data)), dtype=np.float64)
    for s in range(0, len(query), _CHUNK):
        q = query[s : s + _CHUNK]
        g = buf[: len(q)]
        np.matmul(q, data.T, out=g)  # the same product as ``q @ data.T``
        g -= half
        out[s : s + _CHUNK] = np.argmax(g, axis=1)
    return out


def match_descriptors(
    desc_src: np.ndarray, desc_tgt: np.ndarray, mutual: bool = False
) -> np.ndarray:
    """Nearest neighbours in descriptor space (L2), CAE-LO section 4.2.

    Args:
        desc_src: (K1, D) descriptors (D = 60 for CAE-LO), any float dtype.
        desc_tgt: (K2, D) descriptors.
        mutual: False: for every src row its nearest tgt row (one-way, the authors' code; K1
            pairs). True: keep only pairs that are also each other's nearest neighbour from tgt
            to src (at most min(K1, K2) pairs).

    Returns:
        (P, 2) int64 ``(index in src, index in tgt)``, sorted by src index. Empty (0, 2) when
        either side is empty.

    Raises:
        GeometryError: not 2-D, different descriptor lengths, NaNs.
    """
    a = np.asarray(desc_src, dtype=np.float64)
    b = np.asarray(desc_tgt, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise GeometryError(
            f"match_descriptors: expected (K1, D) and (K2, D) descriptors, got {a.shape} and {b.shape}"
        )
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise GeometryError("match_descriptors: descriptors contain NaN or infinite values")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    fwd = _nearest(a, b)
    src_idx = np.arange(len(a), dtype=np.int64)
    if mutual:
        back = _nearest(b, a)
        keep = back[fwd] == src_idx
        src_idx, fwd = src_idx[keep], fwd[keep]
    return np.stack([src_idx, fwd], axis=1).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# rigid fits
# ---------------------------------------------------------------------------------------------


def estimate_rigid(
    src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Least-squares rigid transform, :func:`caelo_graph.se3.kabsch` after checking its input.

    Minimises ``sum_k w_k |R src_k + t - tgt_k|^2`` over rotations R (det +1) and translations t.

    Args:
        src: (P, 3) float64 points, source frame (metres), P >= 3, not all collinear.
        tgt: (P, 3) float64 corresponding points, target frame.
        weights: optional (P,) non-negative weights (at least 3 positive).

    Returns:
        (4, 4) float64 ``T_tgt_src`` (maps src points onto tgt).

    Raises:
        GeometryError: shapes differ, fewer than 3 pairs, bad weights, NaNs.
    """
    src = check_cloud(src, "estimate_rigid: src")
    tgt = check_cloud(tgt, "estimate_rigid: tgt")
    if src.shape != tgt.shape:
        raise GeometryError(f"estimate_rigid: src {src.shape} and tgt {tgt.shape} differ in shape")
    if weights is None:
        w = np.ones(len(src))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(src),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise GeometryError(f"estimate_rigid: weights must be ({len(src)},) finite and >= 0")
    if np.count_nonzero(w) < 3:
        raise GeometryError(
            f"estimate_rigid: need at least 3 weighted pairs, got {np.count_nonzero(w)}"
        )
    return se3.kabsch(src, tgt, w)


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac_rigid`.

    T: (4, 4) float64 ``T_tgt_src`` after the least-squares refit on the inliers (identity when
        no valid hypothesis was found).
    inlier_mask: (P,) bool, pairs whose residual under T is below the inlier threshold.
    iterations: number of hypotheses drawn (degenerate samples included).
    """

    T: np.ndarray
    inlier_mask: np.ndarray
    iterations: int

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier_mask))


def required_iterations(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """Standard RANSAC bound ``N = log(1 - p) / log(1 - w^s)`` (inf when w = 0, 0 when w = 1)."""
    w_s = float(inlier_ratio) ** sample_size
    if w_s <= 0.0:
        return math.inf
    if w_s >= 1.0:
        return 0.0
    return math.log(1.0 - confidence) / math.log(1.0 - w_s)


def _degenerate(tri: np.ndarray, min_rel_area: float = 1e-2) -> np.ndarray:
    """(B, 3, 3) triangles -> (B,) bool: repeated or (nearly) collinear points.

    |cross(b - a, c - a)| (twice the area) below ``min_rel_area`` times the squared longest side,
    i.e. the triangle's smallest angle is below ~0.6 deg, or the longest side is below 1 mm.
    """
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    e3 = tri[:, 2] - tri[:, 1]
    cross = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest2 = np.max(np.stack([(e1**2).sum(1), (e2**2).sum(1), (e3**2).sum(1)], axis=1), axis=1)
    return (longest2 < 1e-6) | (cross < min_rel_area * longest2)


def _check_ransac_inputs(
    src_pts: np.ndarray,
    tgt_pts: np.ndarray,
    threshold_m: float,
    min_iterations: int,
    max_iterations: int,
    confidence: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``(src, tgt)`` as (P, 3) float64 arrays; GeometryError for bad shapes or parameters."""
    src = check_cloud(src_pts, "ransac_rigid: src_pts")
    tgt = check_cloud(tgt_pts, "ransac_rigid: tgt_pts")
    if src.shape != tgt.shape:
        raise GeometryError(f"ransac_rigid: src {src.shape} and tgt {tgt.shape} differ in shape")
    if not threshold_m > 0:
        raise GeometryError(f"ransac_rigid: threshold_m must be > 0, got {threshold_m}")
    if not 0 < confidence < 1:
        raise GeometryError(f"ransac_rigid: confidence must be in (0, 1), got {confidence}")
    if min_iterations < 1 or max_iterations < min_iterations:
        raise GeometryError(
            f"ransac_rigid: need 1 <= min_iterations <= max_iterations, got {min_iterations}, "
            f"{max_iterations}"
        )
    return src, tgt


def _score_hypotheses(
    src: np.ndarray, tgt: np.ndarray, srcT: np.ndarray, tgtT: np.ndarray, idx: np.ndarray, thr2: float
) -> tuple[np.ndarray, np.ndarray]:
    """Hypotheses from the (B, 3) minimal samples ``idx``: ``(counts, Ts)``, (B,) int64 inlier counts
    and (B, 4, 4) Kabsch fits; a degenerate sample (:func:`_degenerate`) counts 0 with T = 0.

    ``srcT``, ``tgtT``: the (3, P) C-contiguous transposes of ``src``, ``tgt``; ``thr2``: the
    squared inlier threshold.
    """
    B = len(idx)
    s3 = src[idx]  # (B, 3, 3)
    t3 = tgt[idx]
    valid = ~(_degenerate(s3) | _degenerate(t3))
    counts = np.zeros(B, dtype=np.int64)
    Ts = np.zeros((B, 4, 4))
    if np.any(valid):
        Tv = se3.kabsch(s3[valid], t3[valid])
        # (b, 3, P) residuals R_b src^T + t_b - tgt^T, by batched matmul.
        r = Tv[:, :3, :3] @ srcT + (Tv[:, :3, 3:] - tgtT)
        d2 = np.einsum("bkp,bkp->bp", r, r)
        counts[valid] = (d2 < thr2).sum(axis=1)
        Ts[valid] = Tv
    return counts, Ts


def _search(
    src: np.ndarray,
    tgt: np.ndarray,
    rng: np.random.Generator,
    thr2: float,
    min_iterations: int,
    max_iterations: int,
    confidence: float,
) -> tuple[np.ndarray | None, int]:
    """The hypothesis search of :func:`ransac_rigid`: ``(best T or None, hypotheses drawn)``.

    Samples are drawn and scored in batches of :data:`RANSAC_BATCH`; the stopping rule is then
    applied hypothesis by hypothesis, so the count is that of a sequential RANSAC.
    """
    P = len(src)
    srcT = np.ascontiguousarray(src.T)  # (3, P)
    tgtT = np.ascontiguousarray(tgt.T)
    best_count = 0
    best_T: np.ndarray | None = None
    drawn = 0
    stop_at = float(max_iterations)
    while drawn < max_iterations:
        B = min(RANSAC_BATCH, max_iterations - drawn)
        idx = rng.integers(0, P, size=(B, 3))
        counts, Ts = _score_hypotheses(src, tgt, srcT, tgtT, idx, thr2)
        for b in range(B):
            n = drawn + b + 1
            if counts[b] > best_count:
                best_count = int(counts[b])
                best_T = Ts[b]
                need = required_iterations(best_count / P, confidence)
                stop_at = max(float(min_iterations), min(float(max_iterations), need))
            if n >= stop_at:
                return best_T, n
        drawn += B
    return best_T, drawn


def _inliers(T: np.ndarray, src: np.ndarray, tgt: np.ndarray, thr2: float) -> np.ndarray:
    """(P,) bool: pairs with ``|T src_k - tgt_k|^2 < thr2``."""
    r = se3.transform_points(T, src) - tgt
    return (r**2).sum(axis=1) < thr2


def _refit(
    T: np.ndarray, src: np.ndarray, tgt: np.ndarray, thr2: float, refits: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(T, inlier mask)`` after up to ``refits`` least-squares refit / re-score rounds on the
    inliers; a round that loses inliers is discarded, and an unchanged inlier set ends the rounds."""
    mask = _inliers(T, src, tgt, thr2)
    for _ in range(refits):
        if np.count_nonzero(mask) < 3:
            break
        try:
            T_new = estimate_rigid(src[mask], tgt[mask])
        except GeometryError:
            break
        mask_new = _inliers(T_new, src, tgt, thr2)
        if np.count_nonzero(mask_new) < np.count_nonzero(mask):
            break
        converged = np.array_equal(mask_new, mask)
        T, mask = T_new, mask_new
        if converged:
            break
    return T, mask


def _reweighted_refit(
    T: np.ndarray, s_in: np.ndarray, t_in: np.ndarray, scale_m: float, iterations: int
) -> np.ndarray:
    """``T`` after ``iterations`` rounds of least squares on the inlier pairs ``s_in <-> t_in``
    with Cauchy weights ``w_k = 1 / (1 + (r_k / scale_m)^2)`` (IRLS); stops early on a failed fit."""
    for _ in range(iterations):
        r = np.linalg.norm(se3.transform_points(T, s_in) - t_in, axis=1)
        try:
            T = estimate_rigid(s_in, t_in, weights=1.0 / (1.0 + (r / scale_m) ** 2))
        except GeometryError:
            break
    return T


def ransac_rigid(
    src_pts: np.ndarray,
    tgt_pts: np.ndarray,
    rng: np.random.Generator,
    threshold_m: float = 1.0,
    min_iterations: int = 100,
    max_iterations: int = 10000,
    confidence: float = 0.999,
    refits: int = 2,
    robust_scale_m: float = 0.0,
    robust_iterations: int = 10,
) -> RansacResult:
    """RANSAC rigid fit on putative pairs ``src_pts[k] <-> tgt_pts[k]`` (CAE-LO section 4.2).

    Hypotheses come from 3-pair minimal samples (Kabsch); samples with a repeated or nearly
    collinear triangle in either cloud are degenerate: they count as drawn but are not scored.
    A pair is an inlier when ``|T src_k - tgt_k| < threshold_m`` (paper: 1.0 m); the hypothesis with
    the most inliers wins (ties: the earliest).

    Stopping criterion: after hypothesis n (1-based), with w the best inlier ratio so far, stop when
    ``n >= max(min_iterations, min(max_iterations, N(w)))`` where

        N(w) = log(1 - p) / log(1 - w^3),  p = ``confidence`` (0.999),

    the number of draws that contain at least one all-inlier sample with probability p. The paper's
    bounds are min 100, max 10,000. Hypotheses are built and scored in batches of
    :data:`RANSAC_BATCH` (einsum), and the criterion is then applied hypothesis by hypothesis, so
    the reported count is that of a sequential RANSAC drawing the same samples.

    Finally T is refit by least squares on the inliers, re-scored, and refit again (``refits``
    rounds; a round that loses inliers is discarded). With ``robust_scale_m = c > 0`` the refit
    goes on as iteratively reweighted least squares on the inliers with Cauchy weights
    ``w_k = 1 / (1 + (r_k / c)^2)`` (``robust_iterations`` rounds): a 1 m inlier band is wide
    for keypoints that sample a surface 0.1-0.5 m apart, and the wrong-but-close matches inside
    it bias a plain refit (measured on KITTI 00: mean RTE 0.16 m plain, 0.03 m with c = 0.15 m).
    The inlier set is then re-scored at ``threshold_m`` for the final T.

    Args:
        src_pts: (P, 3) float64 source points (metres).
        tgt_pts: (P, 3) float64 target points, same P.
        rng: the sampler; same input and same generator state give the same result.
        threshold_m: inlier distance (metres).
        min_iterations, max_iterations: bounds on the number of hypotheses.
        confidence: p of the stopping criterion, in (0, 1).
        refits: least-squares refit / re-score rounds after the search.
        robust_scale_m, robust_iterations: the Cauchy scale c (metres; 0: no reweighted refit)
            and its rounds.

    Returns:
        :class:`RansacResult` with ``T = T_tgt_src``. Fewer than 3 pairs: identity, no inliers,
        0 iterations.

    Raises:
        GeometryError: bad shapes or parameters.
    """
    src, tgt = _check_ransac_inputs(
        src_pts, tgt_pts, threshold_m, min_iterations, max_iterations, confidence
    )
    P = len(src)
    if P < 3:
        return RansacResult(np.eye(4), np.zeros(P, dtype=bool), 0)
    thr2 = float(threshold_m) ** 2
    best_T, drawn = _search(src, tgt, rng, thr2, min_iterations, max_iterations, confidence)
    if best_T is None:
        return RansacResult(np.eye(4), np.zeros(P, dtype=bool), drawn)
    T, mask = _refit(best_T.copy(), src, tgt, thr2, refits)
    if robust_scale_m > 0 and np.count_nonzero(mask) >= 3:
        T = _reweighted_refit(T, src[mask], tgt[mask], robust_scale_m, robust_iterations)
        mask = _inliers(T, src, tgt, thr2)
    return RansacResult(T, mask, drawn)


# ---------------------------------------------------------------------------------------------
# frame-to-frame edges
# ---------------------------------------------------------------------------------------------


def _failed_edge(i: int, j: int, ratio: float, iterations: int) -> Edge:
    return Edge(
        i=i,
        j=j,
        T_i_j=np.eye(4),
        information=np.zeros((6, 6)),
        inlier_pairs=np.zeros((0, 2), dtype=np.int64),
        inlier_ratio=float(ratio),
        iterations=int(iterations),
        kind="ransac",
        success=False,
    )


def _check_frames(kp_i: Keypoints, desc_i: Descriptors, kp_j: Keypoints, desc_j: Descriptors) -> None:
    """GeometryError where a frame's keypoints and descriptors differ in length."""
    for name, kp, desc in (("i", kp_i, desc_i), ("j", kp_j, desc_j)):
        if len(kp.xyz) != len(desc.values):
            raise GeometryError(
                f"match_frames: frame {name} has {len(kp.xyz)} keypoints but "
                f"{len(desc.values)} descriptors"
            )


def _in_range_matches(
    i: int, j: int, kp_i: Keypoints, desc_i: Descriptors, kp_j: Keypoints, desc_j: Descriptors,
    mutual: bool,
) -> np.ndarray | None:
    """(P, 2) int64 descriptor matches (index in i, index in j) among the keypoints within
    :data:`MAX_RANGE_M` of their sensor; None where a frame has none."""
    # Keypoints beyond MAX_RANGE_M (or not finite) take no part: they are no LiDAR returns, and
    # one far point would dominate every rigid fit it enters. Ring keypoints never are.
    keep_i, keep_j = in_range(kp_i.xyz), in_range(kp_j.xyz)
    n_i, n_j = int(keep_i.sum()), int(keep_j.sum())
    if n_i == 0 or n_j == 0:
        log.warning("edge (%d, %d): no keypoints (%d, %d)", i, j, n_i, n_j)
        return None
    if n_i == len(kp_i) and n_j == len(kp_j):
        return match_descriptors(desc_i.values, desc_j.values, mutual=mutual)
    log.debug("edge (%d, %d): dropping %d + %d keypoints beyond %g m", i, j,
              len(kp_i) - n_i, len(kp_j) - n_j, MAX_RANGE_M)
    idx_i, idx_j = np.flatnonzero(keep_i), np.flatnonzero(keep_j)
    sub = match_descriptors(desc_i.values[idx_i], desc_j.values[idx_j], mutual=mutual)
    return np.stack([idx_i[sub[:, 0]], idx_j[sub[:, 1]]], axis=1).astype(np.int64)


def _fit_edge(
    i: int, j: int, kp_i: Keypoints, kp_j: Keypoints, pairs: np.ndarray, cfg: MatchingConfig,
    rng: np.random.Generator,
) -> Edge:
    """The edge of :func:`match_frames` from its (P, 2) matches: RANSAC with src = keypoints of j,
    tgt = keypoints of i, then the information of the inlier pairs; failed below ``cfg``'s
    minimum of inliers."""
    need = max(int(cfg.min_inliers), 3)
    tgt = np.asarray(kp_i.xyz, dtype=np.float64)[pairs[:, 0]]
    src = np.asarray(kp_j.xyz, dtype=np.float64)[pairs[:, 1]]
    res = ransac_rigid(
        src,
        tgt,
        rng,
        threshold_m=cfg.inlier_threshold_m,
        min_iterations=cfg.min_iterations,
        max_iterations=cfg.max_iterations,
        confidence=cfg.confidence,
        robust_scale_m=cfg.refine_scale_m,
        robust_iterations=cfg.refine_iterations,
    )
    n_in = res.n_inliers
    ratio = n_in / len(pairs)
    if n_in < need:
        log.warning("edge (%d, %d): %d inliers < %d of %d matches", i, j, n_in, need, len(pairs))
        return _failed_edge(i, j, ratio, res.iterations)
    m = res.inlier_mask
    info = information_from_correspondences(
        src[m], tgt[m], res.T, cfg.point_sigma_floor_m, f"edge ({i}, {j})"
    )
    return Edge(
        i=i,
        j=j,
        T_i_j=res.T,
        information=info,
        inlier_pairs=pairs[m].astype(np.int64),
        inlier_ratio=float(ratio),
        iterations=int(res.iterations),
        kind="ransac",
        success=True,
    )


def match_frames(
    i: int,
    j: int,
    kp_i: Keypoints,
    desc_i: Descriptors,
    kp_j: Keypoints,
    desc_j: Descriptors,
    cfg: MatchingConfig,
    rng: np.random.Generator,
) -> Edge:
    """Frame-to-frame edge by descriptor matching and RANSAC (CAE-LO sections 3.4, 4.2).

    Matches are nearest neighbours from frame i's descriptors to frame j's (one-way unless
    ``cfg.mutual``), among the keypoints within :data:`~caelo_graph.frontend.projection.MAX_RANGE_M`
    of their sensor (the others, absurd points, are dropped); RANSAC (:func:`ransac_rigid` with
    ``cfg``'s threshold / iteration bounds / confidence) fits ``T_i_j`` with src = keypoints of j,
    tgt = keypoints of i.

    Information: :func:`caelo_graph.frontend.information.information_from_correspondences` on the inlier
    pairs at the refit ``T_i_j``, with a per-coordinate point sigma equal to the RMS of the inlier
    residual coordinates, floored at ``cfg.point_sigma_floor_m`` (5 cm). The RMS measures what
    actually limits a keypoint match - the two frames sample a surface at different points, so
    matched keypoints are typically 0.1-0.5 m apart - and the floor keeps a handful of lucky
    inliers from claiming centimetre accuracy (the HDL-64E's range noise is ~2 cm). Pairs are
    treated as independent, so the information is optimistic when inliers are many; the back
    end's robust kernel and relative weighting absorb that.

    Args:
        i, j: frame indices (the edge measures frame j in frame i).
        kp_i, kp_j: keypoints, ``xyz`` (K, 3) float64 in each frame's LiDAR frame.
        desc_i, desc_j: descriptors, ``values`` (K, 60), rows aligned with the keypoints.
        cfg: the matching section of the config.
        rng: RANSAC's sampler.

    Returns:
        :class:`Edge` with kind "ransac": ``T_i_j`` (4, 4), ``inlier_pairs`` (P, 2) int64 of
        (index in i, index in j), ``inlier_ratio`` = inliers / matches, ``iterations``, and
        ``information`` (6, 6) in GTSAM order. ``success`` is False when there are fewer than
        ``max(cfg.min_inliers, 3)`` matches or inliers; such an edge has ``T_i_j`` = identity (a
        placeholder: the pipeline substitutes a constant-velocity prediction), zero information
        and no inlier pairs.

    Raises:
        GeometryError: keypoints and descriptors of a frame differ in length.
    """
    _check_frames(kp_i, desc_i, kp_j, desc_j)
    need = max(int(cfg.min_inliers), 3)
    pairs = _in_range_matches(i, j, kp_i, desc_i, kp_j, desc_j, cfg.mutual)
    if pairs is None:
        return _failed_edge(i, j, 0.0, 0)
    if len(pairs) < need:
        log.warning("edge (%d, %d): %d matches < %d", i, j, len(pairs), need)
        return _failed_edge(i, j, 0.0, 0)
    return _fit_edge(i, j, kp_i, kp_j, pairs, cfg, rng)


def step_gate_scale(dt_s: float, period_s: float) -> float:
    """The motion gate's factor for a step over ``dt_s`` seconds, the gate being stated for
    ``period_s`` (``matching.step_change_period_s``): ``dt / period_s``, ``dt`` the stamps' interval
    snapped to a whole rate in Hz (a spinning LiDAR turns at 5, 10, 20 Hz: KITTI's stamps, 0.1036 s
    apart, give 0.1 s; a frame dropped at 10 Hz 0.2 s; 2 Hz 0.5 s), or ``dt_s`` itself below 1 Hz.
    1 where ``period_s`` is 0 (a gate per frame) or the stamps give no interval (``dt_s <= 0``)."""
    if period_s <= 0 or not np.isfinite(dt_s) or dt_s <= 0:
        return 1.0
    hz = round(1.0 / dt_s)
    return (1.0 / hz if hz >= 1 else dt_s) / period_s
