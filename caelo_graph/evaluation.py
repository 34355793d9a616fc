"""Odometry metrics: KITTI devkit drift, frame-pair RTE/RRE/success, ATE, end-point drift.

Pure numpy; the definitions, and where each follows the devkit, evo or the paper, are in
docs/design/evaluation.md. Metrics are taken in whatever frame the poses are given in; the KITTI
devkit (and the benchmark) uses the camera-0 frame of the ground-truth files, so callers pass
camera-frame poses ``T_w_cam_i`` (lidar-frame estimates converted with ``Tr`` in ``io/kitti.py``).
Poses are (N, 4, 4) float64 stacks, metres.

- Devkit drift (``evaluate_odometry.cpp``, ``calcSequenceErrors``): segments of 100, 200, ..., 800 m
  from every 10th frame, ended on the float32 path length as the devkit does (bit-exact), errors in
  float64; ``t_err_pct`` (%) and ``r_err_deg_per_100m``, the mean over all segments pooled.
- Frame pairs (CAE-LO section 4.2, the 3DFeat-Net/USIP protocol), ``E = inv(T_gt) T_est`` of the
  relative poses: ``RTE = |t_E|`` (m), RRE the sum of |XYZ-Euler| angles of ``R_E`` (deg) and its
  geodesic angle; success is ``RTE < 0.5 m`` and ``RRE < 1 deg``; the means are over the successful
  pairs (the paper's Table 3), the ``*_all`` keys over all.
- ATE: positions aligned per sequence by SE(3) (``se3``), Sim(3) (``sim3``) or not at all
  (``none``); the RMSE pooled over all frames (evo's APE of the translation part).
- End-point drift: the end-point error over the ground-truth path length, in %, pooled as sums; the
  drift measure of runs too short for a 100 m segment.

Pose files (:func:`evaluate_files`) are paired by stamp when both are TUM (evo's association within
``max_diff`` s), else line by line.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.errors import GeometryError, PoseFileError

__all__ = [
    "DEVKIT_LENGTHS_M",
    "DEVKIT_STEP_SIZE",
    "RRE_SUCCESS_DEG",
    "RTE_SUCCESS_M",
    "ALIGNMENTS",
    "MAX_DIFF_S",
    "Metrics",
    "PosePair",
    "align_sim3",
    "align_umeyama",
    "aligned_positions",
    "associate",
    "ate",
    "devkit_errors",
    "endpoint_drift",
    "evaluate",
    "evaluate_files",
    "pair_errors",
    "read_pose_pair",
    "trajectory_distances",
]

log = logging.getLogger(__name__)

DEVKIT_STEP_SIZE = 10
DEVKIT_LENGTHS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
RTE_SUCCESS_M = 0.5
RRE_SUCCESS_DEG = 1.0


@dataclass(frozen=True)
class Metrics:
    """Odometry metrics of one or several sequences; ``None`` where a metric is undefined.

    Attributes:
        t_err_pct: KITTI devkit translational drift, mean over pooled segments, % (None: none).
        r_err_deg_per_100m: KITTI devkit rotational drift, deg / 100 m (None: no segment).
        segments: number of devkit segments pooled.
        ate_m: ATE position RMSE (m) after per-sequence rigid alignment.
        rte_mean_m: mean RTE (m) over successful consecutive-frame pairs (paper, Table 3).
        rre_mean_deg: mean RRE (deg, paper definition: sum |XYZ-Euler|) over successful pairs.
        rre_geodesic_mean_deg: mean geodesic rotation error (deg) over successful pairs.
        success_pct: % of pairs with RTE < 0.5 m and RRE < 1 deg.
        endpoint_drift_pct: end-point error / GT path length, % (pooled: sums over sequences).
        path_length_m: ground-truth path length, summed over sequences (m).
        frames: number of frames, summed over sequences.
        note: human-readable remarks ("" when none), e.g. that no devkit segment fits.
        rte_mean_all_m, rre_mean_all_deg, rre_geodesic_mean_all_deg: the same means over all pairs.
        pairs: number of consecutive-frame pairs pooled.
        sequences: number of sequences.
        alignment: the ATE's alignment: ``se3``, ``sim3`` or ``none``.
        scale: the sim3 scale of est onto gt (one sequence with ``sim3``; else None).
    """

    t_err_pct: float | None
    r_err_deg_per_100m: float | None
    segments: int
    ate_m: float | None
    rte_mean_m: float | None
    rre_mean_deg: float | None
    rre_geodesic_mean_deg: float | None
    success_pct: float | None
    endpoint_drift_pct: float | None
    path_length_m: float
    frames: int
    note: str
    rte_mean_all_m: float | None = None
    rre_mean_all_deg: float | None = None
    rre_geodesic_mean_all_deg: float | None = None
    pairs: int = 0
    sequences: int = 0
    alignment: str = "se3"
    scale: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with one key per field (same names); undefined values are ``None``."""
        out: dict[str, Any] = {}
        for k, v in asdict(self).items():
            if isinstance(v, float | np.floating):
                v = float(v)
                out[k] = v if math.isfinite(v) else None
            elif isinstance(v, int | np.integer) and not isinstance(v, bool):
                out[k] = int(v)
            else:
                out[k] = v
        return out


