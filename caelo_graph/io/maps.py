"""The map of a run: scans fused with the final poses into a streamed voxel map, written as PLY.

:class:`VoxelMap` keeps one record per occupied voxel of edge ``voxel_m``: its integer key and
the sums of its points' offsets from the voxel corner and of their intensities, and the point
count (float64), so that the written point of a voxel is the centroid of every point that fell in
it. Points are never kept: each scan is reduced to its voxels at once, the reduced scans make up a
chunk of at most ``chunk_rows`` voxel rows, and the chunk is then merged into the map. Memory
therefore grows with the number of occupied voxels, not with the number of points of the drive.

Two paths, the same bits (``tests/test_kernels.py`` and ``tests/test_outputs.py`` compare them on
real scans, down to the PLY bytes):

- numpy (``use_numba=False``, ``CAELO_GRAPH_NUMBA=0`` or no numba): a scan is reduced
  by a sort + ``bincount`` (:func:`_reduce`), the chunk waits in a buffer and is merged into the
  sorted map in one pass (``searchsorted`` + ``insert``): 48 bytes a voxel, twice that for a
  moment while a chunk merges; but every merge copies the whole map, so a long drive slows down
  (2,000 real scans, 11.7 M voxels: ~150 ms a scan by the end).
- compiled (:mod:`caelo_graph.kernels`, the default where numba is available): a scan is reduced
  in one pass through a hash table (:func:`~caelo_graph.kernels.scan_voxels`: range filter,
  transform, voxel keys and sums), then merged into a hash table of the map's voxels, which are
  kept in the order they were first seen (:func:`~caelo_graph.kernels.merge_scan_voxels`), each
  with its sum over the open chunk, folded into the map when the chunk is full
  (:func:`~caelo_graph.kernels.fold_chunk`): the sums are added in the numpy path's order. The
  voxels are sorted by key once, when the map is read. ~4-6 ms a scan however long the drive;
  ~70 bytes a voxel (rows grown by a quarter, the table at most half full, the chunk's sums).

Keys pack the three voxel indices in 21 bits each (+-1,048,575 voxels: +-210 km at 0.2 m);
points farther out are dropped with one warning.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.errors import ConfigError, GeometryError, OutputError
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


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``points`` moved by the (4, 4) ``pose``: ``((R0 x + R1 y) + R2 z) + t`` per
    axis, each product rounded then summed in that order (as :func:`caelo_graph.kernels.scan_voxels`
    does, so both map paths see the same bits; a BLAS ``@`` may fuse multiply-adds)."""
    p = np.asarray(points, dtype=np.float64)
    R, t = pose[:3, :3], pose[:3, 3]
    x, y, z = np.ascontiguousarray(p.T)  # contiguous columns: the products and sums vectorise
    out = np.empty((len(p), 3), np.float64)
    for r in range(3):
        w = x * R[r, 0]
        w += y * R[r, 1]
        w += z * R[r, 2]
        w += t[r]
        out[:, r] = w
    return out


