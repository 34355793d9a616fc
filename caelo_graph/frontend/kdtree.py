"""Nearest neighbours of the keyframe ICP: a k-d tree that tracks the moving source, or Open3D's kNN.

:class:`KdTracker` (compiled, :mod:`caelo_graph.kernels.kdtree`) searches only within the eq. 7
threshold d_k, and only the queries whose last answer the triangle inequality cannot prove still
holds; :class:`Open3dIndex` (Open3D's kNN) is the path it replaces and is tested against.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np


#: Leaf size of the compiled k-d tree (:func:`caelo_graph.kernels.kdtree.kd_build`).
KD_LEAF = 16
#: Margin (m) of the tracker's proofs over rounding (~1e-15 m on distances below 1 km).
_TRACK_EPS_M = 1e-9


class Open3dIndex:
    """Nearest-neighbour index over a fixed (M, 3) cloud (Open3D core NNS): the path that
    :class:`KdTracker` replaces (``icp_decaying`` on the numpy path)."""

    def __init__(self, points: np.ndarray) -> None:
        import open3d as o3d

        self._tensor = o3d.core.Tensor
        self._nns = o3d.core.nns.NearestNeighborSearch(self._tensor(np.ascontiguousarray(points)))
        self._nns.knn_index()

    def nearest(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) int64 index and (Q,) float64 squared distance of each query's nearest point."""
        idx, d2 = self._nns.knn_search(self._tensor(np.ascontiguousarray(query)), 1)
        return idx.numpy()[:, 0].astype(np.int64), d2.numpy()[:, 0].astype(np.float64)

    def within(self, query: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) bool: the query's nearest point is closer than ``d`` (squared distance < d * d);
        (Q,) int64: that nearest point (whatever its distance)."""
        idx, d2 = self.nearest(query)
        return d2 < d * d, idx


class KdTracker:
    """Nearest neighbours within a radius of a fixed (M, 3) cloud for one query cloud that moves
    between calls (ICP's transformed source): a compiled k-d tree and
    :func:`caelo_graph.kernels.kdtree.kd_track`. The results are :meth:`Open3dIndex.within`'s: a
    proved answer is what a search gives (the triangle inequality, with a 1e-9 m margin over
    rounding), and a search finds the minimum of Open3D's squared distance bit for bit; only a
    tie of exactly equal distances may differ. docs/design/icp.md says why it is cheaper.
    """

    def __init__(self, points: np.ndarray, n_queries: int, kernels: ModuleType) -> None:
        self._k = kernels
        self._tree = kernels.kd_build(np.ascontiguousarray(points, dtype=np.float64), KD_LEAF)
        self._prev = np.zeros((n_queries, 3))
        self._nearest = np.full(n_queries, -1, np.int64)
        self._others = np.full(n_queries, -np.inf)  # no answer proved: search all at first

    def within(self, query: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) bool: the query's nearest point is closer than ``d``; (Q,) int64: that point where
        kept (-1 elsewhere). ``query``: the (Q, 3) query cloud, moved since the last call."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        if q.shape != self._prev.shape:
            raise ValueError(f"KdTracker: expected {self._prev.shape} queries, got {q.shape}")
        idx = self._k.kd_track(*self._tree, KD_LEAF, q, float(d) * float(d), _TRACK_EPS_M,
                                  self._prev, self._nearest, self._others)
        return idx >= 0, idx


def nn_index(points: np.ndarray, n_queries: int, kernels: ModuleType | None) -> Open3dIndex | KdTracker:
    """:class:`KdTracker` on the compiled path (``kernels``, the kernels package), else
    :class:`Open3dIndex`."""
    if kernels is not None:
        return KdTracker(points, n_queries, kernels)
    return Open3dIndex(points)
