"""EIP ICP with the eq. 7 decaying threshold (caelo_graph.frontend.icp), its voxel grids, k-d tree
and normals (frontend.voxels, frontend.kdtree, frontend.normals)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import RegistrationConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.icp import icp_decaying, refine_keyframe_edge, threshold_schedule
from caelo_graph.frontend.voxels import extract_ground, voxel_centroids, voxel_downsample
from oracles.neighbours import nearest_brute


def _pose_error(A, B):
    E = se3.relative(A, B)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(se3.rotation_angle(E[:3, :3])))


def _scene(rng, n=6000):
    """A street-like cloud: ground, two walls, a few boxes and poles (metres, LiDAR frame)."""
    parts = []
    g = rng.uniform([-30, -15], [30, 15], size=(n // 3, 2))
    parts.append(np.c_[g, np.full(len(g), -1.73)])
    for y in (-8.0, 9.0):
        w = rng.uniform([-30, -1.73], [30, 4.0], size=(n // 6, 2))
        parts.append(np.c_[w[:, 0], np.full(len(w), y) + 0.3 * np.sin(w[:, 0] / 3), w[:, 1]])
    for cx, cy in ((5, 3), (-10, -4), (15, -2), (-4, 5)):
        b = rng.uniform(-1, 1, size=(n // 24, 3)) * [1.0, 1.5, 1.2]
        face = rng.integers(0, 3, len(b))
        b[np.arange(len(b)), face] = np.sign(b[np.arange(len(b)), face])
        parts.append(b + [cx, cy, -0.5])
    pts = np.concatenate(parts)
    return pts + rng.normal(scale=0.005, size=pts.shape)


def test_threshold_schedule_is_eq7():
    cfg = RegistrationConfig()
    d = threshold_schedule(cfg)
    assert d.shape == (50,)
    # eq. 7 with the 0.1 m floor: 1.0 * 0.9^k until it would drop below 0.1 m (k = 22).
    np.testing.assert_allclose(d, np.maximum(1.0 * 0.9 ** np.arange(50), 0.1))
    assert d[21] > 0.1 and np.all(d[22:] == 0.1)
    d2 = threshold_schedule(
        RegistrationConfig(initial_threshold_m=2.0, decay=0.5, max_iterations=4, min_threshold_m=0.0)
    )
    np.testing.assert_allclose(d2, [2.0, 1.0, 0.5, 0.25])
    with pytest.raises(GeometryError):
        threshold_schedule(RegistrationConfig(decay=1.5))


@pytest.mark.parametrize("metric", ["plane", "point"])
def test_icp_converges_on_synthetic_known_transform(metric):
    rng = np.random.default_rng(0)
    tgt = _scene(rng)
    T_true = se3.make_pose(se3.so3_exp([0.005, -0.004, 0.03]), [0.8, 0.15, 0.02])  # T_tgt_src
    T_init = T_true @ se3.exp(np.r_[np.radians([0.3, -0.3, 1.5]), [0.3, -0.2, 0.1]])
    cfg = RegistrationConfig(use_ground_planes=False, metric=metric)
    # Same points in both clouds (exact correspondences exist): the known answer, tightly.
    src = se3.transform_points(se3.inverse(T_true), tgt)
    res = icp_decaying(src, tgt, T_init, cfg)
    dt, dr = _pose_error(T_true, res.T)
    assert dt < 1e-3 and dr < 5e-3, (metric, dt, dr)
    # Independent samples of the same surfaces: point-to-plane stays accurate.
    src = se3.transform_points(se3.inverse(T_true), _scene(np.random.default_rng(1)))
    res = icp_decaying(src, tgt, T_init, cfg)
    dt, dr = _pose_error(T_true, res.T)
    tol = (0.02, 0.05) if metric == "plane" else (0.05, 0.2)
    assert dt < tol[0] and dr < tol[1], (metric, dt, dr)
    # The thresholds used are a prefix of the eq. 7 schedule.
    np.testing.assert_allclose(res.thresholds, threshold_schedule(cfg)[: res.iterations])
    assert 0 < res.iterations <= 50
    d_init = _pose_error(T_true, T_init)
    assert dt < 0.1 * d_init[0]


def test_refine_edge_with_ground_planes_and_information():
    rng = np.random.default_rng(2)
    tgt = _scene(rng)
    T_true = se3.make_pose(se3.so3_exp([0.0, 0.0, 0.02]), [1.0, 0.0, 0.0])
    src = se3.transform_points(se3.inverse(T_true), _scene(np.random.default_rng(3)))
    T_init = T_true @ se3.exp(np.r_[np.radians([0.5, 0.5, 1.0]), [0.3, 0.2, 0.15]])
    cfg = RegistrationConfig(use_ground_planes=True, ground_voxel_m=0.5)
    e = refine_keyframe_edge(
        src, tgt, T_init, cfg, extract_ground(src), extract_ground(tgt), i=4, j=9
    )
    assert e is not None and e.kind == "icp" and (e.i, e.j) == (4, 9) and e.success
    dt, dr = _pose_error(T_true, e.T_i_j)
    assert dt < 0.02 and dr < 0.05, (dt, dr)
    np.testing.assert_allclose(e.information, e.information.T)
    assert np.all(np.linalg.eigvalsh(e.information) > 0)
    assert 0 < e.inlier_ratio <= 1 and e.iterations > 0


def test_large_correction_is_rejected(caplog):
    rng = np.random.default_rng(4)
    tgt = _scene(rng)
    T_true = se3.make_pose(np.eye(3), [0.5, 0.0, 0.0])
    src = se3.transform_points(se3.inverse(T_true), _scene(np.random.default_rng(5)))
    T_init = T_true @ se3.exp(np.r_[np.radians([0.0, 0.0, 2.0]), [0.4, 0.0, 0.0]])
    ok = refine_keyframe_edge(src, tgt, T_init, RegistrationConfig(), i=0, j=1)
    assert ok is not None  # a 2 deg / 0.4 m correction passes the default 10 deg / 5 m gate
    strict = RegistrationConfig(max_correction_deg=1.0, max_correction_m=5.0)
    with caplog.at_level(logging.WARNING, logger="caelo_graph.frontend.icp"):
        assert refine_keyframe_edge(src, tgt, T_init, strict, i=0, j=1) is None
    assert any("rejected" in r.message for r in caplog.records)
    strict_m = RegistrationConfig(max_correction_deg=10.0, max_correction_m=0.1)
    assert refine_keyframe_edge(src, tgt, T_init, strict_m, i=0, j=1) is None


def test_too_few_points_and_bad_input():
    rng = np.random.default_rng(6)
    pts = rng.normal(size=(10, 3))
    assert refine_keyframe_edge(pts, pts, np.eye(4), RegistrationConfig(), i=0, j=1) is None
    empty = np.zeros((0, 3))
    assert (
        refine_keyframe_edge(empty, _scene(rng), np.eye(4), RegistrationConfig(), i=0, j=1) is None
    )
    # Clouds far apart: no correspondence within 1 m.
    far = _scene(rng) + [500.0, 0.0, 0.0]
    assert refine_keyframe_edge(far, _scene(rng), np.eye(4), RegistrationConfig(), i=0, j=1) is None
    with pytest.raises(GeometryError):
        refine_keyframe_edge(pts[:, :2], pts, np.eye(4), RegistrationConfig(), i=0, j=1)
    with pytest.raises(GeometryError):
        refine_keyframe_edge(pts, pts, np.zeros((4, 4)), RegistrationConfig(), i=0, j=1)


# ------------------------------------------------------------------------------------------
# real KITTI: sequence 00, frames 20 -> 21 of the bundled sample (clean ground truth from frame 16 on)
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_pair(sample_pair):
    """Frames 20 and 21 from the bundled sample, and the ground truth T_20_21 (conftest)."""
    return sample_pair


def test_icp_converges_on_real_kitti_pair(kitti_pair):
    tgt_full, src_full, gt = kitti_pair
    tgt = voxel_downsample(tgt_full, 0.25)
    src = voxel_downsample(src_full, 0.25)
    T_init = gt @ se3.exp(np.r_[np.radians([0.5, 0.5, 2.0]), [0.5, -0.3, 0.2]])
    e = refine_keyframe_edge(
        src, tgt, T_init, RegistrationConfig(use_ground_planes=False), i=20, j=21
    )
    assert e is not None
    dt, dr = _pose_error(gt, e.T_i_j)
    assert dt < 0.05 and dr < 0.2, (dt, dr)
    assert np.all(np.linalg.eigvalsh(e.information) > 0)


def _rows(a: np.ndarray) -> np.ndarray:
    """The rows of ``a`` in lexicographic order (to compare point sets bit for bit)."""
    return a[np.lexsort(a.T[::-1])]


@pytest.mark.parametrize("voxel_m", [0.05, 0.2, 0.5, 1.0 / 3.0, 7.0])
def test_voxel_centroids_are_open3d_points_bit_for_bit(voxel_m):
    """The numpy voxel grid of the ground extraction gives Open3D's ``voxel_down_sample`` points,
    bit for bit (same grid, same sums and divisions), sorted by voxel index instead of Open3D's
    hash-map order; points on voxel faces and repeated points included."""
    rng = np.random.default_rng(int(voxel_m * 1000))
    for trial in range(12):
        n = int(rng.integers(1, 4000))
        pts = rng.normal(size=(n, 3)) * rng.uniform(0.1, 60.0, 3) + rng.uniform(-500, 500, 3)
        if trial % 3 == 0:  # on the faces of the voxel grid
            pts = np.round(pts / voxel_m) * voxel_m
        if trial % 4 == 0:  # repeated points
            pts = np.concatenate([pts, pts[: n // 2]])
        got = voxel_centroids(pts, voxel_m)
        ref = voxel_downsample(pts, voxel_m)
        assert got.shape == ref.shape and got.dtype == np.float64
        np.testing.assert_array_equal(_rows(got), _rows(ref))
        # Sorted by voxel index (i, j, k) of Open3D's grid.
        ijk = np.floor((got - (pts.min(axis=0) - voxel_m * 0.5)) / voxel_m).astype(np.int64)
        np.testing.assert_array_equal(ijk, _rows(ijk))
        assert len(np.unique(ijk, axis=0)) == len(ijk)


def test_voxel_centroids_edge_cases():
    assert voxel_centroids(np.zeros((0, 3)), 0.5).shape == (0, 3)
    np.testing.assert_array_equal(voxel_centroids(np.array([[1.0, -2.0, 3.0]]), 0.5), [[1.0, -2.0, 3.0]])
    frozen = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    frozen.setflags(write=False)  # read-only float32 input is fine
    np.testing.assert_array_equal(_rows(voxel_centroids(frozen, 0.3)), _rows(voxel_downsample(frozen, 0.3)))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(GeometryError):
            voxel_centroids(np.ones((3, 3)), bad)
    wide = np.array([[0.0, 0.0, 0.0], [1e6, 0.0, 0.0]])  # more voxels than Open3D's grid indexes
    for f in (voxel_centroids, voxel_downsample):
        with pytest.raises(GeometryError, match="voxel grid"):
            f(wide, 1e-4)
    with pytest.raises(GeometryError):
        voxel_centroids(np.array([[0.0, np.nan, 0.0]]), 0.5)
    # A grid of more than 2^63 voxels in all (one int64 key no longer fits): the same points.
    rng = np.random.default_rng(5)
    sparse = np.concatenate([rng.uniform(-5e5, 5e5, size=(200, 3)), rng.normal(size=(300, 3)) * 1e-3])
    got = voxel_centroids(sparse, 1e-3)
    np.testing.assert_array_equal(_rows(got), _rows(voxel_downsample(sparse, 1e-3)))
    ijk = np.floor((got - (sparse.min(axis=0) - 0.5e-3)) / 1e-3).astype(np.int64)
    np.testing.assert_array_equal(ijk, _rows(ijk))


def test_extract_ground_is_open3d_ground_on_a_kitti_scan(sample_scan):
    """extract_ground (numpy) = Open3D's voxel grid of the same ground points, as a set."""
    from caelo_graph.frontend.projection import in_range

    pts = np.asarray(sample_scan.points, dtype=np.float64)
    cfg = RegistrationConfig()
    ground = extract_ground(sample_scan.points, cfg.ground_voxel_m, cfg.ground_z_max_m)
    keep = in_range(pts) & (pts[:, 2] < cfg.ground_z_max_m)
    ref = voxel_downsample(pts[keep], cfg.ground_voxel_m)
    assert len(ground) > 1000
    np.testing.assert_array_equal(_rows(ground), _rows(ref))


