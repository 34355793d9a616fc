"""The training inputs of both CAEs, computed once before the loop.

- 2D CAE: every scan's spherical-ring crop (eq. 1-2), (3, 64, 1792) float32 in LiDAR-frame metres,
  and its valid-pixel mask (:func:`ring_crops`).
- 3D CAE: binary 16^3 occupancy patches around the interest points the trained 2D CAE detects
  (section 3.3), at every voxel size, kept sparse (:class:`PatchSet`) and densified per batch
  (:func:`training_patches`: :func:`scan_keypoints`, :func:`pick_centers`, :func:`scan_patches`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from caelo_graph.config import DescriptionConfig, DetectionConfig, ProjectionConfig
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.types import Scan

logger = logging.getLogger(__name__)

PROJECTION = ProjectionConfig()
DETECTION = DetectionConfig()
DESCRIPTION = DescriptionConfig()


def ring_crops(
    scans: Sequence[Scan], cfg: ProjectionConfig = PROJECTION
) -> tuple[np.ndarray, np.ndarray]:
    """The 2D CAE's training inputs: every scan's spherical ring crop (eq. 1-2, section 4.1.1).

    Returns crops (N, 3, 64, 1792) float32 (x, y, z, LiDAR frame metres, zero where empty) and
    masks (N, 64, 1792) bool (valid pixels). Raises DatasetError for an empty scan list.
    """
    from caelo_graph.frontend.compiled import select
    from caelo_graph.frontend.projection import cae_input, crop_mask, project_scan

    kernels = select().kernels()
    n = len(scans)
    if n == 0:
        raise DatasetError("training set is empty: no scans given")
    crops = np.empty((n, 3, cfg.crop_rows, cfg.crop_cols), dtype=np.float32)
    masks = np.empty((n, cfg.crop_rows, cfg.crop_cols), dtype=bool)
    for i in range(n):
        ring = project_scan(scans[i].points, cfg, kernels=kernels)
        crops[i] = cae_input(ring, cfg)
        masks[i] = crop_mask(ring, cfg)
    return crops, masks


@dataclass(frozen=True)
class PatchSet:
    """Binary 16^3 occupancy patches stored as occupied cells, compressed by patch (CSR).

    flat: (M,) int64 flat cell ``d * 256 + h * 16 + w`` of every occupied cell, grouped by patch.
    offsets: (K + 1,) int64, patch k's cells are ``flat[offsets[k]:offsets[k + 1]]``.
    scale: (K,) int64, index into the voxel sizes of each patch; size: S_P (16).
    """

    flat: np.ndarray
    offsets: np.ndarray
    scale: np.ndarray
    size: int = 16

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def occupied_fraction(self) -> float:
        return float(len(self.flat)) / max(1, len(self) * self.size**3)

    def dense(self, index: np.ndarray) -> np.ndarray:
        """Patches ``index`` ((B,) int) -> (B, 1, S, S, S) float32 occupancy, axes (x, y, z)."""
        index = np.asarray(index, dtype=np.int64)
        start, stop = self.offsets[index], self.offsets[index + 1]
        n = stop - start
        rows = np.repeat(np.arange(len(index)), n)
        cells = np.arange(int(n.sum())) + np.repeat(start - (np.cumsum(n) - n), n)
        out = np.zeros((len(index), self.size**3), dtype=np.float32)
        out[rows, self.flat[cells]] = 1.0
        s = self.size
        return out.reshape(len(index), 1, s, s, s)

    def cells(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Patches ``index`` ((B,) int) as (their occupied flat cells (M,), (B,) where each
        patch's cells start): the input of ``DistilledEncoder3D.encode_cells``."""
        index = np.asarray(index, dtype=np.int64)
        start, stop = self.offsets[index], self.offsets[index + 1]
        n = stop - start
        cells = np.arange(int(n.sum())) + np.repeat(start - (np.cumsum(n) - n), n)
        return self.flat[cells], (np.cumsum(n) - n).astype(np.int64)

    def transformed(self, ops: np.ndarray) -> PatchSet:
        """Each patch k with its axes moved by ``ops[k]`` (bits: 1 flips x, 2 flips y, 4 flips z,
        8 swaps x and y; 16 ops), its cells again in ascending order: the same shapes seen from
        another side, upside down (a ceiling for a floor) or mirrored."""
        s, k = self.size, np.repeat(np.asarray(ops, dtype=np.int64), np.diff(self.offsets))
        x, y, z = self.flat // (s * s), (self.flat // s) % s, self.flat % s
        x, y, z = np.where(k & 1, s - 1 - x, x), np.where(k & 2, s - 1 - y, y), np.where(k & 4, s - 1 - z, z)
        x, y = np.where(k & 8, y, x), np.where(k & 8, x, y)
        flat = (x * s + y) * s + z
        patch = np.repeat(np.arange(len(self)), np.diff(self.offsets))
        return PatchSet(flat[np.lexsort((flat, patch))], self.offsets.copy(), self.scale.copy(), s)

    @staticmethod
    def concatenate(sets: Sequence[PatchSet]) -> PatchSet:
        """The patches of ``sets`` one after another (one patch size)."""
        offsets = [np.zeros(1, np.int64)]
        for p in sets:
            offsets.append(p.offsets[1:] + offsets[-1][-1])
        return PatchSet(np.concatenate([p.flat for p in sets]), np.concatenate(offsets),
                        np.concatenate([p.scale for p in sets]), sets[0].size)

    def sparse(self) -> Any:
        """All patches as one ``description.SparsePatches`` (what the encoders take)."""
        from caelo_graph.frontend.patches import SparsePatches

        s = self.size
        patch = np.repeat(np.arange(len(self), dtype=np.int64), np.diff(self.offsets))
        slot = np.stack([self.flat // (s * s), (self.flat // s) % s, self.flat % s], axis=1).astype(np.int64)
        return SparsePatches(patch, slot, len(self), s)

    @staticmethod
    def from_sparse(parts: Sequence[Any], scales: Sequence[int]) -> PatchSet:
        """From ``description.SparsePatches`` sets (one per scan and scale) and their scale indices."""
        flats, counts, scale = [], [], []
        size = 16
        for p, s in zip(parts, scales):
            size = p.size
            flats.append(np.asarray(p.flat, dtype=np.int64))  # grouped by patch (ascending)
            counts.append(np.bincount(p.patch, minlength=p.count))
            scale.append(np.full(p.count, s, dtype=np.int64))
        if not flats:
            return PatchSet(np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64), size)
        cnt = np.concatenate(counts)
        offsets = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        return PatchSet(np.concatenate(flats), offsets, np.concatenate(scale), size)

    @staticmethod
    def from_rows(cells: Sequence[np.ndarray], scale: np.ndarray, size: int = 16) -> PatchSet:
        """From one array of occupied flat cells per patch (in patch order) and their scale indices."""
        arrays = [np.asarray(c, dtype=np.int64) for c in cells]
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in arrays])]).astype(np.int64)
        flat = np.concatenate(arrays) if arrays else np.zeros(0, np.int64)
        return PatchSet(flat, offsets, np.asarray(scale, dtype=np.int64), size)


