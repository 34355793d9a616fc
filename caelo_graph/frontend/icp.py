"""EIP ICP between consecutive keyframes (CAE-LO section 3.4, eq. 7; ground planes of section 4.3).

The refinement aligns the extended interest points (EIPs) of keyframe j (source) onto those of
keyframe i (target), starting from the composed frame-to-frame estimate of ``T_i_j``. At iteration
k (0-based) a correspondence is kept only when the nearest target point lies within

    d_k = d_0 * decay^k,   d_0 = 1.0 m, decay = 0.9, k < 50           (eq. 7, the authors' values)

(``RegistrationConfig.initial_threshold_m``, ``decay``, ``max_iterations``).

Each iteration: nearest neighbours within d_k (the target index built once), then the update:

- ``metric="plane"`` (default): one Gauss-Newton step on point-to-plane EIP residuals
  ``n_q . (T p - q)`` (target normals as Open3D's ``estimate_normals`` gives them, <= 20 neighbours
  within 1 m). Measured on KITTI 00 (six pairs of frames 16-37, 0.2 m voxel clouds, start perturbed by
  2 deg / 0.6 m): 1.7 cm / 0.05 deg mean error against GT, against 7.6 cm / 0.11 deg for
  point-to-point, whose forward error comes from the two scans sampling surfaces at different
  points;
- ``metric="point"`` (the paper's point-to-point ICP): the closed-form least-squares rigid fit
  (:func:`caelo_graph.se3.kabsch`) of the kept pairs, or a Gauss-Newton step when ground terms
  are added;
- with ground planes (``use_ground_planes`` and ground clouds given), point-to-plane ground
  residuals join the same Gauss-Newton step (section 4.3). Ground correspondences are gated at
  ``max(d_k, ground_voxel_m)``, since voxel-grid ground points are ~one voxel apart; target ground
  points whose normal is more than 15 deg from vertical are dropped; the ground residuals share
  one weight ``min(1, C_eip / C_ground)`` so that together they never outweigh the EIP residuals
  (otherwise thousands of ground terms, with slightly tilted normals, drag the weakly observed
  forward direction: 29 cm on the synthetic test scene).

Absurd points: the clouds are LiDAR-frame clouds, so points farther than
:data:`caelo_graph.frontend.projection.MAX_RANGE_M` (1 km) from their sensor are dropped on entry
(:func:`extract_ground`, :func:`icp_decaying`, :func:`refine_keyframe_edge`); the front end's EIPs,
taken from the spherical ring, never contain any, so this changes nothing on real scans but keeps
one garbage point out of Open3D's voxel grid (whose index overflows beyond ~1e9 voxels), the k-d
trees and the Gauss-Newton normal equations.

Compiled path (``use_numba=None``, the default where numba is installed; it replaces a path that
spent most of its ~0.5 s a call in ~80 Open3D kNN searches of ~8 ms): the nearest neighbours come
from a k-d tree that tracks the moving source between iterations (:class:`_KdTracker`: a query is searched, within
d_k only, when the triangle inequality cannot prove that its last answer still holds), and the
normal equations are summed in one compiled pass over the kept pairs (:func:`_gn_accumulate`),
without gathering them, and the normals are Open3D's, bit for bit, from a compiled copy of its
hybrid search, covariance and ``FastEigen3x3`` (:func:`_normals`). The numpy / Open3D path it
replaces (Open3D's kNN, :class:`_Index`, :func:`_gn_step` and ``estimate_normals``) stays as its oracle (``use_numba=False``): on 28 KITTI keyframe pairs (00, 01, 02,
03, 05, 08, 09) the same correspondences and iterations, T within 1.5e-15, at ~4x less time a call.

Iteration stops at ``max_iterations``, when the update falls below 1e-6 rad and 1e-5 m, or when
fewer than ``min_correspondences`` EIP pairs survive the threshold (then the last pose is kept).

Open3D objects are created and consumed here only; the public API takes and returns numpy.
Open3D (~0.6 s to import) is imported on first use, by :func:`voxel_downsample` and by the oracle
paths (``use_numba=False``, or no numba): with the compiled kernels an odometry run never loads it
(the ground extraction is :func:`voxel_centroids` or its kernels, the ICP compiled).
"""

from __future__ import annotations

import functools
import logging
import sys
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from caelo_graph import se3
from caelo_graph.config import RegistrationConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.information import information_from_correspondences
from caelo_graph.frontend.projection import MAX_RANGE_M, in_range
from caelo_graph.types import Edge

if TYPE_CHECKING:
    import open3d as o3d

log = logging.getLogger(__name__)

#: Ground points whose normal is tilted more than ~15 deg from vertical are dropped (curbs, walls).
GROUND_MIN_NORMAL_Z = float(np.cos(np.radians(15.0)))
#: Neighbourhood of the target normals: radius (m) and neighbour cap.
NORMAL_RADIUS_M = 1.0
NORMAL_MAX_NN = 20
IcpMetric = Literal["plane", "point"]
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


