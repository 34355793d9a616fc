"""The back ends over a finished run (backend/trajectory.py): the refined keyframe chain, the snap,
the dispatch, and the factor graph fed frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.backend.graph import PoseGraph
from caelo_graph.backend.trajectory import (
    apply_backend,
    feed_isam2,
    refined_keyframe_chain,
    smooth_trajectory,
    snap,
)
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import ConfigError
from caelo_graph.frontend.information import information_from_sigmas
from caelo_graph.types import Edge

RNG = np.random.default_rng(7)
INFO = information_from_sigmas(0.01, 0.05)


def drive(n: int) -> np.ndarray:
    """(n, 4, 4) poses of a gently turning drive, 1 m a frame."""
    return np.stack([se3.exp([0, 0, 0.01 * k, k, 0.1 * np.sin(k), 0]) for k in range(n)])


def icp(i: int, j: int, T: np.ndarray) -> Edge:
    return Edge(i, j, T, INFO, kind="icp")


def test_refined_chain_composes_the_icp_edges_and_keeps_the_chain_where_rejected() -> None:
    f2f = drive(10)
    truth = f2f @ se3.exp([0, 0, 0.002, 0.05, 0, 0])  # the refinement moves every keyframe
    keyframes = [0, 3, 6, 9]
    edges = {3: icp(0, 3, se3.relative(truth[0], truth[3])), 9: icp(6, 9, se3.relative(truth[6], truth[9]))}
    out = refined_keyframe_chain(f2f, keyframes, edges)
    assert sorted(out) == [3, 6, 9]
    np.testing.assert_allclose(out[3], f2f[0] @ edges[3].T_i_j, atol=1e-12)
    # (3, 6) was rejected: the frame-to-frame step carries the refined keyframe 3 on.
    np.testing.assert_allclose(out[6], out[3] @ se3.relative(f2f[3], f2f[6]), atol=1e-12)
    np.testing.assert_allclose(out[9], out[6] @ edges[9].T_i_j, atol=1e-12)


def test_refined_chain_stays_orthonormal_over_drifted_edges() -> None:
    """2,000 keyframe edges each off orthonormal by 1e-9: the refined chain is re-orthonormalised
    where it is composed, so the last keyframe passes check_se3 (composed plainly it does not)."""
    n = 2001
    f2f = np.stack([se3.make_pose(np.eye(3), [k, 0, 0]) for k in range(n)])
    S = np.array([[1.0, 0.3, -0.2], [0.3, -0.5, 0.1], [-0.2, 0.1, 0.7]])
    edges = {}
    for k in range(1, n):
        T = se3.make_pose(se3.so3_exp(RNG.normal(scale=0.05, size=3)) @ (np.eye(3) + 1e-9 * S), [1, 0, 0])
        edges[k] = icp(k - 1, k, T)
    out = refined_keyframe_chain(f2f, list(range(n)), edges)
    assert se3.orthonormality_error(out[n - 1][:3, :3]) <= se3.ORTHONORMAL_TOL
    plain = np.eye(4)
    for k in range(1, n):
        plain = plain @ edges[k].T_i_j
    assert se3.orthonormality_error(plain[:3, :3]) > 1e-7


def test_snap_moves_each_segment_rigidly_with_its_keyframe() -> None:
    f2f = drive(8)
    keyframes = [0, 4, 7]
    refined = {4: f2f[4] @ se3.exp([0, 0, 0.01, 0.2, 0, 0]), 7: f2f[7] @ se3.exp([0, 0, -0.02, 0.3, 0, 0])}
    out = snap(f2f, keyframes, refined)
    np.testing.assert_array_equal(out[:4], f2f[:4])  # frame 0 keeps its pose, and so its segment
    for k0, seg in ((4, range(4, 7)), (7, range(7, 8))):
        move = refined[k0] @ se3.inverse(f2f[k0])
        for f in seg:
            np.testing.assert_allclose(out[f], move @ f2f[f], atol=1e-12)


def test_apply_backend_dispatch_and_its_refusals() -> None:
    cfg = PipelineConfig()
    f2f = drive(6)
    edges = [Edge(k, k + 1, se3.relative(f2f[k], f2f[k + 1]), INFO) for k in range(5)]
    kfe = {5: icp(0, 5, se3.relative(f2f[0], f2f[5]) @ se3.exp([0, 0, 0.01, 0.1, 0, 0]))}
    none = apply_backend("none", f2f, [0, 5], edges, kfe, cfg)
    np.testing.assert_allclose(none[5], f2f[0] @ kfe[5].T_i_j, atol=1e-12)
    backward = apply_backend("backward", f2f, [0, 5], edges, kfe, cfg)
    np.testing.assert_allclose(backward[5], none[5], atol=1e-9)  # the keyframe lands on its refinement
    assert not np.allclose(backward[2], none[2])  # the frames between are bent, not moved rigidly
    graph = apply_backend("graph", f2f, [0, 5], edges, kfe, cfg)
    assert graph.shape == (6, 4, 4) and not np.allclose(graph, f2f)
    np.testing.assert_array_equal(apply_backend("graph", f2f[:1], [0], [], {}, cfg), f2f[:1])
    loop = Edge(0, 5, np.eye(4), INFO, kind="loop")
    with pytest.raises(ConfigError, match="loop closures need the graph"):
        apply_backend("backward", f2f, [0, 5], edges, kfe, cfg, loop_edges=[loop])
    with pytest.raises(ConfigError, match="unknown backend 'nope'"):
        apply_backend("nope", f2f, [0, 5], edges, kfe, cfg)


def test_feed_isam2_is_smooth_trajectorys_loop() -> None:
    truth = np.stack([se3.exp([0, 0, 0.01 * k, k, 0, 0]) for k in range(12)])
    edges = [
        Edge(k, k + 1, se3.relative(truth[k], truth[k + 1]) @ se3.exp(RNG.normal(0, 0.01, 6)), INFO)
        for k in range(11)
    ] + [Edge(0, 8, se3.relative(truth[0], truth[8]), INFO, kind="icp")]
    odom = [np.eye(4)]
    for e in edges[:11]:
        odom.append(odom[-1] @ e.T_i_j)
    odom = np.stack(odom)
    g = PoseGraph(solver="isam2")
    assert list(feed_isam2(g, odom, edges)) == list(range(12))
    np.testing.assert_allclose(
        g.optimize(), smooth_trajectory(odom, edges, solver="isam2", robust_kernel="none"), atol=0,
    )