def training_patches(
    scans: Sequence[Scan],
    cae2d: CAE2D,
    patches_per_scan: int = 64,
    seed: int = 0,
    device: str = "cpu",
    detection: DetectionConfig = DETECTION,
    description: DescriptionConfig = DESCRIPTION,
    projection: ProjectionConfig = PROJECTION,
) -> PatchSet:
    """The 3D CAE's training patches (section 3.3): interest points of every scan, detected with the
    trained 2D CAE (eq. 3-5), a random subset of at most ``patches_per_scan`` of them per scan
    (``np.random.default_rng(seed)``), and a centred binary occupancy patch around each at every voxel
    size (0.02, 0.16, 0.64 m) -> ``len(scans) * min(K, patches_per_scan) * 3`` patches.

    The three steps are :func:`scan_keypoints`, :func:`pick_centers` and :func:`scan_patches`
    (``train --ray`` runs the first and the last as Ray Data stages, with the same result).
    """
    if len(scans) == 0:
        raise DatasetError("training set is empty: no scans given")
    if patches_per_scan < 1:
        raise ConfigError(f"patches_per_scan must be >= 1, got {patches_per_scan}")
    keypoints = scan_keypoints(scans, cae2d, device, detection, projection)
    centers = pick_centers(keypoints, patches_per_scan, seed)
    voxel_sizes, patch_size = description.voxel_sizes_m, description.patch_size
    parts, scales = [], []
    for i, c in enumerate(centers):
        if len(c):
            for si, part in enumerate(scan_patches(scans[i].points, c, voxel_sizes, patch_size)):
                parts.append(part)
                scales.append(si)
    n_kp = sum(len(c) for c in centers)
    if n_kp == 0:
        raise DatasetError(f"no training patches: the 2D CAE found no interest points in {len(scans)} scans")
    ps = PatchSet.from_sparse(parts, scales)
    logger.info(
        "training_patches: %d patches (%d keypoints x %d scales), %.2f %% occupied",
        len(ps), n_kp, len(voxel_sizes), 100 * ps.occupied_fraction,
    )
    return ps


def scan_keypoints(
    scans: Sequence[Scan],
    cae2d: CAE2D,
    device: str = "cpu",
    detection: DetectionConfig = DETECTION,
    projection: ProjectionConfig = PROJECTION,
    batch_size: int = 4,
) -> list[np.ndarray]:
    """Every scan's interest points (eq. 3-5) as (K, 3) xyz (``Keypoints.xyz``), K <= 1024, in scan order.
    A scan's points do not depend on the scans it is batched with."""
    from caelo_graph.frontend.detection import Detector
    from caelo_graph.frontend.projection import project_scan

    det = Detector(cae2d, detection, projection, device=device, batch_size=batch_size)
    out: list[np.ndarray] = []
    for s0 in range(0, len(scans), batch_size):
        chunk = [scans[i] for i in range(s0, min(len(scans), s0 + batch_size))]
        rings = [project_scan(s.points, projection, kernels=det.path.kernels()) for s in chunk]
        out.extend(kps.xyz for kps, _ in det.detect_rings(rings, [s.points for s in chunk]))
    return out


def pick_centers(keypoints: Sequence[np.ndarray], patches_per_scan: int, seed: int) -> list[np.ndarray]:
    """A sorted random subset of at most ``patches_per_scan`` of each scan's keypoints, drawn in scan
    order from one ``np.random.default_rng(seed)`` (a scan without keypoints draws nothing)."""
    rng = np.random.default_rng(seed)
    out = []
    for xyz in keypoints:
        k = len(xyz)
        if k == 0:
            out.append(np.zeros((0, 3)))
            continue
        out.append(xyz[np.sort(rng.choice(k, size=min(k, patches_per_scan), replace=False))])
    return out


def scan_patches(points: np.ndarray, centers: np.ndarray, voxel_sizes: Sequence[float] = DESCRIPTION.voxel_sizes_m,
                 patch_size: int = DESCRIPTION.patch_size) -> list[Any]:
    """One ``description.SparsePatches`` per voxel size: a centred occupancy patch around each centre."""
    from caelo_graph.frontend.compiled import select
    from caelo_graph.frontend.description import voxel_patches

    kernels = select().kernels()
    return [voxel_patches(points, centers, vs, patch_size, layout="centred", kernels=kernels) for vs in voxel_sizes]
