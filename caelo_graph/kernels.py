"""Numba kernels for the per-frame hot paths (issue 11): compiled, GIL-free loops.

Each kernel replaces a numpy / torch path that stays in its module as the kernel's test oracle
(``tests/test_kernels.py`` compares them on real scans):

| kernel                | replaces (oracle)                                         | agreement |
|-----------------------|-----------------------------------------------------------|-----------|
| :func:`ring_index`    | ``projection.project_scan`` (pixel rules, last point wins)  | identical |
| :func:`ring_index_rows` | ``projection.project_scan`` with ``ring=`` (given rows)   | identical |
| :func:`score_map8`    | ``detection.score_map`` (eq. 4), 8-D responses              | identical |
| :func:`eip_pixels`    | ``detection.extended_interest_points`` (section 4.3)        | identical |
| :func:`voxel_keys`    | ``description._voxel_keys`` (numpy's sort inside)           | identical |
| :func:`window_cells`  | ``description.voxel_patches``, centred layout               | identical |
| :func:`unique_bitmaps`| ``description._unique_patches``                             | identical |
| :func:`encode_layer12`| ``description.layer1_pooled`` (Table 2 layers 1-2)          | identical |
| :func:`pool_relu_bits`| ``relu(MaxPool3d(2))`` (Table 2 layer 4, bfloat16)          | identical |
| :func:`ground_points` + :func:`voxel_grid_keys` + :func:`centroids_by_key` | ``registration.extract_ground`` | identical |
| :func:`scan_voxels`   | ``io.maps.VoxelMap.reduce_scan`` (``in_range``, ``transform``, ``_reduce``) | identical |
| :func:`merge_scan_voxels` + :func:`fold_chunk` (+ :func:`hash_rows`) | ``VoxelMap.add_reduced`` + ``flush`` (``_reduce``, ``searchsorted`` + ``insert``) | identical |
| :func:`vertical_correction` | ``io.kitti.correct_vertical_angle`` (KITTI's 0.22 deg fix) | identical |

(The keyframe ICP's k-d tree and Gauss-Newton sums are compiled in ``registration.py``, beside
the Open3D path they replace.)

"Identical": the same bits on the developer scans (float32 sums in the oracle's order, no fused
multiply-adds: numba does not contract without ``fastmath``). Measured on KITTI 00 frame 0
(2 cores, 1 thread, best of 7; machine shared): projection 12.0 -> 3.8 ms, scores 4.4 -> 2.9,
EIPs 3.1 -> 0.6, voxel patches (3 scales) 40 -> 10, layers 1-2 of 2,358 patches ~85 -> ~25,
layer 4 pooling 6.3 -> 3.9 per 1,024 patches (then 12.4 -> 7.3 ms for 2,360 with a compiled
row width), ground extraction ~2.5x, KITTI's vertical correction 16.5 -> 0.7 ms a scan. The map (``VoxelMap.add_scan``, scans in memory, 0.2 m,
load ~3.6): KITTI 00 frames 0-39 at their true poses 17.2 -> 3.4 ms a scan; those scans driven 50
times along a shifted route (2,000 scans, 11.7 M voxels) 90 -> 5 on average, as the numpy path's
merges copy the whole map (~150 ms a scan over the last 500), the hashed map's do not.

Every kernel is compiled with ``nogil=True`` (front-end threads run them at once on all cores)
and ``cache=True``: the machine code is written beside this file (``__pycache__``) or, where
the package folder is read-only, in numba's user cache (``NUMBA_CACHE_DIR``, else
``~/.cache/numba``); where no cache folder can be written at all the kernels compile in every
process (a few seconds) instead of failing. The first run after an install or an upgrade
compiles them (cold start).

The callers import this module (and so numba, ~0.3 s) lazily, inside the functions that use it,
through :func:`load`: ``None`` when numba is missing or ``CAELO_GRAPH_NUMBA=0`` is set, and the
caller then takes its oracle path.
"""

from __future__ import annotations

import logging
import math
import os
from types import ModuleType

import numpy as np

try:
    import numba as nb
except ImportError:  # a runtime dependency, but the oracle paths must run without it
    nb = None

logger = logging.getLogger(__name__)

