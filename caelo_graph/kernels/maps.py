"""The run's voxel map (``io.maps.VoxelMap``): one pass per scan through an open-addressing
hash table, then merges in scan order."""

from __future__ import annotations

import numpy as np

from .jit import kernel


#: Fibonacci hashing: a voxel key times this odd constant (mod 2^64), top bits = the table slot.
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


@kernel
def _hash_slot(key, shift):  # noqa: ANN001
    """Home slot of int64 ``key`` in a table of ``2^(64 - shift)`` slots."""
    return np.int64((np.uint64(key) * _HASH_MUL) >> np.uint64(shift))


@kernel
def _probe(table, row_keys, key, shift, low):  # noqa: ANN001
    """Open addressing with linear probing: ``(slot, row)`` of ``key`` in ``table`` (slot -> row of
    ``row_keys``, -1 where empty); ``row`` is -1 when the key is absent (``slot`` is then the empty
    slot where it goes)."""
    j = _hash_slot(key, shift)
    while True:
        r = table[j]
        if r < 0 or row_keys[r] == key:
            return j, r
        j = (j + 1) & low


@kernel
def _row_of(table, row_keys, acc, key, shift, low, n):  # noqa: ANN001
    """``(row of key, rows)`` among the ``n`` hashed rows ``row_keys[:n]``: an absent key becomes row
    ``n`` (hashed, its ``acc`` (R, 5) sums zero) and the rows ``n + 1``."""
    j, r = _probe(table, row_keys, key, shift, low)
    if r < 0:
        r = n
        table[j] = r
        row_keys[r] = key
        for c in range(5):
            acc[r, c] = 0.0
        n += 1
    return r, n


@kernel
def _table_shift(cap):  # noqa: ANN001
    """``64 - log2(cap)`` for a power-of-two ``cap``."""
    bits = 0
    while (1 << bits) < cap:
        bits += 1
    return 64 - bits


@kernel
def scan_voxels(points, intensity, rot, trans, r2_max, voxel_m, lim, table, keys, sums):  # noqa: ANN001
    """One scan reduced to its voxels in one pass: ``io.maps.VoxelMap.reduce_scan``'s numpy path
    (``projection.in_range``, ``maps.transform``, :meth:`~caelo_graph.io.maps.VoxelMap.add`'s
    checks and ``maps._reduce``).

    points: (N, 3) float64 sensor frame; intensity: (N,) float32; rot (3, 3), trans (3,) float64:
    the pose; r2_max: squared range limit (``in_range``: x^2 + y^2 + z^2 summed in that order, NaN
    fails); voxel_m: voxel edge; lim: ``maps._HALF - 1``. A point is moved to ``w = ((R0 x + R1 y)
    + R2 z) + t`` (``transform``'s order), its voxel is ``q = floor(w / voxel_m)``; a point with
    ``|q| >= lim`` on an axis (or NaN) is dropped, and counted as far when ``w`` is finite.

    Workspace: table (C,) int32, C a power of two >= 2N (cleared here); keys (>= N,) int64 and sums
    (>= N, 5) float64 receive the result. Returns ``(M, kept, far)``: ``keys[:M]`` the occupied
    voxels' keys (``maps.pack_keys``, 21 bits an axis) in order of first occurrence, ``sums[:M]``
    the sums of the offsets ``w - q * voxel_m``, of the intensities and the count, each added in
    point order from +0.0 (``np.bincount``'s order, so the same bits); ``kept``: the points fused;
    ``far``: the finite points dropped. The voxels are found by open addressing (no sort).
    """
    n = points.shape[0]
    cap = table.shape[0]
    shift = _table_shift(cap)
    low = cap - 1
    table[:] = -1
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    t0, t1, t2 = trans[0], trans[1], trans[2]
    half = np.int64(1) << np.int64(20)
    m = 0
    kept = 0
    far = 0
    last = np.int64(-1)  # no voxel has this key
    last_u = 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if not (x * x + y * y + z * z <= r2_max):
            continue
        wx = ((x * r00 + y * r01) + z * r02) + t0
        wy = ((x * r10 + y * r11) + z * r12) + t1
        wz = ((x * r20 + y * r21) + z * r22) + t2
        qx = np.floor(wx / voxel_m)
        qy = np.floor(wy / voxel_m)
        qz = np.floor(wz / voxel_m)
        if not (abs(qx) < lim and abs(qy) < lim and abs(qz) < lim):
            if np.isfinite(wx) and np.isfinite(wy) and np.isfinite(wz):
                far += 1
            continue
        kept += 1
        key = ((np.int64(qx) + half) << np.int64(42)) | ((np.int64(qy) + half) << np.int64(21)) | (np.int64(qz) + half)
        if key != last:  # (neighbouring points of a scan often share a voxel)
            u, m = _row_of(table, keys, sums, key, shift, low, m)
            last = key
            last_u = u
        else:
            u = last_u
        sums[u, 0] += wx - qx * voxel_m
        sums[u, 1] += wy - qy * voxel_m
        sums[u, 2] += wz - qz * voxel_m
        sums[u, 3] += np.float64(intensity[i])
        sums[u, 4] += 1.0
    return m, kept, far


