"""se3: group laws on random elements, exp/log, the paper's XYZ Euler convention, validation,
re-orthonormalisation of chained poses, the adjoint; Kabsch, the geodesic angle and the point
Jacobian against reference forms written out, and the callers that use them (matching, evaluation,
ICP, information)."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.errors import GeometryError

RNG = np.random.default_rng(42)
RNG2 = np.random.default_rng(15)
POSES = [se3.random_pose(RNG) for _ in range(50)]


def test_inverse_round_trip_and_stack() -> None:
    stack = np.stack(POSES)
    np.testing.assert_allclose(se3.inverse(stack) @ stack, np.broadcast_to(np.eye(4), stack.shape), atol=1e-12)
    for T in POSES:
        np.testing.assert_allclose(se3.inverse(T), np.linalg.inv(T), atol=1e-12)


def test_composition_associative_and_relative() -> None:
    A, B, C = POSES[:3]
    np.testing.assert_allclose(se3.compose(se3.compose(A, B), C), se3.compose(A, se3.compose(B, C)), atol=1e-12)
    np.testing.assert_allclose(se3.compose(A, se3.relative(A, B)), B, atol=1e-12)
    np.testing.assert_allclose(se3.inverse(se3.compose(A, B)), se3.compose(se3.inverse(B), se3.inverse(A)), atol=1e-12)


def test_exp_log_round_trip() -> None:
    for T in POSES:
        np.testing.assert_allclose(se3.exp(se3.log(T)), T, atol=1e-9)
    for _ in range(50):
        xi = RNG.normal(size=6) * np.array([0.8, 0.8, 0.8, 5, 5, 5])
        np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=1e-9)
    np.testing.assert_allclose(se3.exp(np.zeros(6)), np.eye(4))


def test_exp_matches_gtsam_tangent_order() -> None:
    import gtsam  # a hard dependency (pyproject): missing is a failure, not a skip

    for _ in range(10):
        xi = RNG.normal(size=6)
        np.testing.assert_allclose(se3.exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-10)


def test_so3_log_near_pi() -> None:
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for angle in (np.pi - 1e-6, np.pi - 1e-3, 1e-9):
        R = se3.so3_exp(axis * angle)
        np.testing.assert_allclose(se3.so3_exp(se3.so3_log(R)), R, atol=1e-8)


def test_euler_xyz_is_rz_ry_rx_and_round_trips() -> None:
    for _ in range(100):
        ang = RNG.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        R = se3.matrix_from_euler_xyz(ang)
        a, b, c = ang
        Rx = se3.so3_exp(np.array([a, 0, 0]))
        Ry = se3.so3_exp(np.array([0, b, 0]))
        Rz = se3.so3_exp(np.array([0, 0, c]))
        np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-12)
        np.testing.assert_allclose(se3.euler_xyz_from_matrix(R), ang, atol=1e-10)
        # The paper's formulas, written out.
        assert np.isclose(np.arctan2(R[2, 1], R[2, 2]), a)
        assert np.isclose(np.arctan2(-R[2, 0], np.hypot(R[2, 1], R[2, 2])), b)
        assert np.isclose(np.arctan2(R[1, 0], R[0, 0]), c)


def test_rotation_angle() -> None:
    axis = np.array([0.0, 0.6, 0.8])
    assert np.isclose(se3.rotation_angle(se3.so3_exp(axis * 0.3)), 0.3)


@pytest.mark.parametrize(
    "bad, msg",
    [
        (np.eye(3), "shape"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.vstack([np.eye(4)[:3], [[0, 0, 1, 1]]]), "last row"),
    ],
)
def test_check_se3_names_the_problem(bad: np.ndarray, msg: str) -> None:
    with pytest.raises(GeometryError, match=msg):
        se3.check_se3(bad)


# ---------------------------------------------------------------- chained poses stay SE(3)
def _drifted(R: np.ndarray, eps: float) -> np.ndarray:
    """R times ``I + eps * S`` (S a fixed symmetric matrix): off orthonormal by ~eps, as a rotation
    from an inexact fit is."""
    S = np.array([[1.0, 0.3, -0.2], [0.3, -0.5, 0.1], [-0.2, 0.1, 0.7]])
    return R @ (np.eye(3) + eps * S)


def test_project_to_so3_is_the_polar_factor() -> None:
    """For M = R (I + S), S symmetric and small, the nearest rotation is R (the polar factor)."""
    for T in POSES[:20]:
        R = T[:3, :3]
        np.testing.assert_allclose(se3.project_to_so3(_drifted(R, 1e-3)), R, rtol=0, atol=1e-12)
    assert np.linalg.det(se3.project_to_so3(-np.eye(3))) == pytest.approx(1.0)


def test_orthonormalise_keeps_exact_rotations_bit_for_bit() -> None:
    for T in POSES:
        assert se3.orthonormalise(T) is T
    T = POSES[0].copy()
    T[:3, :3] = _drifted(T[:3, :3], 1e-8)
    out = se3.orthonormalise(T)
    assert se3.orthonormality_error(T[:3, :3]) > 1e-9 and se3.orthonormality_error(out[:3, :3]) < 1e-15
    np.testing.assert_array_equal(out[:3, 3], T[:3, 3])
    assert se3.orthonormality_error(T[:3, :3]) > 1e-9  # the input is not changed
    nan = np.full((4, 4), np.nan)
    assert se3.orthonormalise(nan) is nan  # left for check_se3 to name


def test_a_long_chain_of_compositions_stays_orthonormal() -> None:
    """10,000 steps, each off orthonormal by 1e-9 (an inexact fit): composed as they come the
    chain fails check_se3 (drift ~1e-5); re-orthonormalised where composed it stays exact."""
    steps = [se3.make_pose(_drifted(se3.so3_exp(RNG.normal(scale=0.05, size=3)), 1e-9), RNG.normal(size=3))
             for _ in range(10_000)]
    plain, kept = np.eye(4), np.eye(4)
    for step in steps:
        plain = plain @ step
        kept = se3.orthonormalise(kept @ step)
    assert se3.orthonormality_error(plain[:3, :3]) > 1e-6
    with pytest.raises(GeometryError, match="orthonormal"):
        se3.check_se3(plain)
    assert se3.orthonormality_error(kept[:3, :3]) <= se3.ORTHONORMAL_TOL
    se3.check_se3(kept, atol=1e-12)


def test_adjoint_moves_a_right_perturbation_through_a_pose() -> None:
    """A exp(xi) B = A B exp(Ad(B^-1) xi), GTSAM's tangent order (rotation first)."""
    for A, B in zip(POSES[:10], POSES[10:20]):
        xi = 1e-4 * RNG.normal(size=6)
        lhs = A @ se3.exp(xi) @ B
        rhs = A @ B @ se3.exp(se3.adjoint(se3.inverse(B)) @ xi)
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-9)


