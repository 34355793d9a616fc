"""The map of a run: scans fused with the final poses into a streamed voxel map, written as PLY.

:class:`VoxelMap` keeps one record per occupied voxel of edge ``voxel_m``: its integer key and
the sums of its points' offsets from the voxel corner and of their intensities, and the point
count (float64), so that the written point of a voxel is the centroid of every point that fell in
it. Points are never kept: each scan is reduced to its voxels at once (a sort + ``bincount``), the
reduced scans wait in a buffer of at most ``chunk_rows`` voxel rows, and the buffer is merged into
the sorted map in one pass (``searchsorted`` + ``insert``). Memory therefore grows with the
number of occupied voxels (48 bytes each, twice that for a moment while a chunk merges),
not with the number of points of the drive.

Keys pack the three voxel indices in 21 bits each (+-1,048,575 voxels: +-210 km at 0.2 m);
points farther out are dropped with one warning.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from caelo_graph.errors import ConfigError, OutputError
from caelo_graph.io.files import atomic_path

log = logging.getLogger(__name__)

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel indices in [-2^20, 2^20) -> (N,) int64 keys (sortable, unique per voxel)."""
    u = (ijk + _HALF).astype(np.int64)
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`: (N,) int64 -> (N, 3) int64."""
    out = np.empty((len(keys), 3), np.int64)
    out[:, 0] = (keys >> (2 * _BITS)) & _MASK
    out[:, 1] = (keys >> _BITS) & _MASK
    out[:, 2] = keys & _MASK
    return out - _HALF


def _reduce(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum the rows of ``values`` (N, C) float64 that share a key: ``(sorted unique keys (M,),
    sums (M, C))`` (a sort, then one ``bincount`` per column)."""
    if len(keys) == 0:
        return keys[:0], values[:0]
    uniq, inv = np.unique(keys, return_inverse=True)
    inv = inv.reshape(-1)
    sums = np.empty((len(uniq), values.shape[1]), np.float64)
    for c in range(values.shape[1]):
        sums[:, c] = np.bincount(inv, weights=values[:, c], minlength=len(uniq))
    return uniq, sums


class VoxelMap:
    """A streamed voxel map (see the module docstring).

    voxel_m: voxel edge, metres (> 0). chunk_rows: reduced voxel rows buffered before a merge.
    Each voxel holds its key (int64) and one float64 row: the sums of x, y, z offsets from the
    voxel corner, of the intensities, and the point count (48 bytes a voxel).
    """

    def __init__(self, voxel_m: float = 0.2, chunk_rows: int = 500_000) -> None:
        if not (np.isfinite(voxel_m) and voxel_m > 0):
            raise ConfigError(f"--map-voxel must be a finite number > 0, got {voxel_m}")
        self.voxel_m = float(voxel_m)
        self.chunk_rows = int(chunk_rows)
        self._keys = np.empty(0, np.int64)
        self._acc = np.empty((0, 5), np.float64)  # sum dx, dy, dz, sum intensity, count
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_rows = 0
        self.points_added = 0
        self.scans_added = 0
        self._warned = False

    def __len__(self) -> int:
        self.flush()
        return len(self._keys)

    @property
    def nbytes(self) -> int:
        """Bytes held by the map and its buffer now."""
        arrays = [self._keys, self._acc] + [a for t in self._pending for a in t]
        return int(sum(a.nbytes for a in arrays))

    def add(self, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
        """Add one scan's points, already in the map (world) frame.

        points: (N, 3) float64 metres; intensity: (N,) float32 or None (zeros). Non-finite points
        are skipped.
        """
        p = np.asarray(points, dtype=np.float64)
        inten = np.zeros(len(p), np.float32) if intensity is None else np.asarray(intensity, np.float32)
        with np.errstate(invalid="ignore", over="ignore"):
            ijk = np.floor(p / self.voxel_m)
            # fast path: a finite sum and a small largest index mean every point is fine
            fine = len(p) == 0 or (np.isfinite(ijk.sum()) and np.abs(ijk).max() < _HALF - 1)
            if not fine:
                finite = np.isfinite(p).all(axis=1)
                ok = finite & (np.abs(ijk) < _HALF - 1).all(axis=1)
        if not fine:
            if not self._warned and (finite & ~ok).any():
                log.warning("map: points beyond +-%.0f km of the origin are left out", _HALF * self.voxel_m / 1000)
                self._warned = True
            p, inten, ijk = p[ok], inten[ok], ijk[ok]
        values = np.empty((len(p), 5), np.float64)
        values[:, :3] = p - ijk * self.voxel_m
        values[:, 3] = inten
        values[:, 4] = 1.0
        reduced = _reduce(pack_keys(ijk.astype(np.int64)), values)
        self._pending.append(reduced)
        self._pending_rows += len(reduced[0])
        self.points_added += len(p)
        self.scans_added += 1
        if self._pending_rows >= self.chunk_rows:
            self.flush()

    def flush(self) -> None:
        """Merge the buffered scans into the map."""
        if not self._pending:
            return
        parts = self._pending
        self._pending, self._pending_rows = [], 0
        if len(parts) == 1:
            keys, acc = parts[0]
        else:
            keys, acc = _reduce(np.concatenate([t[0] for t in parts]), np.concatenate([t[1] for t in parts]))
        del parts
        if len(self._keys) == 0:
            self._keys, self._acc = keys, acc
            return
        idx = np.searchsorted(self._keys, keys)
        found = idx < len(self._keys)
        found[found] = self._keys[idx[found]] == keys[found]
        self._acc[idx[found]] += acc[found]  # keys are unique, so are these positions
        new = ~found
        if new.any():
            pos = idx[new]
            self._keys = np.insert(self._keys, pos, keys[new])
            self._acc = np.insert(self._acc, pos, acc[new], axis=0)

    def centroids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(xyz (M, 3) float64 world frame, intensity (M,) float32 mean, count (M,) uint32)``,
        one row per occupied voxel, in key order."""
        self.flush()
        n = np.maximum(self._acc[:, 4], 1.0)
        xyz = unpack_keys(self._keys) * self.voxel_m + self._acc[:, :3] / n[:, None]
        return xyz, (self._acc[:, 3] / n).astype(np.float32), self._acc[:, 4].astype(np.uint32)

    def write_ply(self, path: str | os.PathLike, chunk: int = 500_000) -> int:
        """Write the voxel centroids as a binary little-endian PLY (float x, y, z, intensity;
        uint count), atomically, ``chunk`` rows at a time. Returns the number of points."""
        self.flush()
        m = len(self._keys)
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment caelo-graph map: voxel centroids, "
            f"voxel {self.voxel_m:g} m\nelement vertex {m}\nproperty float x\nproperty float y\n"
            "property float z\nproperty float intensity\nproperty uint count\nend_header\n"
        )
        rec = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("count", "<u4")])
        try:
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    fh.write(header.encode("ascii"))
                    for a in range(0, m, chunk):
                        b = min(a + chunk, m)
                        acc = self._acc[a:b]
                        n = np.maximum(acc[:, 4], 1.0)
                        out = np.empty(b - a, rec)
                        xyz = unpack_keys(self._keys[a:b]) * self.voxel_m + acc[:, :3] / n[:, None]
                        out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
                        out["intensity"] = acc[:, 3] / n
                        out["count"] = acc[:, 4]
                        fh.write(out.tobytes())
                    fh.flush()
                    os.fsync(fh.fileno())
        except OSError as err:
            raise OutputError(f"{path}: cannot write the map ({err.strerror or err})") from None
        return m


def read_ply_points(path: str | os.PathLike) -> np.ndarray:
    """The x, y, z of a PLY written by :meth:`VoxelMap.write_ply`, (M, 3) float64 (for tests and tools)."""
    blob = Path(path).read_bytes()
    end = blob.index(b"end_header\n") + len(b"end_header\n")
    rec = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("count", "<u4")])
    arr = np.frombuffer(blob[end:], rec)
    return np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
