"""se3: group laws on random elements, exp/log, the paper's XYZ Euler convention, validation."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.errors import GeometryError

RNG = np.random.default_rng(42)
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
