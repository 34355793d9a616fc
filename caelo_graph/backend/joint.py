"""One GTSAM graph over a saved session and a second drive (or a second session): the map's
keyframes held fixed, the drive's own factors, and the inter-session loops between them.

:func:`solve_in_map` builds a :class:`caelo_graph.backend.graph.PoseGraph` (batch LM):

- the map's keyframes are variables held fixed by a tight prior each (``1e-6`` rad / m, the
  graph's default prior): the saved session does not move;
- the drive's frames are variables ``0 .. N-1`` (``N`` = len of its initial poses), joined by
  its own edges as its back end had them (RANSAC, keyframe ICP, predictions, its own loops, all
  with their kinds' kernels) and no prior of their own;
- every inter-session loop ``(m, k, T_m_k, information)`` is a loop factor between map keyframe
  m and drive frame k under the graph's loop kernel (DCS by default: a wrong loop is switched
  off, as loops within a run are).

Poses are (4, 4) float64; the map's are ``T_map_m`` (its LiDAR frame of the first frame), the
drive's initial ones are in the map frame already (its own poses moved by the first fix).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from caelo_graph.config import BackendConfig
from caelo_graph.types import Edge


@dataclass(frozen=True)
class InterSessionLoop:
    """A verified pair between map keyframe ``map_index`` (its frame index in the session) and
    drive frame ``frame``: ``T_m_k`` (4, 4) the drive's sensor in the map keyframe's, and its
    (6, 6) information (GTSAM order)."""

    map_index: int
    frame: int
    T_m_k: np.ndarray
    information: np.ndarray


@dataclass(frozen=True)
class JointSolution:
    """poses: (N, 4, 4) the drive's frames in the map frame; loop_weights: (L,) the loop
    kernel's weight of each inter-session loop at the solution (1: in full, ~0: switched off)."""

    poses: np.ndarray
    loop_weights: np.ndarray


def solve_in_map(map_poses: dict[int, np.ndarray], initial: np.ndarray, edges: Sequence[Edge],
                 loops: Sequence[InterSessionLoop], cfg: BackendConfig) -> JointSolution:
    """The drive's frames in the map frame from one graph (see the module docstring).

    map_poses: ``{map frame index: T_map_m}`` of the map keyframes that the loops name (the
    others change nothing); initial: (N, 4, 4) the drive's poses, map frame; edges: the drive's
    own edges between its frames (``i, j`` in [0, N)); loops: at least one.
    """
    from caelo_graph.backend.graph import PoseGraph

    if not loops:
        raise ValueError("solve_in_map: no inter-session loop to place the drive with")
    T = np.asarray(initial, dtype=np.float64)
    n = len(T)
    graph = PoseGraph(robust_kernel=cfg.robust_kernel, robust_k=cfg.robust_k, solver="batch",
                      loop_kernel=cfg.loop_kernel, loop_kernel_k=cfg.loop_kernel_k)
    for k in range(n):
        graph.add_pose(k, T[k])
    key_of: dict[int, int] = {}
    for m in sorted({lp.map_index for lp in loops}):
        key_of[m] = n + len(key_of)
        graph.add_pose(key_of[m], map_poses[m])
        graph.add_prior(key_of[m], map_poses[m])
    for e in edges:
        graph.add_edge_obj(e)
    for lp in loops:
        graph.add_loop(key_of[lp.map_index], lp.frame, lp.T_m_k, lp.information)
    poses = graph.optimize()[:n]
    return JointSolution(poses, graph.loop_weights())


def keyframe_chain(poses: np.ndarray, rot_sigma_rad: float = 1e-3, trans_sigma_m: float = 1e-2) -> list[Edge]:
    """Between-factors (kind ``icp``: no kernel) between consecutive rows of ``poses`` (K, 4, 4):
    a saved session's keyframes keep their shape in a merge, each step to ``rot_sigma_rad`` /
    ``trans_sigma_m`` (the keyframe ICP's order)."""
    from caelo_graph import se3
    from caelo_graph.frontend.information import information_from_sigmas

    info = information_from_sigmas(rot_sigma_rad, trans_sigma_m)
    return [Edge(k, k + 1, se3.relative(poses[k], poses[k + 1]), info, kind="icp")
            for k in range(len(poses) - 1)]