# ------------------------------------------------------------------------------------------
# the compiled ICP path (k-d tracker + fused normal equations) against its numpy / Open3D oracle
# ------------------------------------------------------------------------------------------


def kernels_package():
    """The compiled path (:mod:`caelo_graph.kernels`), imported only by the tests that skip without numba."""
    from caelo_graph import kernels

    return kernels


def test_kd_tracker_is_the_bounded_nearest_neighbour():
    """KdTracker over a query cloud that moves between calls (large jumps, small steps, a
    standstill) and shrinking or growing radii = brute force, query by query; its proofs skip
    searches without changing an answer."""
    pytest.importorskip("numba")
    from caelo_graph import kernels
    from caelo_graph.frontend.kdtree import KdTracker

    rng = np.random.default_rng(7)
    tree_pts = _scene(rng, 3000)
    query = tree_pts[::3] + rng.normal(scale=0.03, size=tree_pts[::3].shape)
    tracker = KdTracker(tree_pts, len(query), kernels)
    u = np.r_[np.radians([0.5, -0.5, 3.0]), [0.6, -0.4, 0.1]]
    # (radius m, pose T = exp(s u)): jumps, small steps, standstills, a jump back out.
    steps = [(1.0, 1.0), (0.9, 0.3), (0.81, 0.1), (0.5, 0.1), (0.5, 0.0999), (0.1, 0.05),
             (0.1, 0.05), (0.7, 0.02), (0.05, 0.0), (0.05, 0.0), (2.0, 0.6), (0.3, 0.001)]
    unkept = 0
    for d, s in steps:
        moved = se3.transform_points(se3.exp(s * u), query)
        keep, idx = tracker.within(moved, d)
        ref, _ = nearest_brute(tree_pts, moved, d)
        assert np.any(ref >= 0), d
        unkept += int(np.count_nonzero(ref < 0))
        np.testing.assert_array_equal(keep, ref >= 0)
        np.testing.assert_array_equal(idx, ref)
    assert unkept > 100
    with pytest.raises(ValueError):
        tracker.within(moved[:10], 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("metric", ["plane", "point"])
def test_compiled_icp_equals_the_open3d_path_on_a_real_kitti_pair(kitti_pair, metric):
    """icp_decaying's compiled path (default) against the numpy / Open3D path it replaces
    (``kernels=None``: Open3D's kNN and _gn_step) on KITTI 00 frames 20 -> 21 with ground
    planes: the same iterations, thresholds and correspondences (bit for bit), T to rounding."""
    pytest.importorskip("numba")
    tgt_full, src_full, gt = kitti_pair
    tgt, src = voxel_downsample(tgt_full, 0.2), voxel_downsample(src_full, 0.2)
    cfg = RegistrationConfig(metric=metric)
    g_src, g_tgt = extract_ground(src_full), extract_ground(tgt_full)
    T_init = gt @ se3.exp(np.r_[np.radians([0.5, 0.5, 2.0]), [0.5, -0.3, 0.2]])
    for grounds in ((g_src, g_tgt), (None, None)):
        ref = icp_decaying(src, tgt, T_init, cfg, *grounds, kernels=None)
        new = icp_decaying(src, tgt, T_init, cfg, *grounds, kernels=kernels_package())
        assert ref.iterations > 10
        assert new.iterations == ref.iterations
        np.testing.assert_array_equal(new.thresholds, ref.thresholds)
        np.testing.assert_array_equal(new.src_corr, ref.src_corr)
        np.testing.assert_array_equal(new.tgt_corr, ref.tgt_corr)
        np.testing.assert_allclose(new.T, ref.T, rtol=0, atol=1e-9)
        assert new.rms_m == pytest.approx(ref.rms_m, rel=1e-9)
        assert _pose_error(gt, new.T)[0] < 0.1


# ------------------------------------------------------------------------------------------
# the compiled normals (frontend.normals.estimate_normals) against Open3D's estimate_normals
# ------------------------------------------------------------------------------------------


def _assert_open3d_normals(pts, radius_m):
    """The kernel's normals = Open3D's (``kernels=None``): same shape, within 1e-9 everywhere
    and bit for bit on all but a few rows (ties of exactly equal distances aside, none expected),
    the same rows at the default (0, 0, 1) of fewer than 3 neighbours."""
    from caelo_graph.frontend.normals import estimate_normals

    ref = estimate_normals(pts, radius_m, None)
    new = estimate_normals(pts, radius_m, kernels_package())
    assert new.shape == ref.shape == (len(pts), 3) and new.dtype == np.float64
    assert float(np.abs(new - ref).max(initial=0.0)) <= 1e-9
    assert np.count_nonzero(np.any(new != ref, axis=1)) <= len(pts) // 1000
    default = np.all(ref == [0.0, 0.0, 1.0], axis=1)
    np.testing.assert_array_equal(np.all(new == [0.0, 0.0, 1.0], axis=1), default)
    assert np.all(new[:, 2] >= 0) and np.allclose(np.linalg.norm(new, axis=1), 1.0)
    return ref, new


def test_compiled_normals_are_open3d_normals_on_a_real_kitti_scan(sample_scan):
    """estimate_normals' kernel against Open3D on the clouds icp_decaying gives it (EIP-like
    0.2 m voxel clouds at NORMAL_RADIUS_M, the ground at 3 ground voxels), raw millimetre points,
    repeated points (shuffled), and clouds too small to have 3 neighbours."""
    pytest.importorskip("numba")
    from caelo_graph.frontend.normals import NORMAL_RADIUS_M

    pts = np.asarray(sample_scan.points, dtype=np.float64)
    cfg = RegistrationConfig()
    eips = voxel_downsample(pts, 0.2)
    ground = extract_ground(sample_scan.points, cfg.ground_voxel_m, cfg.ground_z_max_m)
    assert len(eips) > 20000 and len(ground) > 3000
    ref, _ = _assert_open3d_normals(eips, NORMAL_RADIUS_M)
    assert np.count_nonzero(np.all(ref == [0.0, 0.0, 1.0], axis=1)) > 0  # isolated points occur
    _assert_open3d_normals(ground, 3.0 * cfg.ground_voxel_m)
    _assert_open3d_normals(pts[::5], NORMAL_RADIUS_M)
    rng = np.random.default_rng(3)
    dup = np.concatenate([ground, ground[: len(ground) // 2], ground[::7], ground[::7]])
    _assert_open3d_normals(dup[rng.permutation(len(dup))], 3.0 * cfg.ground_voxel_m)
    for tiny in (ground[:1], ground[:2], np.array([[0, 0, 0], [0.1, 0, 0], [5, 5, 5.0], [5, 5.2, 5]]),
                 np.array([[0, 0, 0], [0.1, 0, 0], [0.3, 0, 0]]), np.ones((25, 3))):
        _assert_open3d_normals(tiny, NORMAL_RADIUS_M)
    _assert_open3d_normals(np.c_[rng.uniform(-5, 5, (2000, 2)), np.zeros(2000)], NORMAL_RADIUS_M)


def test_icp_with_compiled_normals_equals_icp_with_open3d_normals(kitti_pair, monkeypatch):
    """icp_decaying (default path, with ground planes) gives the same result, bit for bit, with
    the kernel's normals as with Open3D's."""
    pytest.importorskip("numba")
    from caelo_graph.frontend import icp as registration

    tgt_full, src_full, gt = kitti_pair
    tgt, src = voxel_downsample(tgt_full, 0.2), voxel_downsample(src_full, 0.2)
    cfg = RegistrationConfig()
    grounds = extract_ground(src_full), extract_ground(tgt_full)
    T_init = gt @ se3.exp(np.r_[np.radians([0.5, 0.5, 2.0]), [0.5, -0.3, 0.2]])
    new = icp_decaying(src, tgt, T_init, cfg, *grounds)
    plain = registration.estimate_normals
    monkeypatch.setattr(registration, "estimate_normals",
                        lambda p, r, kernels=None: plain(p, r, None))
    ref = icp_decaying(src, tgt, T_init, cfg, *grounds)
    assert ref.iterations > 10 and new.iterations == ref.iterations
    np.testing.assert_array_equal(new.T, ref.T)
    np.testing.assert_array_equal(new.src_corr, ref.src_corr)
    np.testing.assert_array_equal(new.tgt_corr, ref.tgt_corr)