@kernel
def hash_rows(keys, n, table):  # noqa: ANN001
    """Fill ``table`` (C,) int32, C a power of two > n, as the open-addressing table of the map rows
    ``keys[:n]`` (distinct): slot -> row, -1 where empty (for :func:`merge_scan_voxels`)."""
    cap = table.shape[0]
    shift = _table_shift(cap)
    low = cap - 1
    table[:] = -1
    for r in range(n):
        j = _hash_slot(keys[r], shift)
        while table[j] >= 0:
            j = (j + 1) & low
        table[j] = r


@kernel
def merge_scan_voxels(keys, sums, table, row_keys, row_acc, row_chunk, n, chunk_acc, chunk_row, nc):  # noqa: ANN001
    """Add one scan's voxels (:func:`scan_voxels`) to the open chunk of a hashed map
    (``io.maps.VoxelMap``, compiled path); returns the new ``(n rows, nc chunk rows)``.

    table: :func:`hash_rows` of the ``n`` rows (``row_keys`` int64, ``row_acc`` (R, 5) float64,
    ``row_chunk`` int32: the row's chunk row or -1); a key not there becomes row ``n`` (its sums
    zero). The chunk: ``chunk_acc`` (C, 5) float64 sums of this chunk's scans per touched row,
    ``chunk_row`` the row of each: a row's first scan in the chunk is copied there, the next ones
    are added, in scan order (what ``maps._reduce`` does to the buffered scans; see
    :func:`fold_chunk`). The caller makes room first: R >= n + M, C >= nc + M, the table at least
    twice n + M.
    """
    cap = table.shape[0]
    shift = _table_shift(cap)
    low = cap - 1
    for i in range(keys.shape[0]):
        key = keys[i]
        r, rows = _row_of(table, row_keys, row_acc, key, shift, low, n)
        if rows > n:  # a new row, in no chunk yet
            row_chunk[r] = -1
            n = rows
        s = row_chunk[r]
        if s < 0:
            s = nc
            row_chunk[r] = s
            chunk_row[s] = r
            for c in range(5):
                chunk_acc[s, c] = sums[i, c]
            nc += 1
        else:
            for c in range(5):
                chunk_acc[s, c] += sums[i, c]
    return n, nc


@kernel
def fold_chunk(row_acc, row_chunk, chunk_acc, chunk_row, nc, row0):  # noqa: ANN001
    """Close the chunk of :func:`merge_scan_voxels`: rows made in it (``>= row0``) take its sums,
    older rows add them (``VoxelMap.flush``'s ``insert`` and ``+=``); every ``row_chunk`` goes back
    to -1.

    The oracle sums a chunk of several scans with ``np.bincount``, from +0.0, where the chunk here
    starts from its first scan's sums: the same bits, since a scan's sums also start from +0.0 and
    so are never -0.0 (the one value that ``0.0 + x`` changes)."""
    for s in range(nc):
        r = chunk_row[s]
        if r >= row0:
            for c in range(5):
                row_acc[r, c] = chunk_acc[s, c]
        else:
            for c in range(5):
                row_acc[r, c] += chunk_acc[s, c]
        row_chunk[r] = -1
