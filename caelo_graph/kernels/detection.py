"""Detection kernels: the interest score of eq. 4 and the EIP windows of section 4.3."""

from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel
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


@kernel
def score_map8(r, m, hy, hx, by, bx, min_valid):  # noqa: ANN001
    """eq. 4 on an (H, W, 8) float32 response and (H, W) bool mask; see ``detection.score_map``.

    Returns (H, W) float32: min distance to a valid neighbour in the (2 hy + 1) x (2 hx + 1)
    window for valid pixels outside the ``by``-row, ``bx``-column border with >= ``min_valid``
    valid neighbours, else -inf. As the oracle: each
    +-offset pair once, as R(p) - R(p + o) with o in the upper half window, for both ends.
    """
    H, W = m.shape
    out = np.full((H, W), -np.inf, np.float32)
    if H - 2 * by <= 0 or W - 2 * bx <= 0:
        return out
    y0, y1 = max(by - hy, 0), min(H - by + hy, H)
    x0, x1 = max(bx - hx, 0), min(W - bx + hx, W)
    rf = r.reshape(H * W, r.shape[2])
    mf = m.reshape(H * W)
    best = np.full(H * W, np.inf, np.float32)
    count = np.zeros(H * W, np.int32)
    for y in range(y0, y1):
        for x in range(x0, x1):
            p = y * W + x
            if not mf[p]:
                continue
            for dy in range(0, hy + 1):
                yy = y + dy
                if yy >= y1:
                    break
                for dx in range(-hx, hx + 1):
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
    for y in range(by, H - by):
        for x in range(bx, W - bx):
            p = y * W + x
            if mf[p] and count[p] >= min_valid:
                out[y, x] = best[p]
    return out


@kernel
def eip_pixels(pixel, mask, hr, hc):  # noqa: ANN001
    """Flat ring pixels of the EIP windows, each once, for the first keypoint that has it.

    pixel: (K, 2) int64 (row, col), by descending score; mask: (H, W) bool; hr, hc: h_E in rows and in
    columns.
    Returns (flat (M,) int64, keypoint (M,) int64), by keypoint then raster order in the window.
    """
    H, W = mask.shape
    K = pixel.shape[0]
    taken = np.zeros(H * W, np.bool_)
    area = (2 * hr + 1) * (2 * hc + 1)
    flat = np.empty(K * area, np.int64)
    kp = np.empty(K * area, np.int64)
    m = 0
    for k in range(K):
        r0 = pixel[k, 0]
        c0 = pixel[k, 1]
        for r in range(r0 - hr, r0 + hr + 1):
            if r < 0 or r >= H:
                continue
            for c in range(c0 - hc, c0 + hc + 1):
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
