"""Voxel-patch and 3D CAE kernels (section 3.3, Table 2): occupied cells, distinct patterns,
layers 1-2 from the cells, layer 4's pooling on bfloat16 bits."""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel


@kernel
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


@kernel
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


@kernel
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


@kernel
def patch_starts(patch, count):  # noqa: ANN001
    """(count + 1,) int64: patch k's cells are ``starts[k]:starts[k + 1]`` (``patch`` ascending)."""
    starts = np.zeros(count + 1, np.int64)
    for i in range(patch.shape[0]):
        starts[patch[i] + 1] += 1
    for k in range(count):
        starts[k + 1] += starts[k]
    return starts


@kernel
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
@kernel
def _bf16_bits(x):  # noqa: ANN001
    """The bfloat16 nearest to float32 ``x`` (ties to even, as torch's cast), as uint16 bits."""
    b = np.int64(np.float32(x).view(np.uint32))
    return np.uint16((b + 0x7FFF + ((b >> 16) & 1)) >> 16)


@kernel
def _mark_subcubes(slot, i0, i1, code, touched):  # noqa: ANN001
    """The occupancy bytes of the 9^3 sub-cubes (2^3 cells each) of the padded 18^3 patch whose
    cells are ``slot[i0:i1]``: set in ``code``, the sub-cubes set listed in ``touched``; returns
    their count."""
    n_sub = 0
    for i in range(i0, i1):
        d = slot[i, 0] + 1
        h = slot[i, 1] + 1
        w = slot[i, 2] + 1
        sc = ((d >> 1) * 9 + (h >> 1)) * 9 + (w >> 1)
        if code[sc] == 0:
            touched[n_sub] = sc
            n_sub += 1
        code[sc] |= 1 << ((d & 1) * 4 + (h & 1) * 2 + (w & 1))
    return n_sub


@kernel
def _pooled_cells_near(touched, n_sub, mark, cells):  # noqa: ANN001
    """The pooled cells (of 8^3) near the occupied sub-cubes ``touched[:n_sub]``, each once, into
    ``cells`` (``mark`` set for them); returns their count. Sub-cube S is corner s of cells S - s."""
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
    return n_act


@kernel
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
        n_sub = _mark_subcubes(slot, starts[k], starts[k + 1], code, touched)
        n_act = _pooled_cells_near(touched, n_sub, mark, cells)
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


@kernel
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


@kernel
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


@kernel
def embedding_sum(table, flat, starts):  # noqa: ANN001
    """(K, H) float32: row k the sum of ``table``'s rows ``flat[starts[k]:starts[k+1]]``, added in
    that order (numpy's ``add.reduceat`` along axis 0: the same bits); the distilled 3D encoder's
    layer 1 on binary patches (``models.numpy_inference.DistilledCodes``)."""
    K = starts.shape[0] - 1
    H = table.shape[1]
    out = np.zeros((K, H), np.float32)
    for k in range(K):
        for m in range(starts[k], starts[k + 1]):
            row = table[flat[m]]
            for h in range(H):
                out[k, h] += row[h]
    return out
