"""Descriptor matching, RANSAC and frame-to-frame edges (caelo_graph.frontend.matching)."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import MatchingConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.matching import (
    RANSAC_BATCH,
    _degenerate,
    estimate_rigid,
    match_descriptors,
    match_frames,
    ransac_rigid,
    required_iterations,
)
from caelo_graph.types import Descriptors, Keypoints


def _pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    E = se3.relative(A, B)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(se3.rotation_angle(E[:3, :3])))


def _pairs_with_outliers(rng, n, outlier_frac, T, noise=0.02):
    """src (n,3) in a 60 m box, tgt = T src + noise, a fraction replaced by random points."""
    src = rng.uniform([-30, -30, -2], [30, 30, 5], size=(n, 3))
    tgt = se3.transform_points(T, src) + rng.normal(scale=noise, size=(n, 3))
    n_out = round(outlier_frac * n)
    out = rng.permutation(n)[:n_out]
    tgt[out] = rng.uniform([-30, -30, -2], [30, 30, 5], size=(n_out, 3))
    truth = np.ones(n, dtype=bool)
    truth[out] = False
    return src, tgt, truth


def test_estimate_rigid_recovers_known_transform():
    rng = np.random.default_rng(1)
    T = se3.random_pose(rng, rot_scale=0.5, trans_scale=3.0)
    src = rng.normal(scale=5.0, size=(50, 3))
    tgt = se3.transform_points(T, src)
    np.testing.assert_allclose(estimate_rigid(src, tgt), T, atol=1e-9)
    # Zero-weighted garbage pairs do not matter.
    tgt2 = tgt.copy()
    tgt2[:10] += 100.0
    w = np.ones(50)
    w[:10] = 0.0
    np.testing.assert_allclose(estimate_rigid(src, tgt2, w), T, atol=1e-9)


def test_estimate_rigid_bad_input():
    with pytest.raises(GeometryError):
        estimate_rigid(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(GeometryError):
        estimate_rigid(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(GeometryError):
        ransac_rigid(np.zeros((5, 2)), np.zeros((5, 2)), np.random.default_rng(0))


def test_ransac_recovers_transform_under_half_outliers():
    rng = np.random.default_rng(2)
    T = se3.make_pose(se3.so3_exp([0.02, -0.01, 0.15]), [1.2, -0.3, 0.05])
    src, tgt, truth = _pairs_with_outliers(rng, 600, 0.5, T)
    res = ransac_rigid(src, tgt, np.random.default_rng(0))
    dt, dr = _pose_error(T, res.T)
    assert dt < 0.02 and dr < 0.05, (dt, dr)
    # All true inliers found; only outliers that land within 1 m by chance are extra.
    assert np.all(res.inlier_mask[truth])
    assert np.count_nonzero(res.inlier_mask & ~truth) <= 5
    assert 100 <= res.iterations <= 10000


def test_ransac_is_deterministic_with_seed():
    rng = np.random.default_rng(3)
    T = se3.random_pose(rng, rot_scale=0.1, trans_scale=1.0)
    src, tgt, _ = _pairs_with_outliers(rng, 300, 0.6, T, noise=0.1)
    a = ransac_rigid(src, tgt, np.random.default_rng(7))
    b = ransac_rigid(src, tgt, np.random.default_rng(7))
    np.testing.assert_array_equal(a.T, b.T)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    assert a.iterations == b.iterations


def test_ransac_early_stop_falls_with_inlier_ratio():
    rng = np.random.default_rng(4)
    T = se3.make_pose(se3.so3_exp([0.0, 0.0, 0.1]), [0.8, 0.0, 0.0])
    iters = {}
    for frac_in in (0.25, 0.4, 0.6, 0.95):
        src, tgt, _ = _pairs_with_outliers(rng, 800, 1.0 - frac_in, T)
        res = ransac_rigid(src, tgt, np.random.default_rng(0))
        iters[frac_in] = res.iterations
        # The count honours the stated criterion: at least the bound at the final ratio (the
        # best ratio during the search can only be lower), never below the minimum.
        bound = required_iterations(res.n_inliers / len(src), 0.999)
        assert res.iterations >= min(max(100, np.floor(bound)), 10000)
    assert iters[0.25] > iters[0.4] > iters[0.6] >= iters[0.95] == 100, iters
    # w = 0.25: N = log(0.001) / log(1 - 0.25^3) ~ 439 -> a few hundred, far below the cap.
    assert iters[0.25] < 2000


def _sequential_ransac(src, tgt, rng, threshold_m, min_iterations, max_iterations, confidence):
    """The stated RANSAC, one hypothesis at a time: (best T or None, hypotheses drawn). Samples are
    drawn as ransac_rigid draws them (RANSAC_BATCH rows of 3 a call), so both see the same ones."""
    P, best, best_T, n, stop_at = len(src), 0, None, 0, float(max_iterations)
    while n < max_iterations:
        for sample in rng.integers(0, P, size=(min(RANSAC_BATCH, max_iterations - n), 3)):
            n += 1
            s3, t3 = src[sample][None], tgt[sample][None]
            if not (_degenerate(s3)[0] or _degenerate(t3)[0]):
                T = se3.kabsch(s3, t3)[0]
                count = int(np.sum(np.sum((se3.transform_points(T, src) - tgt) ** 2, axis=1) < threshold_m**2))
                if count > best:
                    best, best_T = count, T
                    need = required_iterations(best / P, confidence)
                    stop_at = max(float(min_iterations), min(float(max_iterations), need))
            if n >= stop_at:
                return best_T, n
    return best_T, n


@pytest.mark.parametrize(
    ("frac_in", "min_iterations", "max_iterations", "repeated"),
    [(0.9, 1, 10000, 0), (0.35, 1, 10000, 0), (0.3, 100, 250, 0), (0.5, 1, 10000, 120), (0.6, 1, 500, 199)],
)
def test_ransac_count_and_model_are_the_sequential_ransacs(frac_in, min_iterations, max_iterations, repeated):
    """Batched scoring with the rule applied hypothesis by hypothesis gives the sequential RANSAC's
    count, to the hypothesis (stops inside the first and the second batch, a last batch cut short at
    max_iterations, many degenerate samples, only degenerate ones), and its winning model (with no
    refit, T is the winning hypothesis)."""
    rng = np.random.default_rng(11)
    T_true = se3.make_pose(se3.so3_exp([0.02, -0.01, 0.2]), [1.5, -0.3, 0.1])
    src, tgt, _ = _pairs_with_outliers(rng, 200, 1.0 - frac_in, T_true)
    src[:repeated] = src[0]  # samples drawing two of these rows are degenerate
    tgt[:repeated] = tgt[0]
    args = (0.5, min_iterations, max_iterations, 0.999)
    want_T, want_n = _sequential_ransac(src, tgt, np.random.default_rng(3), *args)
    res = ransac_rigid(src, tgt, np.random.default_rng(3), *args, refits=0)
    assert res.iterations == want_n
    np.testing.assert_allclose(res.T, np.eye(4) if want_T is None else want_T, rtol=0, atol=1e-12)


def test_ransac_max_iterations_cap_and_degenerate_input():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(200, 3))
    tgt = rng.normal(size=(200, 3)) * 50.0  # pure outliers
    res = ransac_rigid(src, tgt, np.random.default_rng(0), max_iterations=300)
    assert res.iterations == 300
    # All points on a line: every sample is degenerate, no hypothesis.
    line = np.outer(np.linspace(0, 10, 50), [1.0, 0.0, 0.0])
    res = ransac_rigid(line, line, np.random.default_rng(0), max_iterations=200)
    assert res.n_inliers == 0 and res.iterations == 200
    np.testing.assert_array_equal(res.T, np.eye(4))
    # Fewer than 3 pairs.
    res = ransac_rigid(src[:2], tgt[:2], np.random.default_rng(0))
    assert res.iterations == 0 and res.n_inliers == 0


def test_match_descriptors_one_way_vs_mutual():
    src = np.array([[0.0, 0.0], [0.4, 0.0], [5.0, 5.0]])
    tgt = np.array([[0.1, 0.0], [5.0, 5.2], [9.0, 9.0]])
    one = match_descriptors(src, tgt)
    np.testing.assert_array_equal(one, [[0, 0], [1, 0], [2, 1]])
    mut = match_descriptors(src, tgt, mutual=True)
    # src 1 -> tgt 0, but tgt 0's nearest is src 0: dropped. tgt 2 matches nobody.
    np.testing.assert_array_equal(mut, [[0, 0], [2, 1]])
    assert one.dtype == np.int64 and mut.dtype == np.int64
    assert match_descriptors(np.zeros((0, 2)), tgt).shape == (0, 2)
    with pytest.raises(GeometryError):
        match_descriptors(src, np.zeros((3, 4)))


def test_match_descriptors_agrees_with_brute_force():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(300, 60)).astype(np.float32)
    b = rng.normal(size=(250, 60)).astype(np.float32)
    d = ((a[:, None, :].astype(np.float64) - b[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(match_descriptors(a, b)[:, 1], np.argmin(d, axis=1))


def test_nearest_is_the_argmin_form_bit_for_bit_across_blocks_and_ties():
    """``_nearest`` (argmax of ``q.d - |d|^2/2`` in reused blocks) picks what the former
    ``argmin(|d|^2 - 2 q.d)`` picked, for query counts around the block size, with exact ties
    (repeated data rows) going to the lowest index. BLAS runs one thread here: a threaded GEMM
    may sum a product of another shape (one block against all queries) in another order, which
    changes last bits and so near-ties, whatever the thread count of the machine."""
    from threadpoolctl import threadpool_limits

    from caelo_graph.frontend.matching import _CHUNK, _nearest

    rng = np.random.default_rng(11)
    for n in (1, _CHUNK - 1, _CHUNK, _CHUNK + 1, 3 * _CHUNK + 5):
        data = rng.normal(size=(200, 60)).astype(np.float32).astype(np.float64)
        data[150:] = data[:50]  # rows 150.. tie exactly with rows 0..49
        query = (data[rng.integers(0, 200, n)] + 0.05 * rng.normal(size=(n, 60))).astype(np.float64)
        with threadpool_limits(limits=1, user_api="blas"):
            former = np.argmin(np.einsum("ij,ij->i", data, data)[None, :] - 2.0 * (query @ data.T), axis=1)
            got = _nearest(query, data)
        np.testing.assert_array_equal(got, former)
        assert (got < 150).all()  # a tie never goes to the later copy


def _synthetic_frames(rng, T_i_j, k=400, outlier_frac=0.4):
    """Keypoints/descriptors of frames i, j with known correspondences, shuffled order in j."""
    xyz_j = rng.uniform([-40, -40, -2], [40, 40, 4], size=(k, 3))
    xyz_i = se3.transform_points(T_i_j, xyz_j) + rng.normal(scale=0.05, size=(k, 3))
    desc_i = rng.normal(size=(k, 60)).astype(np.float32)
    desc_j = desc_i + rng.normal(scale=0.05, size=(k, 60)).astype(np.float32)
    n_out = int(outlier_frac * k)
    desc_j[:n_out] = rng.normal(size=(n_out, 60))  # their matches become random
    perm = rng.permutation(k)  # frame j's keypoint order differs from i's
    xyz_j, desc_j = xyz_j[perm], desc_j[perm]
    inv = np.argsort(perm)  # keypoint a of i corresponds to keypoint inv[a] of j

    def kp(x):
        return Keypoints(x, np.zeros((len(x), 2), np.int64), np.ones(len(x), np.float32))

    return kp(xyz_i), Descriptors(desc_i), kp(xyz_j), Descriptors(desc_j), inv, n_out


def test_match_frames_edge_frames_and_pairs():
    rng = np.random.default_rng(8)
    T_i_j = se3.make_pose(se3.so3_exp([0.0, 0.01, 0.05]), [0.9, 0.1, 0.0])
    kp_i, d_i, kp_j, d_j, inv, n_out = _synthetic_frames(rng, T_i_j)
    cfg = MatchingConfig()
    e = match_frames(3, 4, kp_i, d_i, kp_j, d_j, cfg, np.random.default_rng(0))
    assert e.success and e.kind == "ransac" and (e.i, e.j) == (3, 4)
    dt, dr = _pose_error(T_i_j, e.T_i_j)
    assert dt < 0.03 and dr < 0.1, (dt, dr)
    # p_i = T_i_j p_j on the inliers, and the pairs are (index in i, index in j).
    a, b = e.inlier_pairs[:, 0], e.inlier_pairs[:, 1]
    r = se3.transform_points(e.T_i_j, kp_j.xyz[b]) - kp_i.xyz[a]
    assert np.all(np.linalg.norm(r, axis=1) < 1.0)
    good = a >= n_out
    assert np.all(inv[a[good]] == b[good])
    assert np.count_nonzero(good) == len(kp_i) - n_out
    assert abs(e.inlier_ratio - len(a) / len(kp_i)) < 1e-12
    info = e.information
    np.testing.assert_allclose(info, info.T)
    assert np.all(np.linalg.eigvalsh(info) > 0)
    # Same input, same seed: same edge.
    e2 = match_frames(3, 4, kp_i, d_i, kp_j, d_j, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(e.T_i_j, e2.T_i_j)
    np.testing.assert_array_equal(e.inlier_pairs, e2.inlier_pairs)
    np.testing.assert_array_equal(e.information, e2.information)
    assert e.iterations == e2.iterations


def test_match_frames_failure_is_flagged():
    rng = np.random.default_rng(9)
    kp_i, d_i, kp_j, d_j, _, _ = _synthetic_frames(rng, np.eye(4), k=5, outlier_frac=0.0)
    e = match_frames(0, 1, kp_i, d_i, kp_j, d_j, MatchingConfig(min_inliers=8), rng)
    assert not e.success
    np.testing.assert_array_equal(e.T_i_j, np.eye(4))
    np.testing.assert_array_equal(e.information, np.zeros((6, 6)))
    assert e.inlier_pairs.shape == (0, 2)
    # All matches wrong: too few inliers.
    kp_i, d_i, kp_j, d_j, _, _ = _synthetic_frames(rng, np.eye(4), k=200, outlier_frac=1.0)
    xyz_j = rng.uniform(-40, 40, size=(200, 3))
    kp_j = Keypoints(xyz_j, kp_j.pixel, kp_j.score)
    e = match_frames(0, 1, kp_i, d_i, kp_j, d_j, MatchingConfig(min_inliers=30), rng)
    assert not e.success and e.iterations > 0
    with pytest.raises(GeometryError):
        match_frames(0, 1, kp_i, Descriptors(d_i.values[:10]), kp_j, d_j, MatchingConfig(), rng)


def test_robust_refit_beats_plain_refit_on_biased_near_inliers() -> None:
    """Wrong-but-close matches inside the 1 m band (biased one way) pull a plain refit; the
    Cauchy IRLS refit of ransac_rigid stays on the true pose."""
    rng = np.random.default_rng(3)
    T = se3.make_pose(se3.so3_exp(np.array([0.01, -0.02, 0.15])), np.array([0.8, -0.1, 0.05]))
    src = rng.uniform(-30, 30, size=(600, 3))
    tgt = se3.transform_points(T, src) + rng.normal(scale=0.03, size=src.shape)
    near = rng.random(600) < 0.3
    tgt[near] += np.array([0.6, 0.3, 0.0]) + rng.normal(scale=0.1, size=(near.sum(), 3))
    far = rng.random(600) < 0.2
    tgt[far] = rng.uniform(-30, 30, size=(far.sum(), 3))

    def err(res) -> float:
        return float(np.linalg.norm(se3.relative(T, res.T)[:3, 3]))

    plain = ransac_rigid(src, tgt, np.random.default_rng(0))
    robust = ransac_rigid(src, tgt, np.random.default_rng(0), robust_scale_m=0.15)
    assert err(robust) < 0.03 < err(plain)


def test_match_frames_takes_its_sigma_floor_from_its_section() -> None:
    """matching.point_sigma_floor_m scales the RANSAC edge's information as 1 / sigma^2 and
    leaves the pose alone (a near-exact fit: the RMS residual is below both floors)."""
    import dataclasses

    rng = np.random.default_rng(15)
    T = se3.random_pose(rng)
    src = rng.normal(scale=10.0, size=(200, 3))
    tgt = se3.transform_points(T, src) + rng.normal(scale=0.001, size=(200, 3))
    desc = Descriptors(rng.normal(size=(200, 60)).astype(np.float32))

    def kp(xyz: np.ndarray) -> Keypoints:
        return Keypoints(xyz, np.zeros((len(xyz), 2), np.int64), np.ones(len(xyz), np.float32))

    def edge(cfg: MatchingConfig):
        return match_frames(0, 1, kp(tgt), desc, kp(src), desc, cfg, np.random.default_rng(0))

    base = edge(MatchingConfig())
    coarse = edge(dataclasses.replace(MatchingConfig(), point_sigma_floor_m=0.5))
    assert base.success and np.array_equal(base.T_i_j, coarse.T_i_j)
    np.testing.assert_allclose(coarse.information, base.information * (0.05 / 0.5) ** 2, rtol=1e-12)
