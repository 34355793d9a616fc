"""Frozen dataclasses passed between the stages (see README, "Data flow").

Every array field states shape, dtype and frame. Poses are (4, 4) float64; ``T_a_b`` maps points
of frame ``b`` into frame ``a``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep.

    index: position of the scan in its sequence (0-based, sorted file order).
    stamp: time in seconds (KITTI ``times.txt``), or ``index / 10`` where none.
    points: (N, 3) float64, metres, LiDAR frame (x forward, y left, z up).
    intensity: (N,) float32 reflectance in [0, 1].
    flags: notes set by the reader, e.g. ``"empty"``.
    ring: (N,) int32 beam id of each point from the sensor driver (a PointCloud2, PCD or PLY
        ``ring`` field), or None where the data has none; an id, not a ring row
        (:func:`caelo_graph.frontend.projection.pixel_of` maps ids to rows by elevation).
    time: (N,) float32 seconds of each point from the scan's first one (a time field of the file
        or message, :mod:`caelo_graph.frontend.deskew`), or None where the data has none.
    """

    index: int
    stamp: float
    points: np.ndarray
    intensity: np.ndarray
    flags: tuple[str, ...] = ()
    ring: np.ndarray | None = None
    time: np.ndarray | None = None

    @property
    def is_empty(self) -> bool:
        return len(self.points) == 0


@dataclass(frozen=True)
class SphericalRing:
    """Spherical ring projection of a scan (CAE-LO eq. 1-2).

    xyz: (H, W, 3) float32, LiDAR frame; zero where empty.
    mask: (H, W) bool, True where a point fell into the pixel.
    point_index: (H, W) int64, index into ``Scan.points`` (the last point that fell in), -1 where empty.
    """

    xyz: np.ndarray
    mask: np.ndarray
    point_index: np.ndarray


@dataclass(frozen=True)
class Keypoints:
    """Interest points (eq. 3-5).

    xyz: (K, 3) float64, LiDAR frame.
    pixel: (K, 2) int64, (row, col) in the spherical ring.
    score: (K,) float32, eq. 4 score, descending.
    point_index: (K,) int64 index of each keypoint's point in ``Scan.points`` (the ring pixel's
    point), or None where the keypoints come from elsewhere (a saved session, a rotated copy).
    """

    xyz: np.ndarray
    pixel: np.ndarray
    score: np.ndarray
    point_index: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class ExtendedInterestPoints:
    """Extended interest points (section 4.3): valid ring pixels within h_E of a keypoint.

    xyz: (M, 3) float64, LiDAR frame.
    keypoint: (M,) int64, index of the keypoint each EIP belongs to.
    point_index: (M,) int64 index of each EIP's point in ``Scan.points``, or None.
    """

    xyz: np.ndarray
    keypoint: np.ndarray
    point_index: np.ndarray | None = None


@dataclass(frozen=True)
class Descriptors:
    """values: (K, 60) float32, three 20-D codes (0.02, 0.16, 0.64 m) concatenated."""

    values: np.ndarray


EdgeKind = Literal["ransac", "icp", "prediction", "loop", "custom"]


@dataclass(frozen=True)
class Edge:
    """A relative-pose measurement between frames i and j.

    T_i_j: (4, 4) float64, pose of frame j in frame i.
    information: (6, 6) float64, inverse covariance in GTSAM tangent order [rx, ry, rz, tx, ty, tz].
    inlier_pairs: (P, 2) int64, (keypoint index in i, keypoint index in j).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    inlier_pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    inlier_ratio: float = 0.0
    iterations: int = 0
    kind: EdgeKind = "ransac"
    success: bool = True
