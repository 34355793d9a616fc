"""The back ends over a finished run: the frame-to-frame chain and the refined keyframe edges
in, the final trajectory out.

- ``none``: keyframes take the refined chain, the frames between move rigidly with the keyframe
  before them (the "snap" that the paper's Figure 10 shows as a jump);
- ``backward``: the paper's backward pose update (eq. 9-14) over each keyframe segment
  (:mod:`caelo_graph.backend.backward`);
- ``graph``: a GTSAM factor graph over all frames (:func:`smooth_trajectory`: RANSAC and ICP
  between-factors, loops with their own kernel), batch LM or iSAM2 fed frame by frame.

Poses are (N, 4, 4) float64 ``T_w_k``; edges are :class:`caelo_graph.types.Edge`. gtsam is
imported only when the graph back end runs (:mod:`caelo_graph.backend.graph`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import TYPE_CHECKING

import numpy as np

from caelo_graph import se3
from caelo_graph.config import BackendConfig, PipelineConfig
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.types import Edge

if TYPE_CHECKING:
    from caelo_graph.backend.graph import LoopKernel, PoseGraph, RobustKernel, Solver


def refined_keyframe_chain(
    poses_f2f: np.ndarray, keyframes: list[int], keyframe_edges: dict[int, Edge]
) -> dict[int, np.ndarray]:
    """Absolute refined keyframe poses: K_m = K_{m-1} @ T_icp(k_{m-1}, k_m), or the f2f relative
    pose where the refinement was rejected. Frame ``keyframes[0]`` keeps its pose. Each product
    is re-orthonormalised where it has drifted (:func:`caelo_graph.se3.orthonormalise`)."""
    out: dict[int, np.ndarray] = {}
    current = poses_f2f[keyframes[0]]
    for k0, k1 in zip(keyframes, keyframes[1:]):
        rel = keyframe_edges[k1].T_i_j if k1 in keyframe_edges else se3.relative(poses_f2f[k0], poses_f2f[k1])
        current = se3.orthonormalise(current @ rel)
        out[k1] = current
    return out


def graph_edges(
    edges: Sequence[Edge], keyframe_edges: Iterable[Edge], loop_edges: Sequence[Edge], cfg: PipelineConfig
) -> list[Edge]:
    """The factors of the graph back end: the successful RANSAC edges, the refined keyframe edges
    (ICP), a weak prediction factor for each frame pair whose RANSAC failed, and the loops."""
    from caelo_graph.backend.noise import prediction_information

    usable = [e for e in edges if e.success and np.any(e.information)]
    usable += sorted(keyframe_edges, key=lambda e: (e.j, e.i))
    # Frames whose only link is a prediction (RANSAC failed) keep a weak prediction factor.
    weak = prediction_information(cfg.backend)
    usable += [Edge(e.i, e.j, e.T_i_j, weak, kind="prediction", success=False) for e in edges if not e.success]
    return usable + list(loop_edges)


def snap(poses_f2f: np.ndarray, keyframes: list[int], refined: dict[int, np.ndarray]) -> np.ndarray:
    """The ``none`` back end: every frame moves rigidly with the keyframe before it."""
    out = poses_f2f.copy()
    for k0, k1 in zip(keyframes, keyframes[1:]):
        base = refined.get(k0, poses_f2f[k0])
        move = base @ se3.inverse(poses_f2f[k0])
        out[k0:k1] = move @ poses_f2f[k0:k1]
    out[keyframes[-1]:] = refined[keyframes[-1]] @ se3.inverse(poses_f2f[keyframes[-1]]) @ poses_f2f[keyframes[-1]:]
    return out


def apply_backend(
    kind: str,
    poses_f2f: np.ndarray,
    keyframes: list[int],
    edges: list[Edge],
    keyframe_edges: dict[int, Edge],
    cfg: PipelineConfig,
    loop_edges: Sequence[Edge] = (),
) -> np.ndarray:
    """The back end of section 3.4 (``backward``), a factor graph (``graph``) or the snap (``none``).

    ``loop_edges`` (kind "loop", from :mod:`caelo_graph.loops.detector`) join the graph only: the
    other back ends have no place for them (a :class:`ConfigError` when given)."""
    if loop_edges and kind != "graph":
        raise ConfigError(f"loop closures need the graph back end, not '{kind}'")
    if len(poses_f2f) < 2 or len(keyframes) < 2:
        return poses_f2f.copy()
    refined = refined_keyframe_chain(poses_f2f, keyframes, keyframe_edges)
    if kind == "none":
        return snap(poses_f2f, keyframes, refined)
    if kind == "backward":
        from caelo_graph.backend.backward import apply_backward_updates

        return apply_backward_updates(poses_f2f, keyframes, refined, cfg.backend.backward_form)
    if kind == "graph":
        usable = graph_edges(edges, keyframe_edges.values(), loop_edges, cfg)
        return smooth_trajectory(
            poses_f2f, usable, cfg.backend.graph_solver, cfg.backend.robust_kernel, cfg.backend.robust_k,
            relinearize_threshold=cfg.backend.relinearize_threshold,
            loop_kernel=cfg.backend.loop_kernel, loop_kernel_k=cfg.backend.loop_kernel_k,
        )
    raise ConfigError(f"unknown backend '{kind}' (backward, graph or none)")


def smooth_trajectory(
    initial_poses: np.ndarray,
    edges: Sequence[Edge],
    solver: Solver = BackendConfig.graph_solver,  # type: ignore[assignment]
    robust_kernel: RobustKernel = BackendConfig.robust_kernel,  # type: ignore[assignment]
    robust_k: float = BackendConfig.robust_k,
    prior_information: np.ndarray | None = None,
    relinearize_threshold: float = BackendConfig.relinearize_threshold,
    loop_kernel: LoopKernel | None = None,
    loop_kernel_k: float | None = None,
) -> np.ndarray:
    """Smooth a whole trajectory with the factor graph (:class:`caelo_graph.backend.graph.PoseGraph`).

    Args:
        initial_poses: (N, 4, 4) float64 ``T_w_k`` of every frame (the odometry), initial guesses.
            Frame 0's initial pose is also its prior.
        edges: relative-pose measurements between frames in [0, N): frame-to-frame RANSAC edges
            (robust kernel applied), keyframe ICP edges (``kind="icp"``, no kernel), loop closures
            (``kind="loop"``: loop factors with the loop kernel, ``PoseGraph.add_loop``) and
            any other kind (robust). Each edge's ``information`` is used as is.
        solver: ``"batch"`` (Levenberg-Marquardt over everything) or ``"isam2"`` (frames fed one by
            one as they arrive, :func:`feed_isam2`, then iSAM2 updates until it settles).
        robust_kernel, robust_k: see ``PoseGraph`` (default: the pipeline's, no kernel).
        prior_information: (6, 6) information of the prior on frame 0; default very strong.
        relinearize_threshold: iSAM2's, see ``PoseGraph``.
        loop_kernel, loop_kernel_k: the loop factors' kernel, see ``PoseGraph``. ``None``
            (default): ``robust_kernel`` (and ``robust_k``); pass ``cfg.backend.loop_kernel`` /
            ``loop_kernel_k`` (DCS) for robust loop closure. A ``loop_kernel`` without
            ``loop_kernel_k`` gets ``BackendConfig.loop_kernel_k``.

    Returns:
        (N, 4, 4) float64 smoothed poses ``T_w_k``.
    """
    from caelo_graph.backend.graph import PoseGraph

    T = np.asarray(initial_poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise GeometryError(f"smooth_trajectory: initial_poses must be (N, 4, 4), got {T.shape}")
    N = len(T)
    for e in edges:
        bad = [k for k in (e.i, e.j) if not 0 <= int(k) < N]
        if bad:
            raise GeometryError(
                f"smooth_trajectory: edge {e.i} -> {e.j} refers to unknown frame(s) {bad} (N={N})"
            )
    if loop_kernel_k is None:
        loop_kernel_k = robust_k if loop_kernel is None else BackendConfig.loop_kernel_k
    graph = PoseGraph(
        robust_kernel=robust_kernel,
        robust_k=robust_k,
        solver=solver,
        relinearize_threshold=relinearize_threshold,
        loop_kernel=robust_kernel if loop_kernel is None else loop_kernel,
        loop_kernel_k=loop_kernel_k,
    )
    if solver == "batch":
        for k in range(N):
            graph.add_pose(k, T[k])
        graph.add_prior(0, T[0], prior_information)
        for e in edges:
            graph.add_edge_obj(e)
        return graph.optimize()

    for _ in feed_isam2(graph, T, edges, prior_information):
        pass
    return graph.optimize()


def feed_isam2(
    graph: PoseGraph,
    initial_poses: np.ndarray,
    edges: Sequence[Edge],
    prior_information: np.ndarray | None = None,
) -> Iterator[int]:
    """Feed an empty graph frame by frame, as an online odometry would; yields each frame index.

    Frame 0 gets its initial pose and a prior there (``prior_information``, default strong);
    frame k > 0 gets ``estimate(k - 1) @ relative(initial_poses[k - 1], initial_poses[k])`` (the
    odometry's step from the current estimate) as its initial guess. Then every edge whose later
    frame is k joins (``PoseGraph.add_edge_obj``: robust by kind; a loop edge (i, j) is a loop
    factor with the graph's loop kernel, joining when frame ``max(i, j)`` arrives) and one iSAM2
    update runs (``PoseGraph.push``); the generator yields k after that update, so the caller
    can read ``PoseGraph.estimate`` or time the frame. Nothing more is solved after the last
    frame.

    Args:
        graph: a ``PoseGraph`` without poses.
        initial_poses: (N, 4, 4) float64 odometry ``T_w_k``.
        edges: measurements between frames in [0, N).
        prior_information: (6, 6) information of the prior on frame 0.
    """
    T = np.asarray(initial_poses, dtype=np.float64)
    by_last: dict[int, list[Edge]] = {}
    for e in edges:
        by_last.setdefault(max(int(e.i), int(e.j)), []).append(e)
    for k in range(len(T)):
        if k == 0:
            graph.add_pose(0, T[0])
            graph.add_prior(0, T[0], prior_information)
        else:
            graph.add_pose(k, graph.estimate(k - 1) @ se3.relative(T[k - 1], T[k]))
        for e in by_last.get(k, []):
            graph.add_edge_obj(e)
        graph.push()
        yield k