# ----------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------
def _as_stack(poses: np.ndarray, name: str) -> np.ndarray:
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise GeometryError(f"{name}: expected shape (N, 4, 4), got {np.shape(poses)}")
    if not np.all(np.isfinite(P)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return P


def _pair(gt: np.ndarray, est: np.ndarray, min_frames: int = 1) -> tuple[np.ndarray, np.ndarray]:
    G = _as_stack(gt, "gt")
    P = _as_stack(est, "est")
    if G.shape[0] != P.shape[0]:
        raise GeometryError(f"gt has {G.shape[0]} poses but est has {P.shape[0]}")
    if G.shape[0] < min_frames:
        raise GeometryError(f"need at least {min_frames} poses, got {G.shape[0]}")
    return G, P


def _as_list(x: np.ndarray | Sequence[np.ndarray], name: str) -> list[np.ndarray]:
    if isinstance(x, np.ndarray) and x.ndim == 3:
        return [x]
    seqs = list(x)
    if not seqs:
        raise GeometryError(f"{name}: no sequences given")
    return seqs


# ----------------------------------------------------------------------------------------------
# KITTI devkit
# ----------------------------------------------------------------------------------------------
def trajectory_distances(gt: np.ndarray) -> np.ndarray:
    """Cumulative GT path length (N,) **float32**, computed as the devkit's ``trajectoryDistances``.

    Per step: ``d = sqrtf(dx*dx + dy*dy + dz*dz)`` with ``dx = float(x[i-1] - x[i])`` (double
    difference rounded to float32), then ``dist[i] = dist[i-1] + d`` in float32, sequentially.
    """
    t = np.asarray(gt, dtype=np.float64)[:, :3, 3]
    dist = np.zeros(t.shape[0], dtype=np.float32)
    if t.shape[0] > 1:
        d = (t[:-1] - t[1:]).astype(np.float32)
        step = np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])
        dist[1:] = np.add.accumulate(step, dtype=np.float32)  # sequential float32 sum
    return dist


def devkit_errors(
    gt: np.ndarray,
    est: np.ndarray,
    lengths: Sequence[float] = DEVKIT_LENGTHS_M,
    step_size: int = DEVKIT_STEP_SIZE,
) -> np.ndarray:
    """The devkit's segments of one sequence -> (S, 4) float64 ``[first, r_err, t_err, length]``.

    Args:
        gt: (N, 4, 4) ground-truth poses (camera frame for the benchmark), metres.
        est: (N, 4, 4) estimated poses, same frame and length.
        lengths: segment lengths in metres (devkit: 100..800).
        step_size: start every ``step_size``-th frame (devkit: 10).

    Returns:
        Rows in the devkit's order (start-major, then length): the first frame index, ``r_err``
        (rad/m), ``t_err`` (m/m) and the length (m). (0, 4) when no segment fits.
    """
    G, P = _pair(gt, est)
    n = G.shape[0]
    dist = trajectory_distances(G)
    firsts = np.arange(0, n, step_size)
    lens = np.asarray(lengths, dtype=np.float32)
    # (F, L) threshold in float32, last = first index with dist > threshold.
    thr = dist[firsts][:, None] + lens[None, :]
    last = np.searchsorted(dist, thr.ravel(), side="right").reshape(thr.shape)
    first_idx = np.broadcast_to(firsts[:, None], thr.shape)
    len_idx = np.broadcast_to(lens[None, :].astype(np.float64), thr.shape)
    ok = last < n
    f, l, L = first_idx[ok], last[ok], len_idx[ok]
    if f.size == 0:
        return np.zeros((0, 4))
    Ginv = np.linalg.inv(G)
    Pinv = np.linalg.inv(P)
    delta_gt = Ginv[f] @ G[l]
    delta_est = Pinv[f] @ P[l]
    err = np.linalg.inv(delta_est) @ delta_gt
    cos = 0.5 * (err[:, 0, 0] + err[:, 1, 1] + err[:, 2, 2] - 1.0)
    r = np.arccos(np.clip(cos, -1.0, 1.0))
    t = np.linalg.norm(err[:, :3, 3], axis=1)
    return np.stack([f.astype(np.float64), r / L, t / L, L], axis=1)


