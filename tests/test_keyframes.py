"""Keyframes by matching-pair transfer (eq. 6), caelo_graph.frontend.keyframes."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph.config import KeyframeConfig
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.frontend.keyframes import KeyframeSelector, select_keyframes
from caelo_graph.types import Edge


def _edge(m: int, pairs, success: bool = True) -> Edge:
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return Edge(m, m + 1, np.eye(4), np.eye(6), inlier_pairs=p, success=success)


def _streamed(edges, n, cfg):
    sel = KeyframeSelector(cfg)
    returned = []
    for e in edges:
        k = sel.push(e)
        if k is not None:
            returned.append(k)
    return sel.finish(n), returned, sel


def test_known_transfer_chain():
    edges = [
        _edge(0, [(0, 0), (1, 1)]),  # S in 1 = {0, 1}
        _edge(1, [(0, 5), (1, 6), (4, 9)]),  # S in 2 = {5, 6}
        _edge(2, [(5, 2), (8, 3)]),  # S in 3 = {2}
        _edge(3, [(7, 0)]),  # 2 not a first element: transfer into 4 fails -> keyframe 3
        _edge(4, [(0, 1)]),  # from 3: S in 4 = {0}, S in 5 = {1}
        _edge(5, [(1, 4)]),  # S in 6 = {4}: alive at the last frame
    ]
    cfg = KeyframeConfig()
    assert select_keyframes(edges, 7, cfg) == [0, 3, 6]
    kfs, returned, _ = _streamed(edges, 7, cfg)
    assert kfs == [0, 3, 6] and returned == [3]


def test_gap_cap_is_honoured():
    n = 50
    edges = [_edge(m, [(0, 0), (1, 1)]) for m in range(n - 1)]  # the set never dies
    assert select_keyframes(edges, n, KeyframeConfig(max_gap=20)) == [0, 20, 40, 49]
    assert select_keyframes(edges, n, KeyframeConfig(max_gap=7))[:3] == [0, 7, 14]
    kfs, returned, _ = _streamed(edges, n, KeyframeConfig(max_gap=20))
    assert kfs == [0, 20, 40, 49] and returned == [20, 40]


def test_failed_edge_breaks_transfer():
    n = 10
    edges = [_edge(m, [(0, 0)]) for m in range(n - 1)]
    edges[4] = _edge(4, [(0, 0)], success=False)  # inlier pairs of a failed edge are ignored
    # Transfer into 5 fails at 4 -> keyframe 4; the failed edge cannot start a set -> keyframe 5.
    assert select_keyframes(edges, n, KeyframeConfig()) == [0, 4, 5, 9]
    kfs, returned, sel = _streamed(edges, n, KeyframeConfig())
    assert kfs == [0, 4, 5, 9]
    assert returned == [5]  # one push decided both; the list has them all
    assert sel.keyframes == [0, 4, 5]


def test_min_gap():
    n = 8
    edges = [_edge(m, [(0, 0)]) for m in range(n - 1)]
    edges[1] = _edge(1, [(3, 3)])  # dies into 2 -> "frame 1", but min_gap 3 -> keyframe 3
    # min_gap 1: keyframe 1; from 1, S in 2 = {3}, which edge (2, 3) drops -> keyframe 2.
    assert select_keyframes(edges, n, KeyframeConfig(min_gap=1)) == [0, 1, 2, 7]
    assert select_keyframes(edges, n, KeyframeConfig(min_gap=3)) == [0, 3, 7]
    assert _streamed(edges, n, KeyframeConfig(min_gap=3))[0] == [0, 3, 7]


def test_single_frame_and_bad_input():
    assert select_keyframes([], 1, KeyframeConfig()) == [0]
    assert KeyframeSelector(KeyframeConfig()).finish(1) == [0]
    with pytest.raises(GeometryError):
        select_keyframes([_edge(0, [(0, 0)])], 3, KeyframeConfig())
    with pytest.raises(GeometryError):
        select_keyframes([_edge(0, [(0, 0)]), _edge(2, [(0, 0)])], 3, KeyframeConfig())
    sel = KeyframeSelector(KeyframeConfig())
    sel.push(_edge(0, [(0, 0)]))
    with pytest.raises(GeometryError):
        sel.push(_edge(2, [(0, 0)]))
    with pytest.raises(ConfigError):
        KeyframeSelector(KeyframeConfig(min_gap=0))
    with pytest.raises(ConfigError):
        select_keyframes([], 1, KeyframeConfig(min_gap=5, max_gap=3))


@pytest.mark.parametrize("min_gap,max_gap", [(1, 20), (1, 4), (2, 6), (3, 3)])
def test_incremental_equals_batch_on_random_edges(min_gap, max_gap):
    rng = np.random.default_rng(min_gap * 100 + max_gap)
    cfg = KeyframeConfig(min_gap=min_gap, max_gap=max_gap)
    for _ in range(30):
        n = int(rng.integers(1, 60))
        edges = []
        for m in range(n - 1):
            k = int(rng.integers(0, 6))
            pairs = rng.integers(0, 8, size=(k, 2))
            edges.append(_edge(m, pairs, success=bool(rng.random() > 0.1)))
        batch = select_keyframes(edges, n, cfg)
        stream, _, _ = _streamed(edges, n, cfg)
        assert stream == batch
        gaps = np.diff(batch)
        assert batch[0] == 0 and batch[-1] == n - 1
        assert np.all(gaps <= max_gap)
        assert np.all(gaps[:-1] >= min_gap)  # the final gap may be cut short by the run's end
