"""Multi-resolution occupancy voxel patches around keypoints (CAE-LO section 3.3), kept sparse.

For a keypoint ``p`` (metres, LiDAR frame) and a voxel size ``s`` the keypoint's voxel is
``x_V = floor(p / s)`` per axis (x, y, z), and its patch covers the voxel indices
``[x_V - 8, x_V + 7]`` in each axis (``S_P = 16``); a cell is 1 when at least one scan point falls
in it. Patch axes are ``(D, H, W) = (x, y, z)``. :class:`SparsePatches` holds the occupied cells
only; :func:`voxel_patches` finds them by binary search in the scan's sorted voxel keys (numpy) or
in :mod:`caelo_graph.kernels.description` (compiled, the same cells).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from caelo_graph.errors import ConfigError, GeometryError

logger = logging.getLogger(__name__)

PatchLayout = Literal["centred", "wrapped"]


@dataclass(frozen=True)
class SparsePatches:
    """Binary occupancy patches stored as their occupied cells.

    patch: (M,) int64, index of the patch (keypoint) each occupied cell belongs to, ascending.
    slot: (M, 3) int64, (d, h, w) = (x, y, z) cell of the patch, each in [0, size).
    count: K, the number of patches (patches may be empty).
    size: S_P, the patch edge in cells (16).

    Within a patch the cells are in ascending flat order ``d * S^2 + h * S + w`` and unique.
    """

    patch: np.ndarray
    slot: np.ndarray
    count: int
    size: int = 16

    @property
    def flat(self) -> np.ndarray:
        """(M,) int64 flat cell index ``d * S^2 + h * S + w`` in [0, S^3)."""
        s = self.size
        return (self.slot[:, 0] * s + self.slot[:, 1]) * s + self.slot[:, 2]

    def occupancy(self) -> np.ndarray:
        """(K,) int64, the number of occupied cells of each patch."""
        return np.bincount(self.patch, minlength=self.count).astype(np.int64)

    def to_dense(self, dtype: type | np.dtype = bool) -> np.ndarray:
        """(K, S, S, S) dense occupancy, axes (x, y, z); ``dtype`` bool (default) or float32."""
        s = self.size
        out = np.zeros((self.count, s**3), dtype=dtype)
        out[self.patch, self.flat] = 1
        return out.reshape(self.count, s, s, s)

    def select(self, index: np.ndarray) -> SparsePatches:
        """The patches ``index`` (a (K',) int array; repeats allowed) as a new set, in that order."""
        index = np.asarray(index, dtype=np.int64)
        # ``patch`` is ascending: patch k's cells are the run starts[k] .. starts[k + 1]; gather
        # the runs in the new order (no sort).
        starts = np.searchsorted(self.patch, np.arange(self.count + 1))
        n = starts[index + 1] - starts[index]
        total = int(n.sum())
        run_start = np.cumsum(n) - n
        cells = np.arange(total, dtype=np.int64) + np.repeat(starts[index] - run_start, n)
        patch = np.repeat(np.arange(len(index), dtype=np.int64), n)
        return SparsePatches(patch, self.slot[cells], len(index), self.size)

    @staticmethod
    def concatenate(parts: Sequence[SparsePatches]) -> SparsePatches:
        """Stack patch sets (same size) one after the other; patch indices are offset."""
        if not parts:
            return SparsePatches(np.zeros(0, np.int64), np.zeros((0, 3), np.int64), 0)
        size = parts[0].size
        if any(p.size != size for p in parts):
            raise ConfigError("cannot concatenate patches of different sizes")
        offsets = np.cumsum([0] + [p.count for p in parts])
        patch = np.concatenate([p.patch + o for p, o in zip(parts, offsets[:-1])])
        slot = np.concatenate([p.slot for p in parts]).reshape(-1, 3)
        return SparsePatches(patch.astype(np.int64), slot.astype(np.int64), int(offsets[-1]), size)


def as_xyz(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` as an (N, 3) float64 array; GeometryError (naming ``name``) otherwise."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise GeometryError(f"{name} must be an (N, 3) array, got shape {a.shape}")
    return a


def _voxel_keys(points: np.ndarray, voxel_size: float, lo: np.ndarray, span: np.ndarray) -> np.ndarray:
    """Sorted unique keys ``(qx * span_y + qy) * span_z + qz`` of the occupied voxels
    ``q = floor(p / s) - lo`` inside the box ``[0, span)`` (int64; one pass per axis, no (N, 3)
    boolean temporaries; the scan order makes the sort nearly free).

    Points outside the box are dropped, those whose voxel index does not fit in int64 included
    (``|p / s| >= 2^62``, e.g. 1e17 m at 0.02 m, or ``p / s`` overflowing to inf): they are
    clipped to just outside the box before the cast, so no index wraps around into it.
    """
    with np.errstate(over="ignore"):  # p / s of a point near float64's max is inf: clipped below
        vq = np.floor(points / voxel_size)
    if len(vq) and max(-vq.min(), vq.max()) >= 2.0**62:
        # Clip before the cast (slow with per-axis bounds, so only when needed).
        np.clip(vq, lo - 1, lo + span, out=vq)
    q = vq.astype(np.int64)
    q -= lo
    u = q.view(np.uint64)  # negative offsets wrap to huge values: one compare per axis
    ok = u[:, 0] < np.uint64(span[0])
    ok &= u[:, 1] < np.uint64(span[1])
    ok &= u[:, 2] < np.uint64(span[2])
    q = q[ok]
    keys = q[:, 0] * span[1]
    keys += q[:, 1]
    keys *= span[2]
    keys += q[:, 2]
    keys.sort()
    if len(keys):
        keys = keys[np.r_[True, keys[1:] != keys[:-1]]]
    return keys


def _check_patch_args(
    centers: np.ndarray, voxel_size: float, patch_size: int, layout: str, max_voxels: int | None
) -> None:
    """ConfigError / GeometryError for the arguments :func:`voxel_patches` cannot take."""
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ConfigError(f"voxel_size must be a positive number of metres, got {voxel_size}")
    if int(patch_size) != patch_size or patch_size < 1:
        raise ConfigError(f"patch_size must be a positive integer, got {patch_size}")
    if layout not in ("centred", "wrapped"):
        raise ConfigError(f"layout must be 'centred' or 'wrapped', got {layout!r}")
    if max_voxels is not None and (int(max_voxels) != max_voxels or max_voxels < 1):
        raise ConfigError(f"max_voxels must be a positive integer or None, got {max_voxels}")
    if not np.isfinite(centers).all():
        raise GeometryError("centers contain NaN or inf")


def _window_cells(
    keys: np.ndarray, qc: np.ndarray, span: np.ndarray, S: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """The occupied cells of the ``S``^3 windows around the (K, 3) keypoint voxels ``qc`` (box
    coordinates), from the sorted occupied ``keys`` of :func:`_voxel_keys`: (patch (M,) ascending,
    offset (M, 3) in ``[-S/2, S/2 - 1]``), or None where no window holds a cell. Binary search
    in the keys, no loop over keypoints."""
    half = S // 2
    K = len(qc)
    if len(keys) == 0:
        return None
    # Slabs: for keypoint k and x offset dx, the voxels (cx+dx, cy-half .. cy+S-half-1, any z) are a
    # contiguous run of keys; the z range is filtered afterwards (columns hold few voxels).
    offs = np.arange(-half, S - half, dtype=np.int64)
    row = (qc[:, 0, None] + offs[None, :]) * span[1]  # (K, S)
    first = np.searchsorted(keys, ((row + qc[:, 1, None] - half) * span[2]).ravel(), side="left")
    last = np.searchsorted(
        keys,
        ((row + qc[:, 1, None] + (S - half - 1)) * span[2] + (span[2] - 1)).ravel(),
        side="right",
    )
    n = last - first  # (K*S,)
    total = int(n.sum())
    if total == 0:
        return None
    run_start = np.cumsum(n) - n
    idx = np.arange(total, dtype=np.int64) + np.repeat(first - run_start, n)
    slab = np.repeat(np.arange(K * S, dtype=np.int64), n)  # (T,) slab (keypoint, x offset)
    # Within a slab the key minus the window's first key is (y slot) * span_z + z: one division.
    origin = ((row + qc[:, 1, None] - half) * span[2]).ravel()  # (K*S,) first key of each slab
    rel = keys[idx] - origin[slab]
    ys, vz = np.divmod(rel, span[2])
    zoff = vz - np.repeat(qc[:, 2], S)[slab]
    keep = (zoff >= -half) & (zoff <= S - half - 1)
    slab, ys, zoff = slab[keep], ys[keep], zoff[keep]
    M = len(slab)
    if M == 0:
        return None
    patch = slab // S
    off = np.stack([slab - patch * S - half, ys - half, zoff], axis=1)  # (M, 3) in [-half, S-half-1]
    return patch, off


def _nearest_cells(
    patch: np.ndarray, off: np.ndarray, flat: np.ndarray, vc: np.ndarray, centers: np.ndarray,
    voxel_size: float, max_voxels: int,
) -> np.ndarray:
    """Indices (ascending) of the ``max_voxels`` cells of each patch nearest to its keypoint
    (Euclidean distance to the voxel centre, ties by flat slot)."""
    K, M = len(centers), len(patch)
    centre_m = (off + vc[patch] + 0.5) * voxel_size  # voxel centres, metres
    d2 = ((centre_m - centers[patch]) ** 2).sum(axis=1)
    order = np.lexsort((flat, d2, patch))
    starts = np.searchsorted(patch, np.arange(K))  # patch is ascending
    rank = np.arange(M) - starts[patch[order]]
    return np.sort(order[rank < max_voxels])


def voxel_patches(
    points: np.ndarray,
    centers: np.ndarray,
    voxel_size: float,
    patch_size: int = 16,
    layout: PatchLayout = "centred",
    max_voxels: int | None = None,
    *,
    kernels: ModuleType | None = None,
) -> SparsePatches:
    """Binary occupancy voxel patches around ``centers`` (section 3.3).

    points: (N, 3) float, metres, LiDAR frame (non-finite rows are dropped with a warning; points
        outside every patch, however far, are dropped: see :func:`_voxel_keys`).
    centers: (K, 3) float, keypoints, metres, same frame.
    voxel_size: s, metres. Voxel of a point ``p``: ``floor(p / s)`` per axis.
    patch_size: S_P; the patch of a centre in voxel ``c`` covers voxels ``c + o`` for offsets
        ``o`` in ``[-S_P/2, S_P/2 - 1]`` per axis (``[-8, 7]`` for 16).
    layout: ``"centred"``: offset ``o`` -> slot ``o + S_P/2`` (the keypoint's voxel is slot 8);
        ``"wrapped"``: offset ``o`` -> slot ``o mod S_P`` (numpy-style negative index, the
        authors' code: the keypoint's voxel is slot 0). Use ``"wrapped"`` only to run their weights.
    max_voxels: keep only this many occupied voxels per patch, the nearest to the keypoint
        (Euclidean distance from the keypoint to the voxel centre, ties by flat slot); the authors
        keep 496. ``None`` keeps all.

    Returns :class:`SparsePatches` with ``count = K``. Vectorised: the scan is voxelised once
    (unique voxel keys), then every keypoint's ``S_P^2`` columns of ``S_P`` voxels along z are
    found by binary search in the sorted keys; there is no loop over keypoints.

    kernels: the compute path: for the centred layout without ``max_voxels`` the kernels package
    runs :func:`caelo_graph.kernels.voxel_keys` and :func:`~caelo_graph.kernels.window_cells`
    (the same patches, GIL-free); None (or another layout) the numpy path.
    """
    points = as_xyz(points, "points")
    centers = as_xyz(centers, "centers")
    _check_patch_args(centers, voxel_size, patch_size, layout, max_voxels)
    S = int(patch_size)
    half = S // 2
    K = len(centers)
    empty = SparsePatches(np.zeros(0, np.int64), np.zeros((0, 3), np.int64), K, S)
    if K == 0:
        return empty
    if not np.isfinite(points).all():  # (one flat pass; the per-row test only when needed)
        finite = np.isfinite(points).all(axis=1)
        logger.warning("voxel_patches: dropping %d non-finite points", int((~finite).sum()))
        points = points[finite]

    vc = np.floor(centers / voxel_size).astype(np.int64)  # (K, 3) keypoint voxels
    lo = vc.min(axis=0) - half  # bounding box of all windows, voxel units
    hi = vc.max(axis=0) + (S - half - 1)
    span = hi - lo + 1
    if int(span[0]) * int(span[1]) * int(span[2]) >= 2**62:
        raise GeometryError("centers spread too far apart for one voxel key space")
    if kernels is not None and layout == "centred" and max_voxels is None:
        keys = kernels.voxel_keys(np.ascontiguousarray(points), float(voxel_size), lo, span)
        patch, slot = kernels.window_cells(keys, np.ascontiguousarray(vc - lo), span, S)
        return SparsePatches(patch, slot, K, S)
    keys = _voxel_keys(points, voxel_size, lo, span)  # sorted occupied voxels in the box
    cells = _window_cells(keys, vc - lo, span, S)
    if cells is None:
        return empty
    patch, off = cells
    slot = off + half if layout == "centred" else np.mod(off, S)
    flat = (slot[:, 0] * S + slot[:, 1]) * S + slot[:, 2]
    if layout == "wrapped":
        order = np.argsort(patch * S**3 + flat, kind="stable")
        patch, slot, flat, off = patch[order], slot[order], flat[order], off[order]
    if max_voxels is not None:
        keep = _nearest_cells(patch, off, flat, vc, centers, voxel_size, max_voxels)
        patch, slot = patch[keep], slot[keep]
    return SparsePatches(patch, slot.astype(np.int64), K, S)


def unique_patches(patches: SparsePatches) -> tuple[SparsePatches, np.ndarray]:
    """Distinct occupancy patterns: (unique patches U, (K,) int64 inverse: patch k = unique[inverse[k]]).

    Exact (compares packed bitmaps, no hashing). Unique patches are in first-occurrence order.
    """
    K, s3 = patches.count, patches.size**3
    nbytes = (s3 + 7) // 8
    flat = patches.flat
    # Packed bitmap straight from the occupied cells: distinct bits of a byte, so the sum is an OR.
    packed = np.bincount(
        patches.patch * nbytes + (flat >> 3),
        weights=np.left_shift(1, flat & 7),
        minlength=K * nbytes,
    ).astype(np.uint8).reshape(K, nbytes)
    rows = packed.view(np.dtype((np.void, packed.shape[1]))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    # Re-number in first-occurrence order (deterministic and independent of byte order).
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return patches.select(first[order]), rank[inverse.ravel()].astype(np.int64)