# ----------------------------------------------------------------------------------------------
# Frame pairs, ATE, drift
# ----------------------------------------------------------------------------------------------
def pair_errors(
    gt_rel: np.ndarray, est_rel: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame-pair errors of relative poses (CAE-LO section 4.2, 3DFeat-Net/USIP protocol).

    Args:
        gt_rel: (P, 4, 4) (or (4, 4)) ground-truth relative poses ``T_i_j``, metres.
        est_rel: the estimated relative poses, same shape.

    Returns:
        ``rte`` (P,) m: ``|t_est - t_gt|``; ``rre_paper_deg`` (P,):
        ``sum |XYZ-Euler(R_gt^T R_est)|``
        in degrees (the paper's RRE); ``rre_geodesic_deg`` (P,): geodesic angle of
        ``R_gt^T R_est`` in degrees (atan2 form, accurate near 0).
    """
    G = np.asarray(gt_rel, dtype=np.float64)
    E = np.asarray(est_rel, dtype=np.float64)
    if G.ndim == 2:
        G, E = G[None], E[None] if E.ndim == 2 else E
    G, E = _pair(G, E)
    rte = np.linalg.norm(E[:, :3, 3] - G[:, :3, 3], axis=1)
    R_err = np.swapaxes(G[:, :3, :3], 1, 2) @ E[:, :3, :3]
    rre_paper = np.degrees(np.sum(np.abs(se3.euler_xyz_from_matrix(R_err)), axis=1))
    rre_geo = np.degrees(se3.rotation_angle(R_err))
    return rte, rre_paper, rre_geo


def align_umeyama(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform (Umeyama 1991, no scale) with ``dst ~ R @ src + t``.

    :func:`caelo_graph.se3.kabsch` with equal weights, after checking the shapes.

    Args:
        src: (N, 3) points (e.g. estimated positions), dst: (N, 3) points (e.g. GT positions).

    Returns:
        (4, 4) float64 ``T_dst_src`` minimising ``sum |dst_k - (R src_k + t)|^2``, ``det R = +1``.
        For N = 1 the rotation is the identity.
    """
    A = np.asarray(src, dtype=np.float64)
    B = np.asarray(dst, dtype=np.float64)
    if A.ndim != 2 or A.shape[1] != 3 or A.shape != B.shape or A.shape[0] == 0:
        raise GeometryError(
            f"align_umeyama: expected two (N, 3) arrays, got {A.shape} and {B.shape}"
        )
    return se3.kabsch(A, B)


ALIGNMENTS: tuple[str, ...] = ("se3", "sim3", "none")


def align_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares similarity ``dst ~ c R src + t`` (Umeyama 1991, eq. 40-42).

    ``R`` is the rigid fit's (:func:`align_umeyama`: the same SVD, eq. 39-40); the scale is
    ``c = tr(D S) / sigma_src^2 = sum_k (dst_k - mu_dst) . R (src_k - mu_src) / sum_k |src_k - mu_src|^2``
    and ``t = mu_dst - c R mu_src``. Returns ``(T, c)`` with ``T`` the (4, 4) ``[c R | t]``.
    Raises :class:`GeometryError` when the source positions are all one point (no scale)."""
    A = np.asarray(src, dtype=np.float64)
    B = np.asarray(dst, dtype=np.float64)
    R = align_umeyama(A, B)[:3, :3]
    mu_a, mu_b = A.mean(axis=0), B.mean(axis=0)
    a, b = A - mu_a, B - mu_b
    var = float(np.sum(a * a))
    if not var > 0:
        raise GeometryError("sim3 alignment: the estimated positions are all one point (no scale to fit)")
    c = float(np.sum((b @ R) * a)) / var
    T = np.eye(4)
    T[:3, :3] = c * R
    T[:3, 3] = mu_b - c * (R @ mu_a)
    return T, c


def aligned_positions(gt: np.ndarray, est: np.ndarray, align: str = "se3") -> tuple[np.ndarray, float]:
    """The estimated positions (N, 3) moved onto the ground truth's by ``align`` (``se3``: rigid,
    ``sim3``: with scale, ``none``: as they are), and the scale applied (1 but for ``sim3``)."""
    if align not in ALIGNMENTS:
        raise GeometryError(f"alignment must be one of {', '.join(ALIGNMENTS)}, got '{align}'")
    G, P = _pair(gt, est)
    if align == "none":
        return P[:, :3, 3].copy(), 1.0
    if align == "sim3":
        T, c = align_sim3(P[:, :3, 3], G[:, :3, 3])
        return P[:, :3, 3] @ T[:3, :3].T + T[:3, 3], c
    return se3.transform_points(align_umeyama(P[:, :3, 3], G[:, :3, 3]), P[:, :3, 3]), 1.0


def _ate_sq(G: np.ndarray, P: np.ndarray, align: str = "se3") -> np.ndarray:
    res = aligned_positions(G, P, align)[0] - G[:, :3, 3]
    return np.sum(res * res, axis=1)


def ate(gt: np.ndarray, est: np.ndarray, align: str = "se3") -> float:
    """ATE (m) of one sequence: position RMSE after aligning est to gt positions (``align``:
    ``se3`` rigid, ``sim3`` with scale, ``none``)."""
    G, P = _pair(gt, est)
    return float(np.sqrt(np.mean(_ate_sq(G, P, align))))


def path_length(gt: np.ndarray) -> float:
    """Ground-truth path length (m), float64 sum of the steps between consecutive positions."""
    t = np.asarray(gt, dtype=np.float64)[:, :3, 3]
    return float(np.sum(np.linalg.norm(np.diff(t, axis=0), axis=1)))


def endpoint_drift(gt: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    """End-point error (m) after aligning the first poses, and the GT path length (m).

    The error is ``|t(relative(est[0], est[-1])) - t(relative(gt[0], gt[-1]))|``.
    """
    G, P = _pair(gt, est)
    d = se3.relative(P[0], P[-1])[:3, 3] - se3.relative(G[0], G[-1])[:3, 3]
    return float(np.linalg.norm(d)), path_length(G)


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if x.size else None


def _pooled_terms(
    gts: list[np.ndarray], ests: list[np.ndarray], align: str
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray], float, list[float]]:
    """The per-sequence terms of :func:`evaluate`, pooled in sequence order: ``(devkit segments
    (:func:`devkit_errors` rows), squared ATE residuals (frames,), (RTE, RRE, geodesic) of the
    consecutive pairs, the sum of the end-point errors, the path length of each sequence)``."""
    segs, sq, rte, rre, geo, paths = [], [], [], [], [], []
    end_err = 0.0
    for k, (g, e) in enumerate(zip(gts, ests, strict=True)):
        try:
            G, P = _pair(g, e)
        except GeometryError as err:
            raise GeometryError(f"sequence {k}: {err}") from None
        segs.append(devkit_errors(G, P))
        sq.append(_ate_sq(G, P, align))
        if G.shape[0] > 1:
            r = pair_errors(se3.relative(G[:-1], G[1:]), se3.relative(P[:-1], P[1:]))
            rte.append(r[0])
            rre.append(r[1])
            geo.append(r[2])
        e_k, p_k = endpoint_drift(G, P)
        end_err += e_k
        paths.append(p_k)
    rte_a, rre_a, geo_a = (np.concatenate(x) if x else np.zeros(0) for x in (rte, rre, geo))
    return np.concatenate(segs, axis=0), np.concatenate(sq), (rte_a, rre_a, geo_a), end_err, paths


def _notes(segments: np.ndarray, paths: list[float], rte: np.ndarray, success: np.ndarray) -> str:
    """:attr:`Metrics.note`: why the devkit drift or the success-pair means are undefined."""
    notes = []
    if segments.shape[0] == 0:
        longest = max(paths)
        cmp = "<" if longest < DEVKIT_LENGTHS_M[0] else "not >"
        notes.append(f"no devkit segment fits (path {longest:.1f} m {cmp} 100 m)")
    if rte.size and not success.any():
        notes.append("no successful frame pair: success-pair means undefined")
    return "; ".join(notes)


def evaluate(
    gt_list: np.ndarray | Sequence[np.ndarray],
    est_list: np.ndarray | Sequence[np.ndarray],
    align: str = "se3",
) -> Metrics:
    """All metrics of one or several sequences (see the module docstring for the definitions).

    Args:
        gt_list: one (N_k, 4, 4) ground-truth array per sequence (or one array), camera frame for
            the KITTI benchmark, metres.
        est_list: the estimates, same count and lengths, same frame.
        align: the ATE's alignment of each sequence: ``se3``, ``sim3`` or ``none``.

    Returns:
        :class:`Metrics`. The devkit drift is the mean over the segments of all sequences pooled;
        ATE aligns each sequence separately and pools the squared residuals of all frames; the
        pair metrics pool all consecutive pairs; the end-point drift is sum(errors)/sum(paths).
        When no 100 m segment fits, ``t_err_pct``/``r_err_deg_per_100m`` are None and ``note``
        says ``no devkit segment fits (path X m < 100 m)`` (X: the longest sequence's path).

    Raises:
        GeometryError: different counts/lengths, bad shapes, NaNs, or an empty sequence.
    """
    gts = _as_list(gt_list, "gt_list")
    ests = _as_list(est_list, "est_list")
    if len(gts) != len(ests):
        raise GeometryError(f"{len(gts)} ground-truth sequences but {len(ests)} estimates")
    S, sq_all, (rte_a, rre_a, geo_a), end_err, paths = _pooled_terms(gts, ests, align)
    success = (rte_a < RTE_SUCCESS_M) & (rre_a < RRE_SUCCESS_DEG)
    total_path = float(np.sum(paths))
    m = Metrics(
        t_err_pct=float(np.mean(S[:, 2]) * 100.0) if S.shape[0] else None,
        r_err_deg_per_100m=float(np.degrees(np.mean(S[:, 1])) * 100.0) if S.shape[0] else None,
        segments=int(S.shape[0]),
        ate_m=float(np.sqrt(np.mean(sq_all))),
        rte_mean_m=_mean(rte_a[success]),
        rre_mean_deg=_mean(rre_a[success]),
        rre_geodesic_mean_deg=_mean(geo_a[success]),
        success_pct=float(100.0 * np.mean(success)) if success.size else None,
        endpoint_drift_pct=100.0 * end_err / total_path if total_path > 0 else None,
        path_length_m=total_path,
        frames=int(sq_all.size),
        note=_notes(S, paths, rte_a, success),
        rte_mean_all_m=_mean(rte_a),
        rre_mean_all_deg=_mean(rre_a),
        rre_geodesic_mean_all_deg=_mean(geo_a),
        pairs=int(rte_a.size),
        sequences=len(gts),
        alignment=align,
        scale=aligned_positions(gts[0], ests[0], "sim3")[1] if align == "sim3" and len(gts) == 1 else None,
    )
    log.debug("evaluated %d sequences: %s", len(gts), m)
    return m


#: evo's default ``--t_max_diff`` (s): the largest stamp difference of two associated poses.
MAX_DIFF_S = 0.01


@dataclass(frozen=True)
class PosePair:
    """A ground-truth and an estimate file read and paired pose by pose.

    gt, est: (M, 4, 4) the paired poses; stamps: (M,) the estimate's stamps (None: KITTI files,
    paired by line); gt_poses, est_poses: how many poses each file holds.
    """

    gt: np.ndarray
    est: np.ndarray
    stamps: np.ndarray | None
    gt_poses: int
    est_poses: int

    @property
    def by_stamp(self) -> bool:
        return self.stamps is not None


def associate(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = MAX_DIFF_S) -> tuple[np.ndarray, np.ndarray]:
    """evo's ``matching_time_indices``: for each stamp of ``stamps_1`` the index of the nearest
    stamp of ``stamps_2`` (ties: the earlier one), kept when ``|diff| <= max_diff``. Returns the
    indices into both, in the order of ``stamps_1``; an index of ``stamps_2`` may repeat."""
    s1 = np.asarray(stamps_1, dtype=np.float64)
    s2 = np.asarray(stamps_2, dtype=np.float64)
    if np.all(np.diff(s2) >= 0):
        j = np.minimum(np.searchsorted(s2, s1, side="right"), len(s2) - 1)
        ub = s2[j] - s1
        lb = np.where(j > 0, s1 - s2[np.maximum(j - 1, 0)], np.inf)
        take_ub = (ub <= max_diff) & (ub < lb)
        take_lb = ~take_ub & (lb <= max_diff) & (lb <= ub)
        inside = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
        keep = inside & (take_ub | take_lb)
        return np.flatnonzero(keep), np.where(take_ub, j, j - 1)[keep]
    idx_1, idx_2 = [], []
    for i, t in enumerate(s1):  # unsorted stamps: evo's linear search
        d = np.abs(s2 - t)
        k = int(np.argmin(d))
        if d[k] <= max_diff:
            idx_1.append(i)
            idx_2.append(k)
    return np.asarray(idx_1, dtype=np.int64), np.asarray(idx_2, dtype=np.int64)


def read_pose_pair(gt_path: str | os.PathLike[str], est_path: str | os.PathLike[str],
                   max_diff: float = MAX_DIFF_S) -> PosePair:
    """Read a ground-truth and an estimate file and pair their poses: two TUM files by stamp (as
    ``evo_ape``: the stamps of the file with fewer poses, the estimate's when equal, each take
    the nearest of the other's within ``max_diff`` s), any other two line by line.

    Raises :class:`PoseFileError` for a bad file, no stamp in common, or (line by line) two lengths."""
    from caelo_graph.io.poses import detect_pose_format, read_poses, read_tum_poses

    if not (math.isfinite(max_diff) and max_diff >= 0):
        raise PoseFileError(f"--max-diff must be a finite number >= 0, got {max_diff}")
    gp, ep = Path(gt_path), Path(est_path)
    if detect_pose_format(gp) == "tum" and detect_pose_format(ep) == "tum":
        (tg, g), (te, e) = read_tum_poses(gp), read_tum_poses(ep)
        if len(e) > len(g):
            ig, ie = associate(tg, te, max_diff)
        else:
            ie, ig = associate(te, tg, max_diff)
        if ig.size == 0:
            raise PoseFileError(f"{gp} and {ep}: no stamps within {max_diff:g} s of each other "
                                f"({tg[0]:.3f}-{tg[-1]:.3f} s and {te[0]:.3f}-{te[-1]:.3f} s); "
                                "a different clock? widen --max-diff")
        return PosePair(g[ig], e[ie], te[ie], len(g), len(e))
    g, e = read_poses(gp), read_poses(ep)
    if g.shape[0] != e.shape[0]:
        raise PoseFileError(
            f"{gp} has {g.shape[0]} poses but {ep} has {e.shape[0]}: lengths differ (KITTI files "
            "pair line by line; TUM files on both sides pair by stamp)"
        )
    return PosePair(g, e, None, len(g), len(e))


def evaluate_files(
    gt_paths: Sequence[str | os.PathLike[str]] | str | os.PathLike[str],
    est_paths: Sequence[str | os.PathLike[str]] | str | os.PathLike[str],
    align: str = "se3",
    max_diff: float = MAX_DIFF_S,
) -> Metrics:
    """Read pose files (KITTI or TUM, detected) pairwise (:func:`read_pose_pair`, by stamp within
    ``max_diff`` s for two TUM files) and :func:`evaluate` them, pooled, with ``align``.

    The readers (:func:`caelo_graph.io.poses.read_poses`) refuse, naming file and line, any pose
    whose rotation block is not a rotation (orthonormal, det +1, to ``se3.check_se3``'s tolerance),
    so matrices such as ``diag(2, 2, 2)`` or all zeros cannot give a meaningless "ATE 0.000 m".
    A leading UTF-8 byte-order mark is accepted.

    Raises:
        PoseFileError: an unreadable/malformed file (including a non-rotation or a file that is not
            UTF-8), different numbers of files, a GT and an estimate KITTI file of different
            lengths (both files and both lengths are named), or TUM files without a common stamp.
    """
    gps = [gt_paths] if isinstance(gt_paths, str | os.PathLike) else list(gt_paths)
    eps = [est_paths] if isinstance(est_paths, str | os.PathLike) else list(est_paths)
    if len(gps) != len(eps):
        raise PoseFileError(f"{len(gps)} ground-truth files but {len(eps)} estimate files")
    if not gps:
        raise PoseFileError("no pose files given")
    pairs = [read_pose_pair(gp, ep, max_diff) for gp, ep in zip(gps, eps, strict=True)]
    return evaluate([p.gt for p in pairs], [p.est for p in pairs], align)
