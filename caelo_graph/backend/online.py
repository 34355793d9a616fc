"""The iSAM2 keyframe graph during a run (with loop closure): chain factors between keyframes,
loops carried onto keyframes, one update per keyframe.

The odometry (:class:`caelo_graph.pipeline.Odometry`) hands each keyframe k over as it is decided,
with its refined ICP edge and the loops its search accepted; :meth:`OnlineKeyframeGraph.estimate`
is then the online estimate of k. The whole-trajectory graph is still solved when the run ends
(:mod:`caelo_graph.backend.trajectory`).

Covariances are in GTSAM's tangent order ``[rx, ry, rz, tx, ty, tz]``, right perturbations
(``A exp(xi) B = A B exp(Ad(B^-1) xi)``); see docs/design/online.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from caelo_graph import se3
from caelo_graph.backend.graph import LoopFactor, PoseGraph
from caelo_graph.backend.noise import prediction_information
from caelo_graph.config import BackendConfig
from caelo_graph.types import Edge


def chain_covariance(edges: Sequence[Edge], a: int, c: int, weak: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of the composed frame-to-frame edges between frames a and c (either
    order): the sum of each edge's ``inv(information)``, ``weak`` for a failed edge. The adjoints
    between the edges' axes are left out: over a keyframe gap the axes turn by a few degrees."""
    lo, hi = min(a, c), max(a, c)
    return sum((np.linalg.inv(e.information) if e.success and np.any(e.information) else weak)
               for e in edges[lo:hi]) + np.zeros((6, 6))


def carried_loop(
    loop: Edge, m: int, q: int, poses: Sequence[np.ndarray], edges: Sequence[Edge], weak: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A loop (a, f) carried onto the keyframes m (nearest a) and q (nearest f):
    ``T_m_q = T_m_a T_a_f T_f_q`` with the odometry's ``T_m_a`` and ``T_f_q``, and its information.

    The covariance is the loop's carried into q's axes, ``Ad(T_f_q^-1) Sigma Ad(T_f_q^-1)^T``,
    plus :func:`chain_covariance` between a and m and between f and q."""
    T_m_a = se3.relative(poses[m], poses[loop.i])
    T_f_q = se3.relative(poses[loop.j], poses[q])
    Ad = se3.adjoint(se3.inverse(T_f_q))
    cov = (Ad @ np.linalg.inv(loop.information) @ Ad.T + chain_covariance(edges, m, loop.i, weak)
           + chain_covariance(edges, loop.j, q, weak))
    info = np.linalg.inv(0.5 * (cov + cov.T))
    return T_m_a @ loop.T_i_j @ T_f_q, 0.5 * (info + info.T)


class OnlineKeyframeGraph:
    """An iSAM2 :class:`~caelo_graph.backend.graph.PoseGraph` over the keyframes of a run.

    poses: the odometry's frame-to-frame ``T_w_j`` (4, 4), read as keyframes arrive; edges: its
    frame-to-frame edges, ``edges[j - 1] = (j - 1, j)``.
    """

    def __init__(self, cfg: BackendConfig) -> None:
        self.graph = PoseGraph(solver="isam2", relinearize_threshold=cfg.relinearize_threshold,
                               loop_kernel=cfg.loop_kernel, loop_kernel_k=cfg.loop_kernel_k)
        self.weak = np.linalg.inv(prediction_information(cfg))  # covariance of a failed edge

    @property
    def keys(self) -> list[int]:
        """The keyframes in the graph, ascending."""
        return self.graph.keys

    @property
    def loops(self) -> list[LoopFactor]:
        """The loop factors added so far."""
        return self.graph.loops

    def estimate(self, k: int) -> np.ndarray:
        """(4, 4) ``T_w_k`` of keyframe k in the current iSAM2 estimate."""
        return self.graph.estimate(k)

    def add_keyframe(self, k: int, poses: Sequence[np.ndarray], edges: Sequence[Edge],
                     refined: Edge | None, loops: Sequence[Edge]) -> None:
        """Keyframe k joins with its chain factor from the keyframe before it (``refined``, the
        ICP edge into k, where it starts there; else the composed frame-to-frame edges with
        :func:`chain_covariance`), then its accepted ``loops``; then one iSAM2 update."""
        g = self.graph
        if not g.keys:
            g.add_pose(k, poses[k])
            g.add_prior(k, poses[k])
        else:
            k0 = max(key for key in g.keys if key < k)
            if refined is not None and refined.i == k0:
                T, info = refined.T_i_j, refined.information
            else:
                T, info = se3.relative(poses[k0], poses[k]), np.linalg.inv(chain_covariance(edges, k0, k, self.weak))
            g.add_pose(k, g.estimate(k0) @ T)
            g.add_edge(k0, k, T, 0.5 * (info + info.T), robust=False)
        for e in loops:
            self._add_loop(e, poses, edges)
        g.push()

    def _add_loop(self, e: Edge, poses: Sequence[np.ndarray], edges: Sequence[Edge]) -> None:
        """A loop (a, f) between keyframes as it is; else between the keyframes nearest a and f
        (:func:`carried_loop`). Skipped where f is not registered yet, no keyframe is at or
        before a, or both ends fall on one keyframe."""
        keys = self.graph.keys
        if e.j > len(poses) - 1 or not any(key <= e.i for key in keys):
            return
        m = min(keys, key=lambda key: (abs(key - e.i), key))
        q = min(keys, key=lambda key: (abs(key - e.j), -key))
        if m == q:
            return
        if (m, q) == (e.i, e.j):
            self.graph.add_loop(m, q, e.T_i_j, e.information)
            return
        self.graph.add_loop(m, q, *carried_loop(e, m, q, poses, edges, self.weak))