def _check_cloud(a: np.ndarray | None, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise GeometryError(f"{name}: expected shape (M, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return a


def _drop_far(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` (M, 3) without its points beyond :data:`MAX_RANGE_M` (logged); ``a`` itself if none."""
    ok = in_range(a)
    if ok.all():
        return a
    log.debug("%s: dropping %d points beyond %g m", name, int((~ok).sum()), MAX_RANGE_M)
    return a[ok]


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    """(N, 3) -> Open3D cloud. Open3D refuses read-only arrays (memory maps, frozen fixtures):
    those are copied, writable float64 C arrays are passed as they are."""
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.require(points, np.float64, ["C", "W"])))


#: Open3D's voxel grid indexes voxels with int32 per axis (it refuses a wider extent).
_O3D_MAX_VOXELS = 2**31 - 1


def _bounds(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) per-axis minimum and maximum of (N, 3) ``pts``, column by column (numpy's axis-0
    reduction of an (N, 3) array is ~10x slower)."""
    lo = np.array([pts[:, c].min() for c in range(3)])
    hi = np.array([pts[:, c].max() for c in range(3)])
    return lo, hi


def _check_voxel_grid(lo: np.ndarray, hi: np.ndarray, voxel_m: float, name: str) -> float:
    """``voxel_m`` as a float, after the checks of Open3D's voxel grid over the bounds ``lo``,
    ``hi`` of a cloud: ``voxel_m > 0``, and no more than 2^31 - 1 voxels along an axis
    (GeometryError otherwise)."""
    if not voxel_m > 0:
        raise GeometryError(f"{name}: voxel_m must be > 0, got {voxel_m}")
    with np.errstate(over="ignore"):
        extent = float(np.max(hi - lo)) / float(voxel_m)
    if not extent + 2.0 < _O3D_MAX_VOXELS:  # Open3D pads the grid by half a voxel each side
        raise GeometryError(
            f"{name}: the cloud spans {extent:.3g} voxels of {voxel_m} m along an axis, "
            f"more than Open3D's voxel grid can index ({_O3D_MAX_VOXELS})"
        )
    return float(voxel_m)


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) float64 -> (M, 3) float64 voxel-grid centroids (Open3D), metres, same frame, in the
    order of Open3D's hash map (:func:`voxel_centroids` gives the same points in numpy, sorted).

    Raises GeometryError (instead of Open3D's RuntimeError) when the cloud spans more than
    2^31 - 1 voxels along an axis.
    """
    pts = _check_cloud(points, "voxel_downsample: points")
    if len(pts) == 0:
        return pts.reshape(0, 3)
    v = _check_voxel_grid(*_bounds(pts), voxel_m, "voxel_downsample")
    return np.asarray(_pcd(pts).voxel_down_sample(v).points, dtype=np.float64)


def voxel_centroids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) float64 -> (M, 3) float64 voxel-grid centroids in numpy: the points of
    :func:`voxel_downsample` (Open3D's ``voxel_down_sample``), bit for bit, sorted by voxel index.

    Open3D's grid and arithmetic: the grid starts half a voxel below the cloud's minimum, point p
    falls in voxel ``floor((p - (min - voxel_m / 2)) / voxel_m)``, and a voxel's point is the sum
    of its points (in input order, as ``np.bincount`` adds them) divided by their count. Only the
    order differs: Open3D returns its hash map's order, this the lexicographic (i, j, k) order, which
    depends on the points alone. Raises GeometryError as :func:`voxel_downsample` does.
    """
    pts = _check_cloud(points, "voxel_centroids: points")
    if len(pts) == 0:
        return pts.reshape(0, 3)
    lo, hi = _bounds(pts)
    return _voxel_centroids(pts, lo, _check_voxel_grid(lo, hi, voxel_m, "voxel_centroids"))


def _voxel_centroids(pts: np.ndarray, lo: np.ndarray, v: float) -> np.ndarray:
    """:func:`voxel_centroids` of checked, finite, non-empty (N, 3) float64 ``pts`` whose per-axis
    minimum is ``lo``."""
    q = pts - (lo - v * 0.5)  # >= 0: the grid's origin is at or below every point
    q /= v
    ijk = q.astype(np.int64)  # truncation = floor for q >= 0
    n = [int(ijk[:, c].max()) + 1 for c in range(3)]
    if n[0] * n[1] * n[2] < 2**63:  # one int64 key, in (i, j, k) order
        keys = ijk[:, 0] * (n[1] * n[2])
        keys += ijk[:, 1] * n[2]
        keys += ijk[:, 2]
        order = np.argsort(keys)
        sorted_keys = keys[order]
        first = np.empty(len(keys), bool)  # first point of a voxel in key order
        first[0] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
        voxel = np.cumsum(first)
        voxel -= 1
        inverse = np.empty(len(keys), np.int64)
        inverse[order] = voxel
        counts = np.diff(np.append(np.flatnonzero(first), len(keys)))
    else:
        _, inverse, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
    out = np.empty((len(counts), 3), np.float64)
    for c in range(3):
        out[:, c] = np.bincount(inverse, weights=pts[:, c], minlength=len(counts))
    out /= counts[:, None]
    return out


def extract_ground(
    points: np.ndarray,
    voxel_m: float = RegistrationConfig.ground_voxel_m,
    z_max_m: float = RegistrationConfig.ground_z_max_m,
    *,
    use_numba: bool | None = None,
) -> np.ndarray:
    """Ground points for the point-to-plane terms (section 4.3): (G, 3) float64, LiDAR frame.

    The points with ``z < z_max_m`` (``RegistrationConfig.ground_z_max_m``, default -1.2 m: the
    KITTI sensor is 1.73 m high) within
    :data:`~caelo_graph.frontend.projection.MAX_RANGE_M` (1 km) of the sensor, voxel-grid downsampled at
    ``voxel_m`` (``RegistrationConfig.ground_voxel_m``) by :func:`voxel_centroids` (Open3D's
    centroids, in numpy: the front end does not load Open3D). Points that are not finite or lie
    beyond that range are dropped (a corrupt scan may hold them): they are no ground, and one of
    them would stretch the voxel grid. A scan with no such point gives (0, 3).

    use_numba: None: the compiled kernels (:func:`caelo_graph.kernels.ground_points`,
    :func:`~caelo_graph.kernels.voxel_grid_keys`, :func:`~caelo_graph.kernels.centroids_by_key`;
    the same points bit for bit, ~2.5x faster) where numba is available and the kernels module is
    already loaded, so that the first scan of a run does not pay numba's import; False: numpy
    (the oracle); True: the kernels.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeometryError(f"extract_ground: points: expected shape (M, 3), got {pts.shape}")
    kernels = _ground_kernels(use_numba)
    if kernels is not None:
        ground = kernels.ground_points(np.ascontiguousarray(pts), float(z_max_m), MAX_RANGE_M**2)
    else:
        ok = in_range(pts)
        with np.errstate(invalid="ignore"):
            ok &= pts[:, 2] < z_max_m
        ground = pts[ok]  # finite (in range)
    if len(ground) == 0:
        return ground.reshape(0, 3)
    lo, hi = _bounds(ground)
    v = _check_voxel_grid(lo, hi, voxel_m, "extract_ground")
    if kernels is not None:
        keys, ok_grid = kernels.voxel_grid_keys(ground, lo, v)
        if ok_grid:
            return kernels.centroids_by_key(ground, keys, np.argsort(keys))
    return _voxel_centroids(ground, lo, v)


def _ground_kernels(use_numba: bool | None) -> Any:
    """:mod:`caelo_graph.kernels` for :func:`extract_ground`, or None (see its ``use_numba``)."""
    if use_numba is False:
        return None
    if use_numba is None and "caelo_graph.kernels" not in sys.modules:
        return None
    from caelo_graph.kernels import load

    return load(use_numba)


def _normals(points: np.ndarray, radius_m: float, use_numba: bool | None = None) -> np.ndarray:
    """(G, 3) unit normals (Open3D PCA on <= 20 neighbours within ``radius_m``), oriented to +z.

    use_numba: None (default): the compiled kernel (:func:`_normals_kernel` over a
    :func:`_kd_build` tree) where :func:`caelo_graph.kernels.load` says the kernels run; False:
    Open3D's ``estimate_normals(KDTreeSearchParamHybrid(radius_m, NORMAL_MAX_NN))``, its oracle;
    True: the kernel, ConfigError without numba.

    The kernel reproduces Open3D's neighbours, covariance and closed-form eigenvector operation by
    operation (see :func:`_normals_kernel`), so the normals are Open3D's bit for bit: on KITTI 00
    keyframe EIP clouds (~25k points, 1 m) and ground clouds (~5k, 1.5 m), raw and voxelised
    bundled scans, repeated points and clouds of fewer than 3 points. The one difference left is
    the order of exactly equidistant distinct neighbours (nanoflann's visiting order, index order
    here), which only a lattice of points makes common (~1/3 of the normals of a 0.1 m grid
    differ). One thread, against Open3D's two: ~42 against ~52 ms on a 25k EIP cloud, ~6 against
    ~10 ms on a 5k ground cloud (KITTI 00 keyframe 0), and no Open3D import (~0.6 s).
    """
    if use_numba is not False:
        from caelo_graph.kernels import load

        if load(use_numba) is not None:
            pts = np.require(points, np.float64, ["C"])
            if len(pts) == 0:
                return np.zeros((0, 3))
            n = _jit_normals()(*_jit_kd()[0](pts, _KD_LEAF), _KD_LEAF, float(radius_m),
                               NORMAL_MAX_NN)
            n[n[:, 2] < 0] *= -1.0
            return n
    import open3d as o3d

    pc = _pcd(points)
    pc.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius_m), max_nn=NORMAL_MAX_NN)
    )
    n = np.asarray(pc.normals, dtype=np.float64)
    n[n[:, 2] < 0] *= -1.0
    return n


def _eigvec0(a00, a01, a02, a11, a12, a22, ev):  # noqa: ANN001, ANN202
    """Open3D's ``ComputeEigenvector0`` (EstimateNormals.cpp): the unit eigenvector of the
    symmetric (scaled) matrix for eigenvalue ``ev``, the widest cross product of two rows of
    ``A - ev I``. Compiled into :func:`_normals_kernel`."""
    r0x, r0y, r0z = a00 - ev, a01, a02
    r1x, r1y, r1z = a01, a11 - ev, a12
    r2x, r2y, r2z = a02, a12, a22 - ev
    c01x, c01y, c01z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c02x, c02y, c02z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c12x, c12y, c12z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    d0 = (c01x * c01x + c01y * c01y) + c01z * c01z  # Eigen's dot of a Vector3d, left to right
    d1 = (c02x * c02x + c02y * c02y) + c02z * c02z
    d2 = (c12x * c12x + c12y * c12y) + c12z * c12z
    dmax = d0
    imax = 0
    if d1 > dmax:
        dmax = d1
        imax = 1
    if d2 > dmax:
        imax = 2
    if imax == 0:
        s = np.sqrt(d0)
        return c01x / s, c01y / s, c01z / s
    if imax == 1:
        s = np.sqrt(d1)
        return c02x / s, c02y / s, c02z / s
    s = np.sqrt(d2)
    return c12x / s, c12y / s, c12z / s


def _eigvec1(a00, a01, a02, a11, a12, a22, e0, e1, e2, ev):  # noqa: ANN001, ANN202
    """Open3D's ``ComputeEigenvector1``: the eigenvector for ``ev`` orthogonal to the unit
    eigenvector ``(e0, e1, e2)``, from the 2x2 problem in the plane orthogonal to it. Compiled
    into :func:`_normals_kernel`."""
    if abs(e0) > abs(e1):
        inv = 1.0 / np.sqrt(e0 * e0 + e2 * e2)
        ux, uy, uz = -e2 * inv, 0.0, e0 * inv
    else:
        inv = 1.0 / np.sqrt(e1 * e1 + e2 * e2)
        ux, uy, uz = 0.0, e2 * inv, -e1 * inv
    vx, vy, vz = e1 * uz - e2 * uy, e2 * ux - e0 * uz, e0 * uy - e1 * ux
    aux = a00 * ux + a01 * uy + a02 * uz
    auy = a01 * ux + a11 * uy + a12 * uz
    auz = a02 * ux + a12 * uy + a22 * uz
    avx = a00 * vx + a01 * vy + a02 * vz
    avy = a01 * vx + a11 * vy + a12 * vz
    avz = a02 * vx + a12 * vy + a22 * vz
    m00 = ux * aux + uy * auy + uz * auz - ev
    m01 = ux * avx + uy * avy + uz * avz
    m11 = vx * avx + vy * avy + vz * avz - ev
    abs00, abs01, abs11 = abs(m00), abs(m01), abs(m11)
    if abs00 >= abs11:
        if max(abs00, abs01) > 0:
            if abs00 >= abs01:
                m01 /= m00
                m00 = 1.0 / np.sqrt(1.0 + m01 * m01)
                m01 *= m00
            else:
                m00 /= m01
                m01 = 1.0 / np.sqrt(1.0 + m00 * m00)
                m00 *= m01
            return m01 * ux - m00 * vx, m01 * uy - m00 * vy, m01 * uz - m00 * vz
        return ux, uy, uz
    if max(abs11, abs01) > 0:
        if abs11 >= abs01:
            m01 /= m11
            m11 = 1.0 / np.sqrt(1.0 + m01 * m01)
            m01 *= m11
        else:
            m11 /= m01
            m01 = 1.0 / np.sqrt(1.0 + m11 * m11)
            m11 *= m01
        return m11 * ux - m01 * vx, m11 * uy - m01 * vy, m11 * uz - m01 * vz
    return ux, uy, uz


def _fast_eigen3x3(c00, c01, c02, c11, c12, c22):  # noqa: ANN001, ANN202
    """Open3D's ``FastEigen3x3`` (EstimateNormals.cpp; Eberly's "robust eigensolver for 3x3
    symmetric matrices"): the eigenvector of the smallest eigenvalue of the covariance, (0, 0, 0)
    for a zero matrix. The same operations in the same order. Compiled into :func:`_normals_kernel`."""
    m = max(c00, c01, c02, c11, c12, c22)  # Eigen's maxCoeff over the 9 (symmetric) entries
    if m == 0:
        return 0.0, 0.0, 0.0
    a00, a01, a02, a11, a12, a22 = c00 / m, c01 / m, c02 / m, c11 / m, c12 / m, c22 / m
    norm = (a01 * a01 + a02 * a02) + a12 * a12
    if norm > 0:
        q = ((a00 + a11) + a22) / 3.0
        b00, b11, b22 = a00 - q, a11 - q, a22 - q
        p = np.sqrt((((b00 * b00 + b11 * b11) + b22 * b22) + norm * 2.0) / 6.0)
        k00 = b11 * b22 - a12 * a12
        k01 = a01 * b22 - a12 * a02
        k02 = a01 * a12 - b11 * a02
        det = ((b00 * k00 - a01 * k01) + a02 * k02) / ((p * p) * p)
        half_det = min(max(det * 0.5, -1.0), 1.0)
        angle = np.arccos(half_det) / 3.0
        beta2 = np.cos(angle) * 2.0
        beta0 = np.cos(angle + 2.09439510239319549) * 2.0
        beta1 = -(beta0 + beta2)
        ev0, ev1, ev2 = q + p * beta0, q + p * beta1, q + p * beta2
        if half_det >= 0:
            x0, x1, x2 = _eigvec0(a00, a01, a02, a11, a12, a22, ev2)
            if ev2 < ev0 and ev2 < ev1:
                return x0, x1, x2
            y0, y1, y2 = _eigvec1(a00, a01, a02, a11, a12, a22, x0, x1, x2, ev1)
            if ev1 < ev0 and ev1 < ev2:
                return y0, y1, y2
            return y1 * x2 - y2 * x1, y2 * x0 - y0 * x2, y0 * x1 - y1 * x0  # evec1 x evec2
        x0, x1, x2 = _eigvec0(a00, a01, a02, a11, a12, a22, ev0)
        if ev0 < ev1 and ev0 < ev2:
            return x0, x1, x2
        y0, y1, y2 = _eigvec1(a00, a01, a02, a11, a12, a22, x0, x1, x2, ev1)
        if ev1 < ev0 and ev1 < ev2:
            return y0, y1, y2
        return x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0  # evec0 x evec1
    d00, d11, d22 = a00 * m, a11 * m, a22 * m  # Open3D scales back before comparing
    if d00 < d11 and d00 < d22:
        return 1.0, 0.0, 0.0
    if d11 < d00 and d11 < d22:
        return 0.0, 1.0, 0.0
    return 0.0, 0.0, 1.0


def _normals_kernel(
    perm: np.ndarray,
    dims: np.ndarray,
    splits: np.ndarray,
    ordered: np.ndarray,
    leaf: int,
    radius: float,
    max_nn: int,
) -> np.ndarray:
    """Compiled (see :func:`_jit_normals`): Open3D's ``PointCloud.estimate_normals`` with
    ``KDTreeSearchParamHybrid(radius, max_nn)`` on a cloud without normals, over the
    :func:`_kd_build` tree ``(perm, dims, splits, ordered)`` of the cloud: (M, 3) float64 normals,
    row i for point i of the cloud, not oriented (the eigenvector's sign as ``FastEigen3x3`` leaves
    it, as Open3D does on a cloud without normals; :func:`_normals` then flips them to +z).

    What it reproduces, operation by operation (Open3D 0.20: cpp/open3d/geometry/KDTreeFlann.cpp,
    EstimateNormals.cpp, PointCloud.cpp ``EstimatePerPointCovariances``, utility/Eigen.cpp; its
    x86-64 wheel is plain SSE2 code without fused multiply-adds, as numba's is):

    - the neighbours: ``SearchHybrid`` is nanoflann's exact kNN of ``max_nn`` points (the query
      itself included), ascending, cut at ``lower_bound(radius * radius)``: the squared
      distances ``((0 + dx^2) + dy^2) + dz^2`` (``dx`` = query - point) strictly below
      ``radius * radius``. Here: the ``max_nn`` nearest in the tree with the same sum and cut,
      ascending; equal distances in index order (nanoflann keeps the first its tree visits), which
      changes nothing where the equal points coincide (equal terms) and, between distinct points,
      only the order of summation or the member at the cut;
    - the covariance (``utility::ComputeCovariance``): the cumulants ``x, y, z, xx, xy, xz, yy,
      yz, zz`` summed over the neighbours in that order, each divided by their count, then
      ``E[ab] - E[a] E[b]``. Fewer than 3 neighbours: the identity, whose ``FastEigen3x3`` is
      (0, 0, 1);
    - the normal: ``FastEigen3x3`` (:func:`_fast_eigen3x3`); a zero vector (a zero covariance)
      becomes (0, 0, 1), as in ``EstimateNormals``.

    The search: queries in tree order, near child first, a node pruned when the squared distance
    to its box (per-axis offsets, summed like the distances, so never above a point's distance)
    exceeds the ``max_nn``-th best (``radius * radius`` until ``max_nn`` are found).
    """
    m = ordered.shape[0]
    out = np.empty((m, 3), np.float64)
    r2 = radius * radius
    depth = 0
    s = m
    while s > leaf:
        s = (s + 1) // 2
        depth += 1
    st_i = np.empty((depth + 2, 3), np.int64)
    st_o = np.empty((depth + 2, 3), np.float64)  # squared offsets of q from the node's box, by axis
    bd = np.empty(max_nn + 1, np.float64)  # the best squared distances, ascending
    bi = np.empty(max_nn + 1, np.int64)  # their points (original indices, for ties)
    bt = np.empty(max_nn + 1, np.int64)  # their positions in ``ordered``
    for qt in range(m):  # the queries in tree order (neighbours share paths and cache lines)
        qx, qy, qz = ordered[qt, 0], ordered[qt, 1], ordered[qt, 2]
        cnt = 0
        st_i[0, 0], st_i[0, 1], st_i[0, 2] = 0, 0, m
        st_o[0, 0], st_o[0, 1], st_o[0, 2] = 0.0, 0.0, 0.0
        sp = 1
        while sp > 0:
            sp -= 1
            worst = bd[cnt - 1] if cnt == max_nn else r2
            # A lower bound on the sum below, rounded the same way (so never above it).
            if (st_o[sp, 0] + st_o[sp, 1]) + st_o[sp, 2] > worst:
                continue
            node, lo, hi = st_i[sp, 0], st_i[sp, 1], st_i[sp, 2]
            if hi - lo <= leaf:
                for t in range(lo, hi):
                    dx = qx - ordered[t, 0]
                    dy = qy - ordered[t, 1]
                    dz = qz - ordered[t, 2]
                    d2 = (dx * dx + dy * dy) + dz * dz
                    if not d2 < r2:
                        continue
                    j = perm[t]
                    if cnt == max_nn and (d2 > bd[cnt - 1] or (d2 == bd[cnt - 1] and j > bi[cnt - 1])):
                        continue
                    k = cnt if cnt < max_nn else max_nn - 1  # insert, dropping the last if full
                    while k > 0 and (bd[k - 1] > d2 or (bd[k - 1] == d2 and bi[k - 1] > j)):
                        bd[k] = bd[k - 1]
                        bi[k] = bi[k - 1]
                        bt[k] = bt[k - 1]
                        k -= 1
                    bd[k] = d2
                    bi[k] = j
                    bt[k] = t
                    if cnt < max_nn:
                        cnt += 1
                continue
            dim = dims[node]
            diff = (qx if dim == 0 else qy if dim == 1 else qz) - splits[node]
            mid = (lo + hi) // 2
            o0, o1, o2 = st_o[sp, 0], st_o[sp, 1], st_o[sp, 2]
            if diff < 0.0:  # near: left [lo, mid), pushed last; far: right
                st_i[sp, 0], st_i[sp, 1], st_i[sp, 2] = 2 * node + 2, mid, hi
                st_i[sp + 1, 0], st_i[sp + 1, 1], st_i[sp + 1, 2] = 2 * node + 1, lo, mid
            else:
                st_i[sp, 0], st_i[sp, 1], st_i[sp, 2] = 2 * node + 1, lo, mid
                st_i[sp + 1, 0], st_i[sp + 1, 1], st_i[sp + 1, 2] = 2 * node + 2, mid, hi
            st_o[sp + 1, 0], st_o[sp + 1, 1], st_o[sp + 1, 2] = o0, o1, o2
            st_o[sp, dim] = max(st_o[sp, dim], diff * diff)
            sp += 2
        i = perm[qt]
        if cnt < 3:
            out[i, 0], out[i, 1], out[i, 2] = 0.0, 0.0, 1.0
            continue
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0
        for k in range(cnt):
            t = bt[k]
            x, y, z = ordered[t, 0], ordered[t, 1], ordered[t, 2]
            s0 += x
            s1 += y
            s2 += z
            s3 += x * x
            s4 += x * y
            s5 += x * z
            s6 += y * y
            s7 += y * z
            s8 += z * z
        c = float(cnt)
        s0, s1, s2, s3, s4, s5, s6, s7, s8 = (s0 / c, s1 / c, s2 / c, s3 / c, s4 / c, s5 / c,
                                              s6 / c, s7 / c, s8 / c)
        nx, ny, nz = _fast_eigen3x3(s3 - s0 * s0, s4 - s0 * s1, s5 - s0 * s2,
                                    s6 - s1 * s1, s7 - s1 * s2, s8 - s2 * s2)
        if nx == 0.0 and ny == 0.0 and nz == 0.0:
            nx, ny, nz = 0.0, 0.0, 1.0
        out[i, 0], out[i, 1], out[i, 2] = nx, ny, nz
    return out


@functools.cache
def _jit_normals() -> Callable[..., Any]:
    """:func:`_normals_kernel`, with :func:`_fast_eigen3x3`, :func:`_eigvec0` and :func:`_eigvec1`,
    compiled like :func:`_jit_kd`, once per process."""
    import numba

    def jit(fn: Callable[..., Any]) -> Callable[..., Any]:
        try:
            return numba.njit(nogil=True, cache=True)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return numba.njit(nogil=True)(fn)

    # The kernel and the solver call their helpers by name: compile them from copies whose globals
    # name the compiled helpers (the module keeps the plain Python functions).
    g = dict(globals())
    for f in (_eigvec0, _eigvec1, _fast_eigen3x3):
        g[f.__name__] = jit(_rebind(f, g))
    return jit(_rebind(_normals_kernel, g))


def _rebind(fn: Callable[..., Any], g: dict[str, Any]) -> Callable[..., Any]:
    """``fn`` resolving its globals in ``g`` (where its helpers are the compiled ones)."""
    return types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__, fn.__closure__)


class _Index:
    """Nearest-neighbour index over a fixed (M, 3) cloud (Open3D core NNS): the path that
    :class:`_KdTracker` replaces, kept as its oracle (``icp_decaying(..., use_numba=False)``)."""

    def __init__(self, points: np.ndarray) -> None:
        import open3d as o3d

        self._tensor = o3d.core.Tensor
        self._nns = o3d.core.nns.NearestNeighborSearch(self._tensor(np.ascontiguousarray(points)))
        self._nns.knn_index()

    def nearest(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) int64 index and (Q,) float64 squared distance of each query's nearest point."""
        idx, d2 = self._nns.knn_search(self._tensor(np.ascontiguousarray(query)), 1)
        return idx.numpy()[:, 0].astype(np.int64), d2.numpy()[:, 0].astype(np.float64)

    def within(self, query: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) bool: the query's nearest point is closer than ``d`` (squared distance < d * d);
        (Q,) int64: that nearest point (whatever its distance)."""
        idx, d2 = self.nearest(query)
        return d2 < d * d, idx


#: Leaf size of the compiled k-d tree (:func:`_kd_build`).
_KD_LEAF = 16
#: Margin (m) of :func:`_kd_track`'s proofs over rounding (~1e-15 m on distances below 1 km).
_TRACK_EPS_M = 1e-9


def _kd_build(pts: np.ndarray, leaf: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Compiled (see :func:`_jit_kd`): an implicit, balanced k-d tree over (M, 3) float64 ``pts``.

    Node n covers ``perm[lo:hi]`` and splits it at ``mid = (lo + hi) // 2`` along ``dims[n]`` (the
    widest axis of its points): its children 2n + 1 (``[lo, mid)``, coordinates <= ``splits[n]``) and
    2n + 2 (``[mid, hi)``, coordinates >= ``splits[n]``); nodes of at most ``leaf`` points are
    leaves. Returns (perm (M,) int64, dims, splits, ``pts[perm]``).
    """
    m = pts.shape[0]
    depth = 0
    s = m
    while s > leaf:
        s = (s + 1) // 2
        depth += 1
    n_nodes = (1 << (depth + 1)) - 1
    dims = np.zeros(n_nodes, np.int64)
    splits = np.zeros(n_nodes, np.float64)
    perm = np.arange(m)
    stack = np.empty((2 * depth + 2, 3), np.int64)
    stack[0, 0], stack[0, 1], stack[0, 2] = 0, 0, m
    sp = 1
    while sp > 0:
        sp -= 1
        node, lo, hi = stack[sp, 0], stack[sp, 1], stack[sp, 2]
        if hi - lo <= leaf:
            continue
        dim = 0
        widest = -1.0
        for c in range(3):
            a = pts[perm[lo], c]
            b = a
            for t in range(lo + 1, hi):
                v = pts[perm[t], c]
                a = min(a, v)
                b = max(b, v)
            if b - a > widest:
                widest = b - a
                dim = c
        mid = (lo + hi) // 2
        left, right = lo, hi - 1  # Hoare's selection: perm[mid] to its place along dim
        while left < right:
            pivot = pts[perm[(left + right) // 2], dim]
            a, b = left, right
            while a <= b:
                while pts[perm[a], dim] < pivot:
                    a += 1
                while pts[perm[b], dim] > pivot:
                    b -= 1
                if a <= b:
                    t = perm[a]
                    perm[a] = perm[b]
                    perm[b] = t
                    a += 1
                    b -= 1
            if mid <= b:
                right = b
            elif mid >= a:
                left = a
            else:
                break
        dims[node] = dim
        splits[node] = pts[perm[mid], dim]
        stack[sp, 0], stack[sp, 1], stack[sp, 2] = 2 * node + 1, lo, mid
        stack[sp + 1, 0], stack[sp + 1, 1], stack[sp + 1, 2] = 2 * node + 2, mid, hi
        sp += 2
    ordered = np.empty((m, 3), np.float64)
    for t in range(m):
        for c in range(3):
            ordered[t, c] = pts[perm[t], c]
    return perm, dims, splits, ordered


def _kd_track(
    perm: np.ndarray,
    dims: np.ndarray,
    splits: np.ndarray,
    ordered: np.ndarray,
    leaf: int,
    query: np.ndarray,
    r2: float,
    eps: float,
    prev: np.ndarray,
    nearest: np.ndarray,
    others: np.ndarray,
) -> np.ndarray:
    """Compiled (see :func:`_jit_kd`): each (Q, 3) ``query`` point's nearest tree point among those
    at squared distance ``(dx*dx + dy*dy) + dz*dz < r2`` (Open3D's sum, bit for bit): (Q,) int64
    index into the tree's cloud, -1 where none. A query is searched only when the state of the last
    calls cannot prove its answer; the state, updated in place:

    prev (Q, 3): the queries of the last call (the same cloud, moved since);
    nearest (Q,) int64: the nearest point found by the query's last search (-1: none within it);
    others (Q,) float64: a lower bound on the distance (m) from the query, where it is now, to every
        tree point but ``nearest``: at a search, the second-nearest distance, or sqrt(r2) when
        no second point lies within sqrt(r2); then less each call's displacement of the query.

    A query with ``nearest`` j whose distance now, ``r``, is below ``others`` (by 2 ``eps``, a
    margin far above rounding) still has j as its nearest (every other point is at ``>= others``);
    a query with ``others >= sqrt(r2)`` (by ``eps``) and j beyond ``r2`` (or none) has no point
    within ``sqrt(r2)``. The others are searched (2 nearest within ``sqrt(r2)``, pruned by the
    second) and their state reset. Ties of equal distance keep the first point found.
    """
    m = ordered.shape[0]
    nq = query.shape[0]
    out = np.full(nq, -1, np.int64)
    r = np.sqrt(r2)
    depth = 0
    s = m
    while s > leaf:
        s = (s + 1) // 2
        depth += 1
    st_i = np.empty((depth + 2, 3), np.int64)
    st_b = np.empty(depth + 2, np.float64)
    for i in range(nq):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        dx = qx - prev[i, 0]
        dy = qy - prev[i, 1]
        dz = qz - prev[i, 2]
        prev[i, 0], prev[i, 1], prev[i, 2] = qx, qy, qz
        lower = others[i] - np.sqrt((dx * dx + dy * dy) + dz * dz)
        others[i] = lower
        j = nearest[i]
        if j >= 0:
            dx = qx - ordered[j, 0]  # ``nearest`` holds positions in ``ordered``
            dy = qy - ordered[j, 1]
            dz = qz - ordered[j, 2]
            d2 = (dx * dx + dy * dy) + dz * dz
            if np.sqrt(d2) < lower - 2.0 * eps:  # j is still the nearest
                if d2 < r2:
                    out[i] = perm[j]
                continue
            if lower - eps >= r and not d2 < r2:  # nothing within r
                continue
        elif lower - eps >= r:
            continue
        best1 = r2
        best2 = r2
        b1 = -1
        st_i[0, 0], st_i[0, 1], st_i[0, 2] = 0, 0, m
        st_b[0] = 0.0
        sp = 1
        while sp > 0:
            sp -= 1
            if st_b[sp] >= best2:
                continue
            node, lo, hi = st_i[sp, 0], st_i[sp, 1], st_i[sp, 2]
            if hi - lo <= leaf:
                for t in range(lo, hi):
                    dx = qx - ordered[t, 0]
                    dy = qy - ordered[t, 1]
                    dz = qz - ordered[t, 2]
                    d2 = (dx * dx + dy * dy) + dz * dz
                    if d2 < best1:
                        best2 = best1
                        best1 = d2
                        b1 = t
                    elif d2 < best2:
                        best2 = d2
                continue
            dim = dims[node]
            diff = (qx if dim == 0 else qy if dim == 1 else qz) - splits[node]
            mid = (lo + hi) // 2
            bound = st_b[sp]
            if diff < 0.0:  # near: left [lo, mid), pushed last; far: right
                st_i[sp, 0], st_i[sp, 1], st_i[sp, 2] = 2 * node + 2, mid, hi
                st_i[sp + 1, 0], st_i[sp + 1, 1], st_i[sp + 1, 2] = 2 * node + 1, lo, mid
            else:
                st_i[sp, 0], st_i[sp, 1], st_i[sp, 2] = 2 * node + 1, lo, mid
                st_i[sp + 1, 0], st_i[sp + 1, 1], st_i[sp + 1, 2] = 2 * node + 2, mid, hi
            st_b[sp] = max(bound, diff * diff)
            st_b[sp + 1] = bound
            sp += 2
        nearest[i] = b1
        others[i] = np.sqrt(best2)
        if b1 >= 0:
            out[i] = perm[b1]
    return out


def _gn_accumulate(
    moved: np.ndarray,
    tgt: np.ndarray,
    normals: np.ndarray,
    idx: np.ndarray,
    weight: float,
    point: bool,
    H: np.ndarray,
    g: np.ndarray,
) -> None:
    """Compiled (see :func:`_jit_kd`): add the pairs ``(moved[i], tgt[idx[i]])`` with
    ``idx[i] >= 0`` to the Gauss-Newton system ``H`` (6, 6; upper triangle only), ``g`` (6,) of
    :func:`_gn_step`, in place, each term weighted by ``weight``.

    point=False: the point-to-plane residual ``e = n . (p' - q)``, ``n = normals[idx[i]]``,
    ``J = [p' x n, n]``; point=True: the three point-to-point residuals of ``p' - q``, which are
    point-to-plane residuals with the unit axes as normals (row k of ``[-[p']x, I]`` is
    ``[p' x e_k, e_k]``). The same sums as :func:`_gn_step`'s, in another order (equal to rounding).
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


@functools.cache
def _jit_kd() -> tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]:
    """:func:`_kd_build`, :func:`_kd_track` and :func:`_gn_accumulate` compiled by ``numba.njit(nogil=True, cache=True)``
    (without the cache where no folder can hold it), once per process."""
    import numba

    def jit(fn: Callable[..., Any]) -> Callable[..., Any]:
        try:
            return numba.njit(nogil=True, cache=True)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return numba.njit(nogil=True)(fn)

    return jit(_kd_build), jit(_kd_track), jit(_gn_accumulate)


class _KdTracker:
    """Nearest neighbours within a radius of a fixed (M, 3) cloud for one query cloud that moves
    between calls (ICP's transformed source): a compiled k-d tree (:func:`_kd_build`) and
    :func:`_kd_track`. Replaces :class:`_Index` in :func:`icp_decaying`, with the same results.

    Why it is cheaper: Open3D's unbounded kNN (~8 ms a search of 25k KITTI EIPs, on every core,
    twice per iteration with the ground) searches each query afresh, while a nearest point is used
    only within the eq. 7 threshold d_k and, after the first iterations, the source moves by
    millimetres an iteration. The tracker searches within d_k only, and only the queries whose
    answer the last search does not prove (see :func:`_kd_track`): a few percent once the ICP
    settles.

    Why it is exact: a proved answer is what a search gives, by the triangle inequality, with a
    1e-9 m margin over rounding; a search finds the minimum of Open3D's squared distance, bit for
    bit. So the kept queries and their nearest points are :meth:`_Index.within`'s, save a tie of
    exactly equal distances (none on the KITTI keyframe pairs, see ``tests/test_registration.py``).
    """

    def __init__(self, points: np.ndarray, n_queries: int) -> None:
        build, self._track, _ = _jit_kd()
        self._tree = build(np.ascontiguousarray(points, dtype=np.float64), _KD_LEAF)
        self._prev = np.zeros((n_queries, 3))
        self._nearest = np.full(n_queries, -1, np.int64)
        self._others = np.full(n_queries, -np.inf)  # no answer proved: search all at first

    def within(self, query: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) bool: the query's nearest point is closer than ``d``; (Q,) int64: that point where
        kept (-1 elsewhere). ``query``: the (Q, 3) query cloud, moved since the last call."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        if q.shape != self._prev.shape:
            raise ValueError(f"_KdTracker: expected {self._prev.shape} queries, got {q.shape}")
        idx = self._track(*self._tree, _KD_LEAF, q, float(d) * float(d), _TRACK_EPS_M,
                          self._prev, self._nearest, self._others)
        return idx >= 0, idx


def _nn_index(points: np.ndarray, n_queries: int, use_numba: bool | None) -> _Index | _KdTracker:
    """:class:`_KdTracker` where the numba kernels run (:func:`caelo_graph.kernels.load`: numba
    installed and ``CAELO_GRAPH_NUMBA`` not 0; ``use_numba=False``: never), else :class:`_Index`."""
    if use_numba is not False:
        from caelo_graph.kernels import load

        if load(use_numba) is not None:
            return _KdTracker(points, n_queries)
    return _Index(points)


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


def icp_decaying(
    src: np.ndarray,
    tgt: np.ndarray,
    T_init: np.ndarray,
    cfg: RegistrationConfig,
    src_ground: np.ndarray | None = None,
    tgt_ground: np.ndarray | None = None,
    min_correspondences: int = 30,
    metric: IcpMetric = "plane",
    use_numba: bool | None = None,
) -> IcpResult:
    """ICP with the eq. 7 decaying rejection threshold (see the module docstring).

    Args:
        src: (M, 3) float64 source points (e.g. EIPs of keyframe j), metres, source frame.
        tgt: (M', 3) float64 target points (EIPs of keyframe i), target frame. Points of src, tgt
            and the ground clouds beyond ``MAX_RANGE_M`` of their sensor are dropped.
        T_init: (4, 4) initial ``T_tgt_src``.
        cfg: thresholds, decay, iteration cap; ``use_ground_planes`` / ``ground_voxel_m``.
        src_ground, tgt_ground: optional (G, 3) ground points (see :func:`extract_ground`), used
            when both are given and ``cfg.use_ground_planes``.
        min_correspondences: stop when fewer EIP pairs than this survive the threshold.
        metric: "plane" (point-to-plane EIP residuals, default) or "point" (point-to-point).
        use_numba: None (default): the compiled path where numba is available (nearest points by
            :class:`_KdTracker`, normal equations by :func:`_gn_accumulate`); False: the numpy /
            Open3D path it replaces and is tested against (Open3D's kNN, :class:`_Index`, and
            :func:`_gn_step`: the same correspondences and iterations, T equal to rounding);
            True: the compiled path, ConfigError without numba.

    Returns:
        :class:`IcpResult`; ``iterations`` is 0 when even the first threshold leaves too few pairs.

    Raises:
        GeometryError: bad shapes, NaNs, a non-SE(3) ``T_init``, an empty target.
    """
    src = _drop_far(_check_cloud(src, "icp: src"), "icp: src")
    tgt = _drop_far(_check_cloud(tgt, "icp: tgt"), "icp: tgt")
    if len(tgt) == 0:
        raise GeometryError("icp: the target cloud is empty")
    T = se3.check_se3(np.array(T_init, dtype=np.float64), "icp: T_init").copy()
    if metric not in ("plane", "point"):
        raise GeometryError(f"icp: metric must be 'plane' or 'point', got {metric!r}")
    schedule = threshold_schedule(cfg)
    index = _nn_index(tgt, len(src), use_numba)
    t_normals = _normals(tgt, NORMAL_RADIUS_M, use_numba) if metric == "plane" else None

    use_ground = cfg.use_ground_planes and src_ground is not None and tgt_ground is not None
    if use_ground:
        gs = _drop_far(_check_cloud(src_ground, "icp: src_ground"), "icp: src_ground")
        gt = _drop_far(_check_cloud(tgt_ground, "icp: tgt_ground"), "icp: tgt_ground")
        use_ground = len(gs) >= 3 and len(gt) >= 3
    if use_ground:
        g_normals = _normals(gt, 3.0 * cfg.ground_voxel_m, use_numba)
        flat = np.abs(g_normals[:, 2]) >= GROUND_MIN_NORMAL_Z
        gt, g_normals = gt[flat], g_normals[flat]
        use_ground = len(gt) >= 3
    if use_ground:
        g_index = _nn_index(gt, len(gs), use_numba)

    def correspondences(T_: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        moved_ = se3.transform_points(T_, src)
        keep_, idx_ = index.within(moved_, float(d))
        return moved_, keep_, idx_

    # The compiled path: the nearest points of _KdTracker (-1 where not kept) go straight into the
    # normal equations (_gn_accumulate), without gathering the pairs.
    fused = isinstance(index, _KdTracker)
    used: list[float] = []
    for d in schedule:
        moved_all, keep, idx = correspondences(T, d)
        n_eip = int(np.count_nonzero(keep))
        if n_eip < min_correspondences:
            break
        if use_ground:
            g_moved_all = se3.transform_points(T, gs)
            gd = max(float(d), float(cfg.ground_voxel_m))
            gk, gidx = g_index.within(g_moved_all, gd)
            n_g = int(np.count_nonzero(gk))
            # The ground's total weight never exceeds the EIPs'.
            w_g = min(1.0, n_eip / n_g) if n_g else 1.0
        if metric == "point" and not use_ground:
            T_new = se3.kabsch(src[keep], tgt[idx[keep]])
        elif fused:
            accumulate = _jit_kd()[2]
            H, g = np.zeros((6, 6)), np.zeros(6)
            normals = tgt if t_normals is None else t_normals  # unread for "point"
            accumulate(moved_all, tgt, normals, idx, 1.0, metric == "point", H, g)
            if use_ground:
                accumulate(g_moved_all, gt, g_normals, gidx, w_g, False, H, g)
            T_new = se3.exp(_solve_gn(H + np.triu(H, 1).T, g)) @ T
        else:
            empty = np.zeros((0, 3))
            moved = se3.transform_points(T, src[keep])
            q = tgt[idx[keep]]
            if metric == "plane":
                pp = (empty, empty)
                planes = [(moved, q, t_normals[idx[keep]], np.ones(n_eip))]
            else:
                pp = (moved, q)
                planes = []
            if use_ground:
                planes.append(
                    (g_moved_all[gk], gt[gidx[gk]], g_normals[gidx[gk]], np.full(n_g, w_g))
                )
            pm = np.concatenate([p[0] for p in planes]) if planes else empty
            pq = np.concatenate([p[1] for p in planes]) if planes else empty
            pn = np.concatenate([p[2] for p in planes]) if planes else empty
            pw = np.concatenate([p[3] for p in planes]) if planes else np.zeros(0)
            T_new = se3.exp(_gn_step(pp[0], pp[1], pm, pq, pn, pw)) @ T
        delta = se3.relative(T, T_new)
        T = T_new
        used.append(float(d))
        if (
            float(se3.rotation_angle(delta[:3, :3])) < _STOP_ROT_RAD
            and float(np.linalg.norm(delta[:3, 3])) < _STOP_TRANS_M
        ):
            break

    d_last = used[-1] if used else float(schedule[0])
    _, keep, idx = correspondences(T, d_last)
    src_c, tgt_c = src[keep], tgt[idx[keep]]
    r = se3.transform_points(T, src_c) - tgt_c
    rms = float(np.sqrt(np.mean((r**2).sum(axis=1)))) if len(r) else float("nan")
    return IcpResult(T, len(used), np.asarray(used, dtype=np.float64), src_c, tgt_c, rms)


def refine_keyframe_edge(
    src_eips: np.ndarray,
    tgt_eips: np.ndarray,
    T_i_j_init: np.ndarray,
    cfg: RegistrationConfig,
    src_ground: np.ndarray | None = None,
    tgt_ground: np.ndarray | None = None,
    *,
    i: int,
    j: int,
    min_correspondences: int = 30,
    metric: IcpMetric = "plane",
) -> Edge | None:
    """Refine the keyframe edge (i, j) by EIP ICP (section 3.4, eq. 7).

    Args:
        src_eips: (M, 3) float64 EIPs of keyframe j, metres, keyframe j's LiDAR frame.
        tgt_eips: (M', 3) float64 EIPs of keyframe i, keyframe i's LiDAR frame. EIPs beyond
            ``MAX_RANGE_M`` (1 km) are dropped first (M counts the rest).
        T_i_j_init: (4, 4) composed frame-to-frame estimate of keyframe j in keyframe i.
        cfg: the registration section.
        src_ground, tgt_ground: optional (G, 3) ground points of j and i (:func:`extract_ground`)
            for point-to-plane terms (section 4.3), used when ``cfg.use_ground_planes``.
        i, j: keyframe indices stored in the edge.
        min_correspondences: minimum EIP pairs for an update (and for a result).
        metric: "plane" (default, measured better on KITTI) or "point" (the paper's); see the
            module docstring.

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
    src = _drop_far(_check_cloud(src_eips, "refine_keyframe_edge: src_eips"), "src_eips")
    tgt = _drop_far(_check_cloud(tgt_eips, "refine_keyframe_edge: tgt_eips"), "tgt_eips")
    T0 = se3.check_se3(np.array(T_i_j_init, dtype=np.float64), "refine_keyframe_edge: T_i_j_init")
    if len(src) < min_correspondences or len(tgt) < min_correspondences:
        log.warning(
            "keyframe edge (%d, %d): too few EIPs to refine (%d, %d)", i, j, len(src), len(tgt)
        )
        return None
    res = icp_decaying(src, tgt, T0, cfg, src_ground, tgt_ground, min_correspondences, metric)
    if res.iterations == 0 or len(res.src_corr) < max(min_correspondences, 3):
        log.warning("keyframe edge (%d, %d): too few correspondences to refine", i, j)
        return None
    corr = se3.relative(T0, res.T)
    angle_deg = float(np.degrees(se3.rotation_angle(corr[:3, :3])))
    shift_m = float(np.linalg.norm(corr[:3, 3]))
    if angle_deg > cfg.max_correction_deg or shift_m > cfg.max_correction_m:
        log.warning(
            "keyframe edge (%d, %d): ICP correction %.2f deg / %.2f m exceeds %.1f deg / %.1f m; "
            "rejected",
            i,
            j,
            angle_deg,
            shift_m,
            cfg.max_correction_deg,
            cfg.max_correction_m,
        )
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
