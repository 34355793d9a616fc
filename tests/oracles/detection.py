"""Reference of the interest score (CAE-LO eq. 4), pixel by pixel."""

from __future__ import annotations

import numpy as np

from caelo_graph.config import DetectionConfig


def score_loop(resp: np.ndarray, mask: np.ndarray, cfg: DetectionConfig) -> np.ndarray:
    """eq. 4 on a 64-beam ring: (H, W) float32, the smallest response distance of each valid
    pixel outside the border to its valid window neighbours (at least ``min_valid_neighbours``),
    -inf elsewhere."""
    H, W, _ = resp.shape
    h, bd = cfg.window_half, cfg.border
    out = np.full((H, W), -np.inf, dtype=np.float32)
    for y in range(bd, H - bd):
        for x in range(bd, W - bd):
            if not mask[y, x]:
                continue
            d = [
                np.linalg.norm(resp[y, x] - resp[y + dy, x + dx])
                for dy in range(-h, h + 1)
                for dx in range(-h, h + 1)
                if (dy or dx) and 0 <= y + dy < H and 0 <= x + dx < W and mask[y + dy, x + dx]
            ]
            if len(d) >= cfg.min_valid_neighbours:
                out[y, x] = min(d)
    return out
