"""Voxel grids and ground points of the keyframe ICP (section 4.3), in numpy or the compiled kernels.

:func:`voxel_centroids` gives Open3D's ``voxel_down_sample`` points bit for bit without loading
Open3D (~0.6 s); :func:`voxel_downsample` is Open3D's own. Clouds are LiDAR-frame clouds: points
farther than :data:`~caelo_graph.frontend.projection.MAX_RANGE_M` (1 km) from their sensor are
dropped on entry, so one garbage point never stretches a voxel grid (Open3D's index overflows
beyond ~1e9 voxels), a k-d tree or the normal equations.
"""

from __future__ import annotations

import logging
from types import ModuleType
from typing import TYPE_CHECKING, Literal

import numpy as np

from caelo_graph.config import RegistrationConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.compiled import loaded
from caelo_graph.frontend.projection import MAX_RANGE_M, in_range

if TYPE_CHECKING:
    import open3d as o3d

log = logging.getLogger(__name__)


def check_cloud(a: np.ndarray | None, name: str) -> np.ndarray:
    """``a`` as an (M, 3) float64 array of finite points; GeometryError (naming ``name``) otherwise."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise GeometryError(f"{name}: expected shape (M, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return a


def drop_far(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` (M, 3) without its points beyond :data:`MAX_RANGE_M` (logged); ``a`` itself if none."""
    ok = in_range(a)
    if ok.all():
        return a
    log.debug("%s: dropping %d points beyond %g m", name, int((~ok).sum()), MAX_RANGE_M)
    return a[ok]


def open3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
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
    pts = check_cloud(points, "voxel_downsample: points")
    if len(pts) == 0:
        return pts.reshape(0, 3)
    v = _check_voxel_grid(*_bounds(pts), voxel_m, "voxel_downsample")
    return np.asarray(open3d_cloud(pts).voxel_down_sample(v).points, dtype=np.float64)


def voxel_centroids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) float64 -> (M, 3) float64 voxel-grid centroids in numpy: the points of
    :func:`voxel_downsample` (Open3D's ``voxel_down_sample``), bit for bit, sorted by voxel index.

    Open3D's grid and arithmetic: the grid starts half a voxel below the cloud's minimum, point p
    falls in voxel ``floor((p - (min - voxel_m / 2)) / voxel_m)``, and a voxel's point is the sum
    of its points (in input order, as ``np.bincount`` adds them) divided by their count. Only the
    order differs: Open3D returns its hash map's order, this the lexicographic (i, j, k) order, which
    depends on the points alone. Raises GeometryError as :func:`voxel_downsample` does.
    """
    pts = check_cloud(points, "voxel_centroids: points")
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
    kernels: ModuleType | Literal["loaded"] | None = "loaded",
) -> np.ndarray:
    """Ground points for the point-to-plane terms (section 4.3): (G, 3) float64, LiDAR frame.

    The points with ``z < z_max_m`` (``RegistrationConfig.ground_z_max_m``, default -1.2 m: the
    KITTI sensor is 1.73 m high) within
    :data:`~caelo_graph.frontend.projection.MAX_RANGE_M` (1 km) of the sensor, voxel-grid downsampled at
    ``voxel_m`` (``RegistrationConfig.ground_voxel_m``) by :func:`voxel_centroids` (Open3D's
    centroids, in numpy: the front end does not load Open3D). Points that are not finite or lie
    beyond that range are dropped (a corrupt scan may hold them): they are no ground, and one of
    them would stretch the voxel grid. A scan with no such point gives (0, 3).

    kernels: the compute path: the kernels package runs
    :func:`caelo_graph.kernels.ground.ground_points`, :func:`~caelo_graph.kernels.voxel_grid_keys`
    and :func:`~caelo_graph.kernels.centroids_by_key` (the same points bit for bit, ~2.5x faster),
    None numpy; ``"loaded"`` (default, for callers that hold no stage): the kernels once a stage
    has loaded them (:func:`~caelo_graph.frontend.compiled.loaded`), so that the first scan of a
    run does not pay numba's import.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeometryError(f"extract_ground: points: expected shape (M, 3), got {pts.shape}")
    if kernels == "loaded":
        kernels = loaded()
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