# ---------------------------------------------------------------- reference forms
def ref_kabsch(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None):
    """Kabsch written with 1-D products (``w @ src``): what the stacked form must equal bit for bit."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs = w @ src
    ct = w @ tgt
    H = (src - cs).T @ ((tgt - ct) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return se3.make_pose(R, ct - R @ cs)


def ref_kabsch_einsum(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """Kabsch over a stack by einsum (equal weights): the same fits to rounding."""
    cs = src.mean(axis=1, keepdims=True)
    ct = tgt.mean(axis=1, keepdims=True)
    H = np.einsum("bni,bnj->bij", src - cs, tgt - ct)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d[d == 0] = 1.0
    D = np.zeros((len(src), 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = V @ D @ np.swapaxes(U, -1, -2)
    T = np.zeros((len(src), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = ct[:, 0] - np.einsum("bij,bj->bi", R, cs[:, 0])
    T[:, 3, 3] = 1.0
    return T


def ref_umeyama(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Umeyama (1991) without scale, from the dst x src covariance: the same rigid fit."""
    A, B = src, dst
    mu_a, mu_b = A.mean(axis=0), B.mean(axis=0)
    cov = (B - mu_b).T @ (A - mu_a) / A.shape[0]
    U, _, Vt = np.linalg.svd(cov)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt
    return se3.make_pose(R, mu_b - R @ mu_a)


def ref_point_jacobians(src: np.ndarray) -> np.ndarray:
    """``[-[p]x, I]`` from :func:`caelo_graph.se3.skew`, one point at a time."""
    return np.stack([np.hstack([-se3.skew(p), np.eye(3)]) for p in src]).reshape(len(src), 3, 6)


