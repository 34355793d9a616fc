"""Reference of the keyframe ICP's bounded nearest neighbours: brute force."""

from __future__ import annotations

import numpy as np


def nearest_brute(tree_pts: np.ndarray, query: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Index of each query's nearest tree point with squared distance < d * d (Open3D's sum
    ``(dx*dx + dy*dy) + dz*dz``), -1 where none, and that squared distance."""
    diff = query[:, None, :] - tree_pts[None, :, :]
    d2 = (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]) + diff[..., 2] * diff[..., 2]
    j = np.argmin(d2, axis=1)
    best = d2[np.arange(len(query)), j]
    return np.where(best < d * d, j, -1), best