#: Environment switch: ``CAELO_GRAPH_NUMBA=0`` makes :func:`load` return None (the numpy / torch
#: paths run instead), for comparisons and for machines where numba misbehaves.
ENV_SWITCH = "CAELO_GRAPH_NUMBA"


def _kernel(fn):  # type: ignore[no-untyped-def]
    """``numba.njit(nogil=True, cache=True)``, or without the cache where no folder can hold it."""
    if nb is None:
        return fn  # never called: load() returns None without numba
    try:
        return nb.njit(nogil=True, cache=True)(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        logger.debug("numba cache unavailable for %s (%s): compiling per process", fn.__name__, exc)
        return nb.njit(nogil=True)(fn)


def enabled() -> bool:
    """Whether the kernels run by default: numba is importable and ``CAELO_GRAPH_NUMBA`` is not
    ``0`` / ``false`` / ``no`` / ``off``."""
    flag = os.environ.get(ENV_SWITCH, "1").strip().lower()
    return nb is not None and flag not in ("0", "false", "no", "off")


def load(use: bool | None = None) -> ModuleType | None:
    """This module where the kernels should run, else None (the caller takes its oracle path).

    use: None: where :func:`enabled`; False: never; True: always (a
    :class:`~caelo_graph.errors.ConfigError` without numba).
    """
    import sys

    if use is False:
        return None
    if use is None and not enabled():
        return None
    if nb is None:
        from caelo_graph.errors import ConfigError

        raise ConfigError("the numba kernels were requested but numba is not installed "
                          "(pip install 'numba>=0.60')")
    return sys.modules[__name__]


# --------------------------------------------------------------------------------------------------
# projection (eq. 1-2)
# --------------------------------------------------------------------------------------------------
@_kernel
def ring_index(points, rho, elev, azim, up, dv, dh, rows, cols, max_r2, clamp):  # noqa: ANN001
    """Pixel assignment of :func:`caelo_graph.frontend.projection.project_scan`, last point wins.

    points: (N, 3) float64; rho = hypot(x, y), elev = atan2(z, rho), azim = atan2(y, x): (N,)
    float64 (computed by numpy, so that the angles are numpy's, bit for bit). up, dv, dh: radians.
    max_r2: squared range limit; clamp: rows above the top row go to row 0 (else dropped).
    Returns (index (rows * cols,) int64: the last kept point of each pixel or -1, xyz
    (rows * cols, 3) float32: that point, zero where empty, n_kept).
    """
    n = points.shape[0]
    npix = rows * cols
    index = np.full(npix, -1, np.int64)
    kept = 0
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        r2 = x * x + y * y + z * z
        if not (r2 <= max_r2):  # NaN and inf fail
            continue
        if not (rho[i] > 0.0 or z != 0.0):
            continue
        row = np.floor((up - elev[i]) / dv + 0.5)
        if not (row < rows):
            continue
        if row < 0.0:
            if clamp:
                row = 0.0
            else:
                continue
        col = int(np.floor((math.pi - azim[i]) / dh)) % cols
        index[int(row) * cols + col] = i  # ascending i: the last point of a pixel wins
        kept += 1
    xyz = np.zeros((npix, 3), np.float32)
    for p in range(npix):
        j = index[p]
        if j >= 0:
            xyz[p, 0] = np.float32(points[j, 0])
            xyz[p, 1] = np.float32(points[j, 1])
            xyz[p, 2] = np.float32(points[j, 2])
    return index, xyz, kept


@_kernel
def ring_index_rows(points, row, azim, dh, rows, cols):  # noqa: ANN001
    """:func:`ring_index` with the rows given (``projection.ring_rows``, per-point beam rows).

    points: (N, 3) float64; row: (N,) int64 row of each point, -1 for a dropped one; azim =
    atan2(y, x): (N,) float64 (numpy's); dh: radians. Returns (index, xyz, n_kept) as
    :func:`ring_index`.
    """
    n = points.shape[0]
    npix = rows * cols
    index = np.full(npix, -1, np.int64)
    kept = 0
    for i in range(n):
        if row[i] < 0:
            continue
        col = int(np.floor((math.pi - azim[i]) / dh)) % cols
        index[row[i] * cols + col] = i  # ascending i: the last point of a pixel wins
        kept += 1
    xyz = np.zeros((npix, 3), np.float32)
    for p in range(npix):
        j = index[p]
        if j >= 0:
            xyz[p, 0] = np.float32(points[j, 0])
            xyz[p, 1] = np.float32(points[j, 1])
            xyz[p, 2] = np.float32(points[j, 2])
    return index, xyz, kept


# --------------------------------------------------------------------------------------------------
# detection (eq. 4, section 4.3)
# --------------------------------------------------------------------------------------------------
@_kernel
def _dist8(r, p, q):  # noqa: ANN001
    """||R(p) - R(q)||_2 in float32 (``r`` (H * W, 8)), summed as numpy's einsum does for 8
    channels (on AVX: ((s0 + s4) + (s1 + s5)) + ((s2 + s6) + (s3 + s7)))."""
    s0 = r[p, 0] - r[q, 0]
    s1 = r[p, 1] - r[q, 1]
    s2 = r[p, 2] - r[q, 2]
    s3 = r[p, 3] - r[q, 3]
    s4 = r[p, 4] - r[q, 4]
    s5 = r[p, 5] - r[q, 5]
    s6 = r[p, 6] - r[q, 6]
    s7 = r[p, 7] - r[q, 7]
    a = (s0 * s0 + s4 * s4) + (s1 * s1 + s5 * s5)
    b = (s2 * s2 + s6 * s6) + (s3 * s3 + s7 * s7)
    return np.sqrt(a + b)


@_kernel
def score_map8(r, m, h, border, min_valid):  # noqa: ANN001
    """eq. 4 on an (H, W, 8) float32 response and (H, W) bool mask; see ``detection.score_map``.

    Returns (H, W) float32: min distance to a valid neighbour in the (2h+1)^2 window for valid
    interior pixels with >= ``min_valid`` valid neighbours, else -inf. As the oracle: each
    +-offset pair once, as R(p) - R(p + o) with o in the upper half window, for both ends.
    """
    H, W = m.shape
    out = np.full((H, W), -np.inf, np.float32)
    if H - 2 * border <= 0 or W - 2 * border <= 0:
        return out
    y0, y1 = max(border - h, 0), min(H - border + h, H)
    x0, x1 = max(border - h, 0), min(W - border + h, W)
    rf = r.reshape(H * W, r.shape[2])
    mf = m.reshape(H * W)
    best = np.full(H * W, np.inf, np.float32)
    count = np.zeros(H * W, np.int32)
    for y in range(y0, y1):
        for x in range(x0, x1):
            p = y * W + x
            if not mf[p]:
                continue
            for dy in range(0, h + 1):
                yy = y + dy
                if yy >= y1:
                    break
                for dx in range(-h, h + 1):
                    if dy == 0 and dx <= 0:
                        continue
                    xx = x + dx
                    if xx < x0 or xx >= x1:
                        continue
                    q = yy * W + xx
                    if not mf[q]:
                        continue
                    d = _dist8(rf, p, q)
                    if d < best[p]:
                        best[p] = d
                    if d < best[q]:
                        best[q] = d
                    count[p] += 1
                    count[q] += 1
    for y in range(border, H - border):
        for x in range(border, W - border):
            p = y * W + x
            if mf[p] and count[p] >= min_valid:
                out[y, x] = best[p]
    return out


@_kernel
def eip_pixels(pixel, mask, he):  # noqa: ANN001
    """Flat ring pixels of the EIP windows, each once, for the first keypoint that has it.

    pixel: (K, 2) int64 (row, col), by descending score; mask: (H, W) bool; he: h_E.
    Returns (flat (M,) int64, keypoint (M,) int64), by keypoint then raster order in the window.
    """
    H, W = mask.shape
    K = pixel.shape[0]
    taken = np.zeros(H * W, np.bool_)
    side = 2 * he + 1
    flat = np.empty(K * side * side, np.int64)
    kp = np.empty(K * side * side, np.int64)
    m = 0
    for k in range(K):
        r0 = pixel[k, 0]
        c0 = pixel[k, 1]
        for r in range(r0 - he, r0 + he + 1):
            if r < 0 or r >= H:
                continue
            for c in range(c0 - he, c0 + he + 1):
                if c < 0 or c >= W or not mask[r, c]:
                    continue
                f = r * W + c
                if taken[f]:
                    continue
                taken[f] = True
                flat[m] = f
                kp[m] = k
                m += 1
    return flat[:m], kp[:m]


# --------------------------------------------------------------------------------------------------
# voxel patches (section 3.3)
# --------------------------------------------------------------------------------------------------
@_kernel
def _box_keys(points, voxel_size, lo, span):  # noqa: ANN001
    """Unsorted keys ``(qx * span_y + qy) * span_z + qz`` of the points' voxels
    ``q = floor(p / s) - lo`` inside the box ``[0, span)`` (NaN and far points fall outside)."""
    n = points.shape[0]
    keys = np.empty(n, np.int64)
    lo0, lo1, lo2 = float(lo[0]), float(lo[1]), float(lo[2])
    hi0, hi1, hi2 = lo0 + span[0], lo1 + span[1], lo2 + span[2]
    m = 0
    for i in range(n):
        qx = np.floor(points[i, 0] / voxel_size)
        if not (qx >= lo0 and qx < hi0):
            continue
        qy = np.floor(points[i, 1] / voxel_size)
        if not (qy >= lo1 and qy < hi1):
            continue
        qz = np.floor(points[i, 2] / voxel_size)
        if not (qz >= lo2 and qz < hi2):
            continue
        keys[m] = ((int(qx) - lo[0]) * span[1] + (int(qy) - lo[1])) * span[2] + (int(qz) - lo[2])
        m += 1
    return keys[:m]


@_kernel
def _dedup_sorted(keys):  # noqa: ANN001
    """Drop repeats from sorted ``keys`` in place; returns the number of distinct keys."""
    u = 0
    for i in range(keys.shape[0]):
        if i == 0 or keys[i] != keys[i - 1]:
            keys[u] = keys[i]
            u += 1
    return u


def voxel_keys(points: np.ndarray, voxel_size: float, lo: np.ndarray, span: np.ndarray) -> np.ndarray:
    """Sorted unique keys of the occupied voxels in the box; see ``description._voxel_keys``.

    points: (N, 3) float64; lo, span: (3,) int64 box origin and size, voxel units. The sort is
    numpy's (SIMD, GIL released: ~10x numba's on 10^5 keys).
    """
    keys = _box_keys(points, voxel_size, lo, span)
    keys.sort()
    return keys[: _dedup_sorted(keys)]


@_kernel
def window_cells(keys, qc, span, size):  # noqa: ANN001
    """Occupied cells of the centred ``size``^3 windows around voxels ``qc`` (U, 3) int64 (box
    coordinates), from the sorted ``keys`` of :func:`voxel_keys`.

    Returns (patch (M,) int64 ascending, slot (M, 3) int64), cells in ascending flat order within
    a patch: what ``description.voxel_patches`` gives for ``layout="centred"``.
    """
    U = qc.shape[0]
    half = size // 2
    sp1, sp2 = span[1], span[2]
    first = np.empty(U * size, np.int64)
    last = np.empty(U * size, np.int64)
    total = 0
    for k in range(U):
        # The window's keys lie in [its first slab's first key, its last slab's last key]: two
        # searches in all keys, then each slab's in what is left of that (short, cache-hot) run.
        row0 = (qc[k, 0] - half) * sp1
        row1 = (qc[k, 0] + size - half - 1) * sp1
        f = np.searchsorted(keys, (row0 + qc[k, 1] - half) * sp2)
        e_all = np.searchsorted(keys, (row1 + qc[k, 1] + size - half - 1) * sp2 + (sp2 - 1), side="right")
        for a in range(size):
            row = (qc[k, 0] + a - half) * sp1
            lo_key = (row + qc[k, 1] - half) * sp2
            hi_key = (row + qc[k, 1] + size - half - 1) * sp2 + (sp2 - 1)
            seg = keys[f:e_all]
            f = f + np.searchsorted(seg, lo_key)
            e = f + np.searchsorted(keys[f:e_all], hi_key, side="right")
            first[k * size + a] = f
            last[k * size + a] = e
            total += e - f
            f = e
    patch = np.empty(total, np.int64)
    slot = np.empty((total, 3), np.int64)
    m = 0
    for k in range(U):
        z0 = qc[k, 2] - half
        for a in range(size):
            origin = ((qc[k, 0] + a - half) * sp1 + qc[k, 1] - half) * sp2
            for i in range(first[k * size + a], last[k * size + a]):
                rel = keys[i] - origin
                ys = rel // sp2
                zs = rel - ys * sp2 - z0
                if zs < 0 or zs >= size:
                    continue
                patch[m] = k
                slot[m, 0] = a
                slot[m, 1] = ys
                slot[m, 2] = zs
                m += 1
    return patch[:m], slot[:m]


@_kernel
def patch_starts(patch, count):  # noqa: ANN001
    """(count + 1,) int64: patch k's cells are ``starts[k]:starts[k + 1]`` (``patch`` ascending)."""
    starts = np.zeros(count + 1, np.int64)
    for i in range(patch.shape[0]):
        starts[patch[i] + 1] += 1
    for k in range(count):
        starts[k + 1] += starts[k]
    return starts


@_kernel
def unique_bitmaps(slot, starts, size):  # noqa: ANN001
    """Distinct occupancy patterns, exact: (reps (U,) int64, the first patch of each pattern in
    first-occurrence order; inverse (K,) int64, patch k = pattern inverse[k]).

    Bitmaps of ``size``^3 bits are hashed into an open-addressing table and compared in full on
    equal hashes, so that colliding patterns stay distinct.
    """
    K = starts.shape[0] - 1
    words = (size * size * size + 63) // 64
    bits = np.zeros((K, words), np.uint64)
    hashes = np.empty(K, np.uint64)
    for k in range(K):
        for i in range(starts[k], starts[k + 1]):
            f = (slot[i, 0] * size + slot[i, 1]) * size + slot[i, 2]
            bits[k, f >> 6] |= np.uint64(1) << np.uint64(f & 63)
        h = np.uint64(1469598103934665603)
        for w in range(words):
            h = (h ^ bits[k, w]) * np.uint64(1099511628211)
            h ^= h >> np.uint64(29)
        hashes[k] = h
    cap = 1
    while cap < 2 * K + 2:
        cap *= 2
    table = np.full(cap, -1, np.int64)  # unique pattern id, or -1
    reps = np.empty(K, np.int64)
    inverse = np.empty(K, np.int64)
    n_u = 0
    low = np.int64(cap - 1)
    for k in range(K):
        j = np.int64(hashes[k] >> np.uint64(1)) & low  # (an int64 of the hash: no float mixing)
        while True:
            u = table[j]
            if u < 0:
                table[j] = n_u
                reps[n_u] = k
                inverse[k] = n_u
                n_u += 1
                break
            r = reps[u]
            if hashes[r] == hashes[k]:
                same = True
                for w in range(words):
                    if bits[r, w] != bits[k, w]:
                        same = False
                        break
                if same:
                    inverse[k] = u
                    break
            j = (j + 1) & low
    return reps[:n_u].copy(), inverse


# --------------------------------------------------------------------------------------------------
# 3D CAE, Table 2 layers 1-2, from the occupied cells
# --------------------------------------------------------------------------------------------------
@_kernel
def _bf16_bits(x):  # noqa: ANN001
    """The bfloat16 nearest to float32 ``x`` (ties to even, as torch's cast), as uint16 bits."""
    b = np.int64(np.float32(x).view(np.uint32))
    return np.uint16((b + 0x7FFF + ((b >> 16) & 1)) >> 16)


@_kernel
def encode_layer12(slot, starts, reps, tables, b1, v1, use_tanh, out, out_bf16):  # noqa: ANN001
    """Layers 1-2 of Table 2 (Conv3D 3x3x3 'same' + activation + MaxPool 2) for the patches
    ``reps`` of 16^3 binary patches given as occupied cells: ``description.layer1_pooled``
    without its intermediate tensors, in one pass per patch.

    slot: (M, 3) int64 cells (d, h, w) in [0, 16); starts: (K + 1,) int64 cell runs per patch
    (:func:`patch_starts`); reps: (U,) int64 patches to encode, in output order.
    tables: (8 * 256, 8 * C1) float32, ``description._tap_tables``; b1: (C1,) float32 bias;
    v1: (C1,) float32 act(b1), the value of every cell with no occupied cell near.
    out: (U' >= U, 512, C1) float32, or ``out_bf16`` the same shape uint16 (bfloat16 bits, rounded
    once from the float32 result): the pooled map channels last, cell ``(i * 8 + j) * 8 + l``;
    the other one is unused (pass an empty array). Rows U.. are left as they are.

    As the oracle: a pooled cell's 8 fine outputs read the 2^3 sub-cubes P .. P + 1 of the padded
    18^3 patch (9^3 sub-cubes of 2^3 cells, one occupancy byte each); where all 8 are empty the
    cell is v1, else its 8 fine pre-activations are the sum of the tap-table rows of the
    non-empty ones (the empty ones' rows are zero), then max over the 8, + b1, act (the float32
    values are the oracle's, the sums being in the same order).
    """
    c1 = b1.shape[0]
    n8 = 8 * c1
    bf16 = out_bf16.shape[0] > 0
    code = np.zeros(729, np.int64)
    touched = np.empty(729, np.int64)  # sub-cubes set in code, to clear them
    mark = np.zeros(512, np.bool_)
    cells = np.empty(512, np.int64)
    acc = np.zeros(n8, np.float32)
    res = np.empty(c1, np.float32)
    tmpl = np.empty((512, c1), np.float32)
    tmpl16 = np.empty((512, c1), np.uint16)
    for cell in range(512):
        for ch in range(c1):
            tmpl[cell, ch] = v1[ch]
            tmpl16[cell, ch] = _bf16_bits(v1[ch])
    for u in range(reps.shape[0]):
        k = reps[u]
        if bf16:
            out_bf16[u] = tmpl16
        else:
            out[u] = tmpl
        n_sub = 0
        for i in range(starts[k], starts[k + 1]):
            d = slot[i, 0] + 1
            h = slot[i, 1] + 1
            w = slot[i, 2] + 1
            sc = ((d >> 1) * 9 + (h >> 1)) * 9 + (w >> 1)
            if code[sc] == 0:
                touched[n_sub] = sc
                n_sub += 1
            code[sc] |= 1 << ((d & 1) * 4 + (h & 1) * 2 + (w & 1))
        # The pooled cells near occupied sub-cubes: sub-cube S is corner s of cells S - s.
        n_act = 0
        for t in range(n_sub):
            sc = touched[t]
            si, sj, sl = sc // 81, (sc // 9) % 9, sc % 9
            for s in range(8):
                pi, pj, pl = si - (s >> 2), sj - ((s >> 1) & 1), sl - (s & 1)
                if pi < 0 or pi > 7 or pj < 0 or pj > 7 or pl < 0 or pl > 7:
                    continue
                cell = (pi * 8 + pj) * 8 + pl
                if not mark[cell]:
                    mark[cell] = True
                    cells[n_act] = cell
                    n_act += 1
        for t in range(n_act):
            cell = cells[t]
            mark[cell] = False
            pi, pj, pl = cell >> 6, (cell >> 3) & 7, cell & 7
            b = (pi * 9 + pj) * 9 + pl
            first = True
            for s in range(8):  # in corner order, as the oracle's embedding_bag sums its bag
                cc = code[b + ((s >> 2) * 81 + ((s >> 1) & 1) * 9 + (s & 1))]
                if cc != 0:
                    row = s * 256 + cc
                    if first:
                        first = False
                        for q in range(n8):
                            acc[q] = tables[row, q]
                    else:
                        for q in range(n8):
                            acc[q] += tables[row, q]
            for ch in range(c1):
                res[ch] = acc[ch]
            for f in range(1, 8):
                for ch in range(c1):
                    res[ch] = max(res[ch], acc[f * c1 + ch])
            for ch in range(c1):
                mx = res[ch] + b1[ch]
                if use_tanh:
                    mx = np.float32(math.tanh(mx))
                elif mx < 0:
                    mx = np.float32(0.0)
                if bf16:
                    out_bf16[u, cell, ch] = _bf16_bits(mx)
                else:
                    out[u, cell, ch] = mx
        for t in range(n_sub):
            code[touched[t]] = 0


#: Layer 3's channels in Table 2: :func:`pool_relu_bits` has a loop compiled for this width.
_POOL_CHANNELS = 16


@_kernel
def _pool_relu_rows(x, out, C):  # noqa: ANN001
    """:func:`pool_relu_bits` on the flat arrays, for C channels."""
    row = 8 * C  # one (l, c) row of the (8, 8, 8, C) map
    plane = 8 * row
    vol = 8 * plane
    xf = x.reshape(-1)
    of = out.reshape(-1)
    zero = x.dtype.type(0)
    m = np.empty(row, x.dtype)
    o = 0
    for b in range(x.shape[0]):
        for i in range(4):
            for j in range(4):
                a = b * vol + (2 * i) * plane + (2 * j) * row
                r00 = xf[a : a + row]
                r01 = xf[a + row : a + 2 * row]
                r10 = xf[a + plane : a + plane + row]
                r11 = xf[a + plane + row : a + plane + 2 * row]
                for q in range(row):
                    u = r00[q] if r00[q] > r01[q] else r01[q]
                    v = r10[q] if r10[q] > r11[q] else r11[q]
                    m[q] = u if u > v else v
                for l in range(4):
                    for c in range(C):
                        u = m[2 * l * C + c]
                        v = m[(2 * l + 1) * C + c]
                        w = u if u > v else v
                        of[o + c] = w if w > zero else zero
                    o += C


@_kernel
def pool_relu_bits(x, out):  # noqa: ANN001
    """``relu(MaxPool 2(x))`` on float bits: x (B, 8, 8, 8, C) int16 (bfloat16 bits; int32 for
    float32 bits works too), channels last, C-contiguous; out (B, 4, 4, 4, C) the same integer
    type, C-contiguous.

    For a ReLU the result is ``max(0, x_1 .. x_8)``, and on the bit patterns read as signed
    integers the non-negative floats keep their order while every negative one (-0 included) is
    below 0: so an integer max, the same values as torch's pool then relu. The loops run over
    whole contiguous (l, c) rows of the flat arrays, so that they vectorise; for Table 2's 16
    channels the row width is a compile-time constant (measured on 2,360 patches: 12.4 -> 7.3 ms;
    the pass is memory-bound, 38 MB in).
    """
    if x.shape[4] == _POOL_CHANNELS:
        _pool_relu_rows(x, out, _POOL_CHANNELS)
    else:
        _pool_relu_rows(x, out, x.shape[4])


# --------------------------------------------------------------------------------------------------
# ground extraction (registration.extract_ground, section 4.3)
# --------------------------------------------------------------------------------------------------
@_kernel
def ground_points(points, z_max, r2_max):  # noqa: ANN001
    """The ground candidates of ``registration.extract_ground``: the rows of (N, 3) float64
    ``points`` with ``|p|^2 <= r2_max`` (finite and in range, as ``projection.in_range``: the
    squares summed x, y, z in that order) and ``z < z_max``, in input order: (G, 3) float64."""
    n = points.shape[0]
    keep = np.empty(n, np.bool_)
    g = 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        ok = (x * x + y * y + z * z) <= r2_max and z < z_max  # NaN compares False
        keep[i] = ok
        g += ok
    out = np.empty((g, 3), np.float64)
    r = 0
    for i in range(n):
        if keep[i]:
            out[r, 0], out[r, 1], out[r, 2] = points[i, 0], points[i, 1], points[i, 2]
            r += 1
    return out


@_kernel
def voxel_grid_keys(pts, lo, v):  # noqa: ANN001
    """The voxel keys of ``registration._voxel_centroids``: (N,) int64 ``(i * n_j + j) * n_k + k``
    of the voxel ``floor((p - (lo - v * 0.5)) / v)`` of each point (Open3D's grid), computed as
    the numpy oracle does; and False instead when the grid's cell count reaches 2^62 (the caller
    takes the oracle's ``np.unique`` path). Sort the keys with numpy (numba's argsort is ~6x
    slower) and pass them to :func:`centroids_by_key`."""
    n = pts.shape[0]
    origin = np.empty(3, np.float64)
    for c in range(3):
        origin[c] = lo[c] - v * 0.5
    ijk = np.empty((n, 3), np.int64)
    size = np.zeros(3, np.int64)
    for i in range(n):
        for c in range(3):
            k = np.int64((pts[i, c] - origin[c]) / v)  # truncation = floor for q >= 0
            ijk[i, c] = k
            if k + 1 > size[c]:
                size[c] = k + 1
    keys = np.empty(n, np.int64)
    if float(size[0]) * float(size[1]) * float(size[2]) >= 2.0**62:
        return keys, False
    for i in range(n):
        keys[i] = (ijk[i, 0] * size[1] + ijk[i, 1]) * size[2] + ijk[i, 2]
    return keys, True


@_kernel
def centroids_by_key(pts, keys, order):  # noqa: ANN001
    """(M, 3) float64 centroids of the points sharing a key, in key order (``order``: an argsort
    of ``keys``): a voxel's sum adds its points in input order, as ``np.bincount`` does, then is
    divided by their count, so the values are the numpy oracle's bit for bit."""
    n = pts.shape[0]
    inverse = np.empty(n, np.int64)
    m = -1
    prev = np.int64(0)
    for t in range(n):
        key = keys[order[t]]
        if t == 0 or key != prev:
            m += 1
            prev = key
        inverse[order[t]] = m
    m += 1
    sums = np.zeros((m, 3), np.float64)
    counts = np.zeros(m, np.int64)
    for i in range(n):
        u = inverse[i]
        counts[u] += 1
        for c in range(3):
            sums[u, c] += pts[i, c]
    for u in range(m):
        for c in range(3):
            sums[u, c] /= counts[u]
    return sums


# --------------------------------------------------------------------------------------------------
# the map of a run (io.maps.VoxelMap, outputs.build_map)
# --------------------------------------------------------------------------------------------------
#: Fibonacci hashing: a voxel key times this odd constant (mod 2^64), top bits = the table slot.
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


@_kernel
def _hash_slot(key, shift):  # noqa: ANN001
    """Home slot of int64 ``key`` in a table of ``2^(64 - shift)`` slots."""
    return np.int64((np.uint64(key) * _HASH_MUL) >> np.uint64(shift))


@_kernel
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


@_kernel
def _table_shift(cap):  # noqa: ANN001
    """``64 - log2(cap)`` for a power-of-two ``cap``."""
    bits = 0
    while (1 << bits) < cap:
        bits += 1
    return 64 - bits


@_kernel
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
            j, u = _probe(table, keys, key, shift, low)
            if u < 0:
                u = m
                table[j] = u
                keys[u] = key
                for c in range(5):
                    sums[u, c] = 0.0
                m += 1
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


@_kernel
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


@_kernel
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
        j, r = _probe(table, row_keys, key, shift, low)
        if r < 0:
            r = n
            table[j] = r
            row_keys[r] = key
            for c in range(5):
                row_acc[r, c] = 0.0
            row_chunk[r] = -1
            n += 1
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


@_kernel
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


# --------------------------------------------------------------------------------------------------
# KITTI's vertical-angle correction (io.kitti.correct_vertical_angle)
# --------------------------------------------------------------------------------------------------
@_kernel
def vertical_correction(points, cos_t, sin_t):  # noqa: ANN001
    """``io.kitti.correct_vertical_angle``: each point rotated about ``k = p x z / |p x z|`` by
    the angle of ``cos_t``, ``sin_t`` (Rodrigues with k orthogonal to p: ``p cos + (k x p) sin``),
    points on the z axis (``|p x z| <= 1e-12``) left as they are.

    points: (N, 3) float64. Returns a new (N, 3) float64 array. Every product and sum is the
    oracle's, in its order (``np.cross`` with ``(0, 0, 1)``, the norm, the division): the same bits.
    """
    n = points.shape[0]
    out = np.empty((n, 3), np.float64)
    for i in range(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        k0 = y * 1.0 - z * 0.0  # p x (0, 0, 1)
        k1 = z * 0.0 - x * 1.0
        k2 = x * 0.0 - y * 0.0
        norm = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
        if not norm > 1e-12:
            out[i, 0] = x
            out[i, 1] = y
            out[i, 2] = z
            continue
        k0 /= norm
        k1 /= norm
        k2 /= norm
        out[i, 0] = x * cos_t + (k1 * z - k2 * y) * sin_t  # k x p
        out[i, 1] = y * cos_t + (k2 * x - k0 * z) * sin_t
        out[i, 2] = z * cos_t + (k0 * y - k1 * x) * sin_t
    return out