def acos_angle(R: np.ndarray) -> np.ndarray:
    """The textbook acos form of the geodesic angle (inaccurate near 0)."""
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def ref_information_from_correspondences(src, tgt, T_tgt_src, sigma_floor_m):
    """The correspondence information: point-pair information at the RMS residual, floored."""
    from caelo_graph.frontend.information import information_from_point_pairs

    r = se3.transform_points(T_tgt_src, src) - tgt
    sigma = max(float(np.sqrt(np.mean(r**2))), float(sigma_floor_m))
    return information_from_point_pairs(src, tgt, T_tgt_src, sigma)


# ---------------------------------------------------------------- random data
def pairs(n: int, noise: float = 0.05, outliers: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) src, (n, 3) tgt = T src + noise, with a fraction of the pairs scrambled."""
    T = se3.random_pose(RNG2)
    src = RNG2.normal(scale=10.0, size=(n, 3))
    tgt = se3.transform_points(T, src) + RNG2.normal(scale=noise, size=(n, 3))
    bad = RNG2.random(n) < outliers
    tgt[bad] = RNG2.normal(scale=10.0, size=(int(bad.sum()), 3))
    return src, tgt


def random_rotations(n: int, lo: float, hi: float) -> np.ndarray:
    axes = RNG2.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = RNG2.uniform(lo, hi, size=n)
    return np.stack([se3.so3_exp(a * t) for a, t in zip(axes, angles)])


# ---------------------------------------------------------------- Kabsch
@pytest.mark.parametrize("n", [3, 4, 10, 100, 1000])
def test_kabsch_is_the_reference_bit_for_bit(n: int) -> None:
    for _ in range(30):
        src, tgt = pairs(n, outliers=0.3)
        assert np.array_equal(se3.kabsch(src, tgt), ref_kabsch(src, tgt))
        w = RNG2.random(n)
        assert np.array_equal(se3.kabsch(src, tgt, w), ref_kabsch(src, tgt, w))


def test_estimate_rigid_is_kabsch() -> None:
    from caelo_graph.frontend.matching import estimate_rigid

    for _ in range(20):
        src, tgt = pairs(50)
        w = 1.0 / (1.0 + RNG2.random(50))
        assert np.array_equal(estimate_rigid(src, tgt), ref_kabsch(src, tgt))
        assert np.array_equal(estimate_rigid(src, tgt, w), ref_kabsch(src, tgt, w))


def test_kabsch_stack_is_each_fit_alone_and_the_einsum_form() -> None:
    # RANSAC's minimal samples: a stack of 3-point fits, many of them far off.
    src = RNG2.normal(scale=10.0, size=(500, 3, 3))
    tgt = RNG2.normal(scale=10.0, size=(500, 3, 3))
    tgt[:250] = se3.transform_points(se3.random_pose(RNG2), src[:250].reshape(-1, 3)).reshape(
        250, 3, 3
    )
    T = se3.kabsch(src, tgt)
    assert T.shape == (500, 4, 4)
    for b in range(0, 500, 7):
        assert np.array_equal(T[b], se3.kabsch(src[b], tgt[b]))
    np.testing.assert_allclose(T, ref_kabsch_einsum(src, tgt), rtol=0, atol=1e-12)
    w = RNG2.random((500, 3))
    Tw = se3.kabsch(src, tgt, w)
    for b in range(0, 500, 11):
        assert np.array_equal(Tw[b], se3.kabsch(src[b], tgt[b], w[b]))


@pytest.mark.parametrize("n", [1, 2, 3, 20, 500])
def test_kabsch_and_align_umeyama_are_umeyama(n: int) -> None:
    from caelo_graph.evaluation import align_umeyama

    for _ in range(20):
        src, tgt = pairs(n, noise=0.5)
        ref = ref_umeyama(src, tgt)
        if n >= 3:
            np.testing.assert_allclose(se3.kabsch(src, tgt), ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(align_umeyama(src, tgt), ref, rtol=0, atol=1e-12)
        else:
            # Degenerate: the rotation about the unobserved axes is arbitrary in both; the fit is
            # exact either way.
            for T in (se3.kabsch(src, tgt), align_umeyama(src, tgt)):
                se3.check_se3(T)
                np.testing.assert_allclose(
                    se3.transform_points(T, src).mean(0), tgt.mean(0), atol=1e-9
                )
    one = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(align_umeyama(one, one + 1.0)[:3, :3], np.eye(3), atol=1e-12)


def test_kabsch_recovers_a_known_transform_and_never_reflects() -> None:
    T = se3.random_pose(RNG2)
    src = RNG2.normal(size=(40, 3))
    np.testing.assert_allclose(se3.kabsch(src, se3.transform_points(T, src)), T, atol=1e-10)
    mirrored = src * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(se3.kabsch(src, mirrored)[:3, :3]) == pytest.approx(1.0)


# ---------------------------------------------------------------- the geodesic angle
def test_rotation_angle_of_a_stack_is_each_alone_and_the_logs_norm() -> None:
    R = random_rotations(2000, 0.0, np.pi - 1e-3)
    stacked = se3.rotation_angle(R)
    for k in range(0, 2000, 37):
        assert stacked[k] == se3.rotation_angle(R[k])
        assert stacked[k] == pytest.approx(np.linalg.norm(se3.so3_log(R[k])), abs=1e-9)
    noisy = R + RNG2.normal(scale=2e-7, size=R.shape)  # KITTI GT is orthonormal to ~2e-7
    np.testing.assert_allclose(se3.rotation_angle(noisy), stacked, rtol=0, atol=1e-6)


def test_rotation_angle_is_the_acos_form_away_from_0() -> None:
    R = random_rotations(2000, 1e-3, np.pi - 1e-3)
    np.testing.assert_allclose(se3.rotation_angle(R), acos_angle(R), rtol=0, atol=1e-12)


def test_rotation_angle_is_accurate_near_0() -> None:
    axis = np.array([0.0, 0.6, 0.8])
    for angle in (1e-12, 1e-9, 1e-6):
        R = se3.so3_exp(axis * angle)
        assert se3.rotation_angle(R) == pytest.approx(angle, rel=1e-6)
    # The acos form cannot resolve these (cos rounds to 1).
    assert acos_angle(se3.so3_exp(axis * 1e-9)) == 0.0


def test_pair_errors_geodesic_is_se3s_angle() -> None:
    from caelo_graph.evaluation import pair_errors

    gt = np.stack([se3.random_pose(RNG2, rot_scale=0.05) for _ in range(200)])
    est = gt @ np.stack([se3.random_pose(RNG2, rot_scale=0.01, trans_scale=0.1) for _ in gt])
    _, _, geo = pair_errors(gt, est)
    R_err = np.swapaxes(gt[:, :3, :3], 1, 2) @ est[:, :3, :3]
    assert np.array_equal(geo, np.degrees(se3.rotation_angle(R_err)))


# ---------------------------------------------------------------- the point Jacobian
def test_point_jacobians_are_the_reference_bit_for_bit() -> None:
    p = RNG2.normal(scale=30.0, size=(1000, 3))
    assert np.array_equal(se3.point_jacobians(p), ref_point_jacobians(p))
    assert se3.point_jacobians(np.zeros((0, 3))).shape == (0, 3, 6)


def test_point_jacobians_are_the_derivative_of_exp() -> None:
    p = RNG2.normal(size=(5, 3))
    J = se3.point_jacobians(p)
    eps = 1e-6
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = eps
        num = (se3.transform_points(se3.exp(xi), p) - se3.transform_points(se3.exp(-xi), p)) / (
            2 * eps
        )
        np.testing.assert_allclose(J[:, :, i], num, atol=1e-8)


def test_icp_gauss_newton_step_is_the_normal_equations_of_point_jacobians() -> None:
    """ICP's point-to-point Gauss-Newton step: ``-(J^T J)^-1 J^T r`` with the reference Jacobian."""
    from caelo_graph.frontend.icp import _gn_step

    moved, q = pairs(200, noise=0.1)
    J = ref_point_jacobians(moved)
    H = np.einsum("pki,pkj->ij", J, J)
    g = np.einsum("pki,pk->i", J, moved - q)
    empty = np.zeros((0, 3))
    assert np.array_equal(_gn_step(moved, q, empty, empty, empty), -np.linalg.solve(H, g))


def test_information_from_correspondences_is_the_reference() -> None:
    from caelo_graph.frontend.information import information_from_correspondences

    for floor in (0.02, 0.05, 1.0):
        src, tgt = pairs(100, noise=0.1)
        T = se3.kabsch(src, tgt)
        new = information_from_correspondences(src, tgt, T, floor)
        assert np.array_equal(new, ref_information_from_correspondences(src, tgt, T, floor))
    line = np.outer(np.arange(10.0), [1.0, 0.0, 0.0])
    assert not np.any(information_from_correspondences(line, line, np.eye(4), 0.05)[:1])
    assert not np.any(information_from_correspondences(line[:2], line[:2], np.eye(4), 0.05))
