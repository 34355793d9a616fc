"""EIP ICP between consecutive keyframes (CAE-LO section 3.4, eq. 7; ground planes of section 4.3).

The refinement aligns the extended interest points (EIPs) of keyframe j (source) onto those of
keyframe i (target), starting from the composed frame-to-frame estimate of ``T_i_j``. At iteration
k (0-based) a correspondence is kept only when the nearest target point lies within

    d_k = d_0 * decay^k,   d_0 = 1.0 m, decay = 0.9, k < 50           (eq. 7, the authors' values)

(``RegistrationConfig.initial_threshold_m``, ``decay``, ``max_iterations``). Each iteration: the
nearest neighbours within d_k (:mod:`caelo_graph.frontend.kdtree`), then the update:

- ``RegistrationConfig.metric`` ``"plane"`` (default): one Gauss-Newton step on point-to-plane EIP residuals
  ``n_q . (T p - q)`` (target normals as Open3D's ``estimate_normals`` gives them, <= 20
  neighbours within 1 m; :mod:`caelo_graph.frontend.normals`): point-to-point suffers from the
  two scans sampling surfaces at different points (docs/design/icp.md);
- ``"point"`` (the paper's): the closed-form rigid fit (:func:`caelo_graph.se3.kabsch`), or
  a Gauss-Newton step when ground terms are added;
- with ground planes (``use_ground_planes`` and ground clouds given), point-to-plane ground
  residuals join the same step, gated at ``max(d_k, ground_voxel_m)`` (voxel-grid ground points
  are ~one voxel apart); target ground points whose normal is over 15 deg from vertical are
  dropped; the ground residuals share one weight ``min(1, C_eip / C_ground)`` so that together
  they never outweigh the EIPs (thousands of slightly tilted ground terms would drag the weakly
  observed forward direction).

Iteration stops at ``max_iterations``, when the update falls below 1e-6 rad and 1e-5 m, or when
fewer than ``min_correspondences`` EIP pairs survive the threshold (the last pose is kept). The
compiled path (the default where numba runs) and the numpy / Open3D path give the same
correspondences and iterations, T equal to rounding. The public API takes and returns numpy.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from caelo_graph import se3
from caelo_graph.config import RegistrationConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.compiled import select
from caelo_graph.frontend.information import information_from_correspondences
from caelo_graph.frontend.kdtree import KdTracker, Open3dIndex, nn_index
from caelo_graph.frontend.normals import NORMAL_RADIUS_M, estimate_normals
from caelo_graph.frontend.voxels import check_cloud, drop_far
from caelo_graph.types import Edge

log = logging.getLogger(__name__)

#: Ground points whose normal is tilted more than ~15 deg from vertical are dropped (curbs, walls).
GROUND_MIN_NORMAL_Z = float(np.cos(np.radians(15.0)))
_STOP_ROT_RAD = 1e-6
_STOP_TRANS_M = 1e-5


def threshold_schedule(cfg: RegistrationConfig) -> np.ndarray:
    """eq. 7: (max_iterations,) float64 rejection thresholds ``d_k = max(d_0 * decay^k, d_min)`` (m).

    The paper's schedule (d_0 = 1 m, decay 0.9, 50 iterations) ends at 5 mm, far below the spacing
    of EIPs of two keyframes ~10 m apart: from ~2 cm on, too few pairs survive and the refinement
    was refused on most KITTI keyframe pairs. ``d_min = cfg.min_threshold_m`` (0.1 m) floors it.
    """
    if cfg.max_iterations < 1 or not cfg.initial_threshold_m > 0 or not 0 < cfg.decay <= 1:
        raise GeometryError(
            "registration: need max_iterations >= 1, initial_threshold_m > 0 and 0 < decay <= 1, "
            f"got {cfg.max_iterations}, {cfg.initial_threshold_m}, {cfg.decay}"
        )
    d = cfg.initial_threshold_m * cfg.decay ** np.arange(cfg.max_iterations, dtype=np.float64)
    return np.maximum(d, min(cfg.min_threshold_m, cfg.initial_threshold_m))


@dataclass(frozen=True)
class IcpResult:
    """Outcome of :func:`icp_decaying`.

    T: (4, 4) float64 ``T_tgt_src`` after the last update.
    iterations: updates applied.
    thresholds: (iterations,) float64, the eq. 7 threshold d_k used at each applied update (m).
    src_corr, tgt_corr: (C, 3) float64 EIP correspondences at T within the last threshold
        (src frame / tgt frame).
    rms_m: RMS residual norm of those correspondences (metres).
    """

    T: np.ndarray
    iterations: int
    thresholds: np.ndarray
    src_corr: np.ndarray
    tgt_corr: np.ndarray
    rms_m: float


def _gn_step(
    moved: np.ndarray,
    q: np.ndarray,
    g_moved: np.ndarray,
    g_q: np.ndarray,
    g_n: np.ndarray,
    g_w: np.ndarray | None = None,
) -> np.ndarray:
    """One Gauss-Newton step (6,) ``[w, v]`` on the left, ``T <- exp(xi) T``.

    moved, q: (C, 3) point-to-point pairs (transformed source, target): r = p' - q,
        J = [-[p']x, I].
    g_moved, g_q, g_n: (G, 3) point-to-plane pairs and target normals: e = n.(p' - q),
        J = [p' x n, n]; g_w: optional (G,) weights of those residuals (default 1).
    """
    H = np.zeros((6, 6))
    g = np.zeros(6)
    if len(moved):
        r = moved - q
        J = se3.point_jacobians(moved)
        H += np.einsum("pki,pkj->ij", J, J)
        g += np.einsum("pki,pk->i", J, r)
    if len(g_moved):
        e = np.einsum("pi,pi->p", g_n, g_moved - g_q)
        Jg = np.concatenate([np.cross(g_moved, g_n), g_n], axis=1)
        wg = np.ones(len(e)) if g_w is None else g_w
        H += Jg.T @ (Jg * wg[:, None])
        g += Jg.T @ (wg * e)
    return _solve_gn(H, g)


def _solve_gn(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The Gauss-Newton step (6,) ``-H^-1 g`` (least squares where ``H`` is singular)."""
    try:
        return -np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return -np.linalg.lstsq(H, g, rcond=None)[0]


@dataclass(frozen=True)
class _Ground:
    """The ground terms of one :func:`icp_decaying` call: source and target ground points (G, 3),
    the target's (near-vertical) normals and the nearest-neighbour index over the target."""

    src: np.ndarray
    tgt: np.ndarray
    normals: np.ndarray
    index: Open3dIndex | KdTracker


def _ground_terms(
    cfg: RegistrationConfig, src_ground: np.ndarray | None, tgt_ground: np.ndarray | None,
    kernels: ModuleType | None,
) -> _Ground | None:
    """The ground terms where ``cfg.use_ground_planes``, both clouds are given and each keeps at
    least 3 points (the target's after dropping the tilted normals); else None."""
    if not (cfg.use_ground_planes and src_ground is not None and tgt_ground is not None):
        return None
    gs = drop_far(check_cloud(src_ground, "icp: src_ground"), "icp: src_ground")
    gt = drop_far(check_cloud(tgt_ground, "icp: tgt_ground"), "icp: tgt_ground")
    if len(gs) < 3 or len(gt) < 3:
        return None
    g_normals = estimate_normals(gt, 3.0 * cfg.ground_voxel_m, kernels)
    flat = np.abs(g_normals[:, 2]) >= GROUND_MIN_NORMAL_Z
    gt, g_normals = gt[flat], g_normals[flat]
    if len(gt) < 3:
        return None
    return _Ground(gs, gt, g_normals, nn_index(gt, len(gs), kernels))


def _update(
    T: np.ndarray, src: np.ndarray, tgt: np.ndarray, t_normals: np.ndarray | None,
    moved_all: np.ndarray, keep: np.ndarray, idx: np.ndarray, d: float,
    ground: _Ground | None, cfg: RegistrationConfig, kernels: ModuleType | None,
) -> np.ndarray:
    """One ICP update of ``T`` from the kept EIP pairs (``keep``, ``idx`` at ``moved_all = T src``)
    and the ground pairs within ``max(d, ground_voxel_m)``: the new (4, 4) ``T``.

    With the kernels the nearest points (-1 where not kept) go straight into the normal
    equations (:func:`caelo_graph.kernels.icp.gn_accumulate`), without gathering the pairs."""
    n_eip, metric = int(np.count_nonzero(keep)), cfg.metric
    if ground is not None:
        g_moved_all = se3.transform_points(T, ground.src)
        gk, gidx = ground.index.within(g_moved_all, max(d, float(cfg.ground_voxel_m)))
        n_g = int(np.count_nonzero(gk))
        w_g = min(1.0, n_eip / n_g) if n_g else 1.0  # the ground's total weight never exceeds the EIPs'
    if metric == "point" and ground is None:
        return se3.kabsch(src[keep], tgt[idx[keep]])
    if kernels is not None:
        H, g = np.zeros((6, 6)), np.zeros(6)
        normals = tgt if t_normals is None else t_normals  # unread for "point"
        kernels.gn_accumulate(moved_all, tgt, normals, idx, 1.0, metric == "point", H, g)
        if ground is not None:
            kernels.gn_accumulate(g_moved_all, ground.tgt, ground.normals, gidx, w_g, False, H, g)
        return se3.exp(_solve_gn(H + np.triu(H, 1).T, g)) @ T
    empty = np.zeros((0, 3))
    moved = se3.transform_points(T, src[keep])
    q = tgt[idx[keep]]
    if metric == "plane":
        pp = (empty, empty)
        planes = [(moved, q, t_normals[idx[keep]], np.ones(n_eip))]
    else:
        pp = (moved, q)
        planes = []
    if ground is not None:
        planes.append((g_moved_all[gk], ground.tgt[gidx[gk]], ground.normals[gidx[gk]], np.full(n_g, w_g)))
    pm = np.concatenate([p[0] for p in planes]) if planes else empty
    pq = np.concatenate([p[1] for p in planes]) if planes else empty
    pn = np.concatenate([p[2] for p in planes]) if planes else empty
    pw = np.concatenate([p[3] for p in planes]) if planes else np.zeros(0)
    return se3.exp(_gn_step(pp[0], pp[1], pm, pq, pn, pw)) @ T


def _inputs(
    src: np.ndarray, tgt: np.ndarray, T: np.ndarray, where: str, names: tuple[str, str, str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``src`` and ``tgt`` as finite (M, 3) float64 clouds without their points beyond
    ``MAX_RANGE_M``, and a checked copy of the (4, 4) ``T``; GeometryError naming ``where`` and
    the argument otherwise."""
    s, t, pose = (f"{where}: {n}" for n in names)
    src, tgt = drop_far(check_cloud(src, s), s), drop_far(check_cloud(tgt, t), t)
    return src, tgt, se3.check_se3(np.array(T, dtype=np.float64), pose).copy()


def icp_decaying(
    src: np.ndarray,
    tgt: np.ndarray,
    T_init: np.ndarray,
    cfg: RegistrationConfig,
    src_ground: np.ndarray | None = None,
    tgt_ground: np.ndarray | None = None,
    kernels: ModuleType | Literal["auto"] | None = "auto",
) -> IcpResult:
    """ICP with the eq. 7 decaying rejection threshold (see the module docstring).

    Args:
        src: (M, 3) float64 source points (e.g. EIPs of keyframe j), metres, source frame.
        tgt: (M', 3) float64 target points (EIPs of keyframe i), target frame. Points of src, tgt
            and the ground clouds beyond ``MAX_RANGE_M`` of their sensor are dropped.
        T_init: (4, 4) initial ``T_tgt_src``.
        cfg: thresholds, decay, iteration cap; ``use_ground_planes`` / ``ground_voxel_m``;
            ``metric``: "plane" (point-to-plane EIP residuals) or "point" (point-to-point);
            ``min_correspondences``: stop when fewer EIP pairs than this survive the threshold.
        src_ground, tgt_ground: optional (G, 3) ground points (see
            :func:`~caelo_graph.frontend.voxels.extract_ground`), used when both are given and
            ``cfg.use_ground_planes``.
        kernels: the compute path: the kernels package (the compiled k-d tree, normals and
            normal equations), None the numpy / Open3D path (Open3D's kNN and :func:`_gn_step`);
            ``"auto"`` (default, for callers that hold no stage): the kernels where
            :func:`~caelo_graph.frontend.compiled.select` gives them.

    Returns:
        :class:`IcpResult`; ``iterations`` is 0 when even the first threshold leaves too few pairs.

    Raises:
        GeometryError: bad shapes, NaNs, a non-SE(3) ``T_init``, an empty target.
    """
    src, tgt, T = _inputs(src, tgt, T_init, "icp", ("src", "tgt", "T_init"))
    if len(tgt) == 0:
        raise GeometryError("icp: the target cloud is empty")
    metric, min_correspondences = cfg.metric, cfg.min_correspondences
    if metric not in ("plane", "point"):
        raise GeometryError(f"icp: metric must be 'plane' or 'point', got {metric!r}")
    schedule = threshold_schedule(cfg)
    if kernels == "auto":
        kernels = select().kernels()
    index = nn_index(tgt, len(src), kernels)
    t_normals = estimate_normals(tgt, NORMAL_RADIUS_M, kernels) if metric == "plane" else None
    ground = _ground_terms(cfg, src_ground, tgt_ground, kernels)
    used: list[float] = []
    for d in schedule:
        moved_all = se3.transform_points(T, src)
        keep, idx = index.within(moved_all, float(d))
        if int(np.count_nonzero(keep)) < min_correspondences:
            break
        T_new = _update(T, src, tgt, t_normals, moved_all, keep, idx, float(d), ground, cfg, kernels)
        delta = se3.relative(T, T_new)
        T = T_new
        used.append(float(d))
        if (
            float(se3.rotation_angle(delta[:3, :3])) < _STOP_ROT_RAD
            and float(np.linalg.norm(delta[:3, 3])) < _STOP_TRANS_M
        ):
            break
    d_last = used[-1] if used else float(schedule[0])
    keep, idx = index.within(se3.transform_points(T, src), float(d_last))
    src_c, tgt_c = src[keep], tgt[idx[keep]]
    r = se3.transform_points(T, src_c) - tgt_c
    rms = float(np.sqrt(np.mean((r**2).sum(axis=1)))) if len(r) else float("nan")
    return IcpResult(T, len(used), np.asarray(used, dtype=np.float64), src_c, tgt_c, rms)


def refine_keyframe_edge(
    src_eips: np.ndarray, tgt_eips: np.ndarray, T_i_j_init: np.ndarray, cfg: RegistrationConfig,
    src_ground: np.ndarray | None = None, tgt_ground: np.ndarray | None = None,
    *, i: int, j: int, kernels: ModuleType | Literal["auto"] | None = "auto",
) -> Edge | None:
    """Refine the keyframe edge (i, j) by EIP ICP (section 3.4, eq. 7).

    Args:
        src_eips: (M, 3) float64 EIPs of keyframe j, metres, keyframe j's LiDAR frame.
        tgt_eips: (M', 3) float64 EIPs of keyframe i, keyframe i's LiDAR frame. EIPs beyond
            ``MAX_RANGE_M`` (1 km) are dropped first (M counts the rest).
        T_i_j_init: (4, 4) composed frame-to-frame estimate of keyframe j in keyframe i.
        cfg: the registration section (``metric``: "plane", measured better on KITTI, or
            "point", the paper's, see the module docstring; ``min_correspondences``: the fewest
            EIP pairs for an update and for a result).
        src_ground, tgt_ground: optional (G, 3) ground points of j and i
            (:func:`~caelo_graph.frontend.voxels.extract_ground`) for point-to-plane terms (section 4.3), used when ``cfg.use_ground_planes``.
        i, j: keyframe indices stored in the edge.
        kernels: the compute path of the ICP (:func:`icp_decaying`).

    Returns:
        An :class:`Edge` of kind "icp" with the refined ``T_i_j`` and an information matrix from
        the final EIP correspondences
        (:func:`~caelo_graph.frontend.information.information_from_correspondences`, point sigma = their
        RMS residual per coordinate floored at ``cfg.point_sigma_floor_m``; ground terms are not
        counted, so the information is, if anything, conservative in z, roll and pitch; pairs are
        taken as independent, so it is optimistic in absolute scale), ``inlier_ratio`` = final
        correspondences / source EIPs and ``iterations`` = ICP updates.

        ``None`` - the caller keeps its frame-to-frame edge - when the refinement is rejected: it
        moves the pose by more than ``cfg.max_correction_deg`` or ``cfg.max_correction_m`` from
        ``T_i_j_init`` (logged as a warning), or too few correspondences exist to refine at all
        (empty clouds included).

    Raises:
        GeometryError: bad shapes, NaNs, a non-SE(3) init.
    """
    src, tgt, T0 = _inputs(src_eips, tgt_eips, T_i_j_init, "refine_keyframe_edge", ("src_eips", "tgt_eips", "T_i_j_init"))
    min_correspondences = cfg.min_correspondences
    if len(src) < min_correspondences or len(tgt) < min_correspondences:
        log.warning(
            "keyframe edge (%d, %d): too few EIPs to refine (%d, %d)", i, j, len(src), len(tgt)
        )
        return None
    res = icp_decaying(src, tgt, T0, cfg, src_ground, tgt_ground, kernels=kernels)
    if res.iterations == 0 or len(res.src_corr) < max(min_correspondences, 3):
        log.warning("keyframe edge (%d, %d): too few correspondences to refine", i, j)
        return None
    corr = se3.relative(T0, res.T)
    angle_deg = float(np.degrees(se3.rotation_angle(corr[:3, :3])))
    shift_m = float(np.linalg.norm(corr[:3, 3]))
    if angle_deg > cfg.max_correction_deg or shift_m > cfg.max_correction_m:
        log.warning("keyframe edge (%d, %d): ICP correction %.2f deg / %.2f m exceeds %.1f deg / %.1f m; "
                    "rejected", i, j, angle_deg, shift_m, cfg.max_correction_deg, cfg.max_correction_m)
        return None
    info = information_from_correspondences(
        res.src_corr, res.tgt_corr, res.T, cfg.point_sigma_floor_m, f"keyframe edge ({i}, {j})"
    )
    return Edge(
        i=i,
        j=j,
        T_i_j=res.T,
        information=info,
        inlier_ratio=len(res.src_corr) / len(src),
        iterations=res.iterations,
        kind="icp",
        success=True,
    )