def _scan_arrays(points: np.ndarray, intensity: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``points`` as (N, 3) float64 and ``intensity`` as (N,) float32 (zeros for None), C-contiguous
    (the kernels read them unchecked); GeometryError for other shapes."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"map: points must have shape (N, 3), got {p.shape}")
    if intensity is None:
        return p, np.zeros(len(p), np.float32)
    inten = np.ascontiguousarray(intensity, dtype=np.float32)
    if inten.shape != (len(p),):
        raise GeometryError(f"map: {len(p)} points but intensity of shape {inten.shape}")
    return p, inten


def _pow2(n: int) -> int:
    """The smallest power of two >= max(n, 16)."""
    return 1 << max(4, int(n - 1).bit_length())


def _grown(a: np.ndarray, rows: int, used: int) -> np.ndarray:
    """A copy of ``a`` with room for ``rows`` rows (first axis), its first ``used`` rows kept."""
    out = np.empty((rows,) + a.shape[1:], a.dtype)
    out[:used] = a[:used]
    return out


@dataclass(frozen=True)
class ReducedScan:
    """One scan reduced to its voxels by :meth:`VoxelMap.reduce_scan`, for :meth:`VoxelMap.add_reduced`.

    keys: (M,) int64 (:func:`pack_keys`: sorted on the numpy path, in order of first occurrence on
    the compiled one); sums: (M, 5) float64 (offsets x, y, z, intensity, count); kept: the points
    fused; far: the finite points left out as beyond the keys' reach (the warning).
    """

    keys: np.ndarray
    sums: np.ndarray
    kept: int
    far: int


class VoxelMap:
    """A streamed voxel map (see the module docstring).

    voxel_m: voxel edge, metres (> 0). chunk_rows: reduced voxel rows (summed over the scans, a
    voxel counted once per scan) gathered before a merge. use_numba: the map's compute path, chosen
    here once (:func:`caelo_graph.frontend.compiled.select`): None: the compiled path where numba
    runs; False: numpy; True: compiled (ConfigError without numba). Each voxel holds its key (int64) and one float64 row: the sums of x, y, z offsets from
    the voxel corner, of the intensities, and the point count.

    :meth:`reduce_scan` may run in several threads at once; adding (:meth:`add_reduced`,
    :meth:`add`, :meth:`add_scan`) and reading the map, in one thread at a time.
    """

    def __init__(self, voxel_m: float = 0.2, chunk_rows: int = 500_000, use_numba: bool | None = None) -> None:
        if not (np.isfinite(voxel_m) and voxel_m > 0):
            raise ConfigError(f"--map-voxel must be a finite number > 0, got {voxel_m}")
        self.voxel_m = float(voxel_m)
        self.chunk_rows = int(chunk_rows)
        self.points_added = 0
        self.scans_added = 0
        self._warned = False
        self._pending_rows = 0
        # numpy path: the sorted map and the buffered scans
        self._keys = np.empty(0, np.int64)
        self._acc = np.empty((0, 5), np.float64)  # sum dx, dy, dz, sum intensity, count
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        # compiled path: rows in first-seen order, their hash table, the open chunk
        from caelo_graph.frontend.compiled import select

        self._k: Any = select(use_numba).kernels()  # (False: numba is not even imported)
        if self._k is not None:
            self._n = 0  # rows
            self._row_keys = np.empty(0, np.int64)
            self._row_acc = np.empty((0, 5), np.float64)
            self._row_chunk = np.empty(0, np.int32)  # the row's chunk row, -1 if none
            self._table = np.full(16, -1, np.int32)
            self._chunk_acc = np.empty((0, 5), np.float64)
            self._chunk_row = np.empty(0, np.int32)
            self._nc = 0  # chunk rows
            self._row0 = 0  # rows from here on were made in the open chunk
            self._chunk_scans = 0
            self._order: np.ndarray | None = None  # rows by key, once asked

    @property
    def compiled(self) -> bool:
        """Whether the compiled kernels run this map."""
        return self._k is not None

    def __len__(self) -> int:
        self.flush()
        return self._n if self.compiled else len(self._keys)

    @property
    def nbytes(self) -> int:
        """Bytes held by the map and its buffer now."""
        if self.compiled:
            arrays = [self._row_keys, self._row_acc, self._row_chunk, self._table, self._chunk_acc, self._chunk_row]
            if self._order is not None:
                arrays.append(self._order)
        else:
            arrays = [self._keys, self._acc] + [a for t in self._pending for a in t]
        return int(sum(a.nbytes for a in arrays))

    def add(self, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
        """Add one scan's points, already in the map (world) frame.

        points: (N, 3) float64 metres; intensity: (N,) float32 or None (zeros). Non-finite points
        are skipped.
        """
        p, inten = _scan_arrays(points, intensity)
        if self.compiled:
            # the identity moves no finite point (x * 1 + y * 0 + z * 0 + 0 == x; a -0.0 gives the
            # same voxel and offset), and an infinite range lets every non-NaN point in
            self.add_reduced(self._reduce_compiled(p, inten, np.eye(4), np.inf))
        else:
            self.add_reduced(self._reduce_numpy(p, inten))

    def add_scan(self, points: np.ndarray, intensity: np.ndarray, pose: np.ndarray, max_range_m: float) -> None:
        """Add one scan in its sensor frame: :meth:`reduce_scan`, then :meth:`add_reduced`."""
        self.add_reduced(self.reduce_scan(points, intensity, pose, max_range_m))

    def reduce_scan(self, points: np.ndarray, intensity: np.ndarray, pose: np.ndarray,
                    max_range_m: float) -> ReducedScan:
        """One scan in its sensor frame reduced to its voxels, for :meth:`add_reduced`: the points
        within ``max_range_m`` of the sensor (``projection.in_range``), moved by ``pose`` (4, 4,
        T_map_sensor) into the map frame (:func:`transform`), the rest as :meth:`add`.

        points: (N, 3) float64; intensity: (N,) float32. Reads nothing the map changes, so several
        threads may reduce scans while one adds them (``outputs.build_map``).
        """
        p, inten = _scan_arrays(points, intensity)
        pose = np.asarray(pose, np.float64)
        if self.compiled:
            return self._reduce_compiled(p, inten, pose, float(max_range_m) ** 2)
        from caelo_graph.frontend.projection import in_range

        keep = in_range(p, max_range_m) if len(p) else np.zeros(0, bool)
        return self._reduce_numpy(transform(p[keep], pose), inten[keep])

    def _reduce_numpy(self, p: np.ndarray, inten: np.ndarray) -> ReducedScan:
        """The numpy path of :meth:`reduce_scan` for points in the map frame: voxels, the checks
        (non-finite points skipped, far ones counted), then :func:`_reduce` (sorted keys)."""
        with np.errstate(invalid="ignore", over="ignore"):
            ijk = np.floor(p / self.voxel_m)
            # fast path: a finite sum and a small largest index mean every point is fine
            fine = len(p) == 0 or (np.isfinite(ijk.sum()) and np.abs(ijk).max() < _HALF - 1)
            if not fine:
                finite = np.isfinite(p).all(axis=1)
                ok = finite & (np.abs(ijk) < _HALF - 1).all(axis=1)
        far = 0
        if not fine:
            far = int((finite & ~ok).sum())
            p, inten, ijk = p[ok], inten[ok], ijk[ok]
        values = np.empty((len(p), 5), np.float64)
        values[:, :3] = p - ijk * self.voxel_m
        values[:, 3] = inten
        values[:, 4] = 1.0
        keys, sums = _reduce(pack_keys(ijk.astype(np.int64)), values)
        return ReducedScan(keys, sums, len(p), far)

    def _reduce_compiled(self, p: np.ndarray, inten: np.ndarray, pose: np.ndarray, r2_max: float) -> ReducedScan:
        """The compiled path of :meth:`reduce_scan` (:func:`caelo_graph.kernels.scan_voxels`),
        its workspace allocated here (so that threads do not share one)."""
        n = len(p)
        table, keys, sums = np.empty(_pow2(2 * n), np.int32), np.empty(n, np.int64), np.empty((n, 5), np.float64)
        m, kept, far = self._k.scan_voxels(p, inten, np.ascontiguousarray(pose[:3, :3]),
                                           np.ascontiguousarray(pose[:3, 3]), r2_max, self.voxel_m,
                                           float(_HALF - 1), table, keys, sums)
        return ReducedScan(keys[:m], sums[:m], int(kept), int(far))

    def add_reduced(self, scan: ReducedScan) -> None:
        """Add a scan reduced by this map's :meth:`reduce_scan` (one thread at a time, in scan
        order: the sums are added in that order); merges the chunk when it is full."""
        if scan.far and not self._warned:
            log.warning("map: points beyond +-%.0f km of the origin are left out", _HALF * self.voxel_m / 1000)
            self._warned = True
        m = len(scan.keys)
        if self.compiled:
            self._merge_compiled(scan.keys, scan.sums)
        else:
            self._pending.append((scan.keys, scan.sums))
        self._pending_rows += m
        self.points_added += scan.kept
        self.scans_added += 1
        if self._pending_rows >= self.chunk_rows:
            self.flush()

    def _merge_compiled(self, keys: np.ndarray, sums: np.ndarray) -> None:
        """Merge a reduced scan into the open chunk (:func:`caelo_graph.kernels.merge_scan_voxels`),
        growing the rows, the table and the chunk first."""
        k, m = self._k, len(keys)
        need = self._n + m
        if need > len(self._row_keys):
            self._grow(("_row_keys", "_row_acc", "_row_chunk"), max(need, len(self._row_keys) * 5 // 4, 4096), self._n)
        if 2 * need > len(self._table):
            self._table = np.empty(_pow2(2 * need), np.int32)
            k.hash_rows(self._row_keys, self._n, self._table)
        if self._nc + m > len(self._chunk_row):
            self._grow(("_chunk_acc", "_chunk_row"), max(self._nc + m, len(self._chunk_row) * 3 // 2, 4096), self._nc)
        self._n, self._nc = k.merge_scan_voxels(
            keys, sums, self._table, self._row_keys, self._row_acc, self._row_chunk, self._n,
            self._chunk_acc, self._chunk_row, self._nc)
        self._order = None
        self._chunk_scans += 1

    def _grow(self, names: tuple[str, ...], rows: int, used: int) -> None:
        """Give the arrays ``self.<name>`` room for ``rows`` rows (first axis), their first ``used``
        rows kept: resized in place (``realloc``: a large block is remapped, not copied, so its
        pages are not written again; growing to 6 M rows of 40 bytes by halves measured 0.13 s, the
        copies 0.6-3.4 s), or copied where numpy refuses because something else refers to the
        array (a view; a profiler's reference too)."""
        for name in names:
            tail = getattr(self, name).shape[1:]
            try:
                getattr(self, name).resize((rows,) + tail)  # refcheck: no view or other name may hold it
            except ValueError:
                setattr(self, name, _grown(getattr(self, name), rows, used))

    def flush(self) -> None:
        """Merge the buffered scans into the map."""
        if self.compiled:
            if self._chunk_scans:
                self._k.fold_chunk(self._row_acc, self._row_chunk, self._chunk_acc, self._chunk_row,
                                   self._nc, self._row0)
                self._nc, self._row0, self._chunk_scans, self._pending_rows = 0, self._n, 0, 0
            return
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

    def _rows(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Keys (int64) and sums (float64, 5 columns) of voxels ``a:b`` in key order (after a flush)."""
        if not self.compiled:
            return self._keys[a:b], self._acc[a:b]
        if self._order is None:
            self._order = np.argsort(self._row_keys[: self._n])  # distinct keys: any sort gives this
        rows = self._order[a:b]
        return self._row_keys[rows], self._row_acc[rows]

    def centroids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(xyz (M, 3) float64 world frame, intensity (M,) float32 mean, count (M,) uint32)``,
        one row per occupied voxel, in key order."""
        m = len(self)
        keys, acc = self._rows(0, m)
        n = np.maximum(acc[:, 4], 1.0)
        xyz = unpack_keys(keys) * self.voxel_m + acc[:, :3] / n[:, None]
        return xyz, (acc[:, 3] / n).astype(np.float32), acc[:, 4].astype(np.uint32)

    def write_ply(self, path: str | os.PathLike, chunk: int = 500_000, frame: str = "") -> int:
        """Write the voxel centroids as a binary little-endian PLY (float x, y, z, intensity;
        uint count), atomically, ``chunk`` rows at a time. ``frame``: the words for the points'
        frame, written as a header line ``comment frame: ...`` (none when empty; one line of
        printable ASCII). Returns the number of points."""
        m = len(self)
        frame = " ".join(frame.split())
        if not frame.isascii() or not frame.isprintable():
            raise GeometryError(f"write_ply: the frame must be printable ASCII, got {frame!r}")
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment caelo-graph map: voxel centroids, "
            f"voxel {self.voxel_m:g} m\n" + (f"comment frame: {frame}\n" if frame else "")
            + f"element vertex {m}\nproperty float x\nproperty float y\n"
            "property float z\nproperty float intensity\nproperty uint count\nend_header\n"
        )
        rec = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("count", "<u4")])
        try:
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    fh.write(header.encode("ascii"))
                    for a in range(0, m, chunk):
                        b = min(a + chunk, m)
                        keys, acc = self._rows(a, b)
                        n = np.maximum(acc[:, 4], 1.0)
                        out = np.empty(b - a, rec)
                        xyz = unpack_keys(keys) * self.voxel_m + acc[:, :3] / n[:, None]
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
