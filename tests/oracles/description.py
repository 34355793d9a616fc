"""Reference of the 3D CAE description's voxel patches (section 3.3): one dense patch at a time."""

from __future__ import annotations

import numpy as np


def brute_patch(points: np.ndarray, center: np.ndarray, s: float, layout: str) -> np.ndarray:
    """(16, 16, 16) bool occupancy of the voxels ``floor(p / s) - floor(center / s)`` in
    ``[-8, 7]``: slot ``offset + 8`` (``"centred"``) or ``offset mod 16`` (``"wrapped"``)."""
    off = np.floor(points / s).astype(np.int64) - np.floor(center / s).astype(np.int64)
    off = off[((off >= -8) & (off <= 7)).all(axis=1)]
    slot = off + 8 if layout == "centred" else np.mod(off, 16)
    dense = np.zeros((16, 16, 16), bool)
    dense[slot[:, 0], slot[:, 1], slot[:, 2]] = True
    return dense
