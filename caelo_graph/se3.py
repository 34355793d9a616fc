"""The only SE(3)/SO(3) maths of the package.

Conventions
-----------
- A pose is a (4, 4) float64 array ``T_a_b`` that maps points of frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``. Stacks of poses are (N, 4, 4).
- ``relative(T_w_a, T_w_b) = inverse(T_w_a) @ T_w_b = T_a_b``.
- The tangent vector is GTSAM's order, rotation first: ``xi = [rx, ry, rz, tx, ty, tz]``.
  ``exp`` is the full SE(3) exponential (rotation and the left Jacobian on translation), which is
  GTSAM's ``Pose3.Expmap`` for the same vector.
- Rigid fits (:func:`kabsch`) return ``T_tgt_src``: the pose that maps the source points onto the
  target points, ``tgt ~ T_tgt_src @ src``.
- The paper's "XYZ" Euler convention (CAE-LO eq. 13): ``R = Rz(c) @ Ry(b) @ Rx(a)`` with
  ``a = atan2(R21, R22)``, ``b = atan2(-R20, sqrt(R21^2 + R22^2))``, ``c = atan2(R10, R00)``.
"""

from __future__ import annotations

import numpy as np

from caelo_graph.errors import GeometryError


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) float64 pose."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of a pose or a stack of poses (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*poses: np.ndarray) -> np.ndarray:
    """``compose(A, B, C) = A @ B @ C`` (broadcasts over stacks)."""
    out = np.asarray(poses[0], dtype=np.float64)
    for T in poses[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """``inverse(T_w_a) @ T_w_b = T_a_b``: frame b seen from frame a."""
    return inverse(T_w_a) @ np.asarray(T_w_b, dtype=np.float64)


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a pose in GTSAM's tangent order ``[rx, ry, rz, tx, ty, tz]``:
    ``T exp(xi) = exp(Ad_T xi) T``, ``Ad_T = [[R, 0], [[t]x R, R]]``. Moving a right perturbation
    of ``A`` through ``B`` (``A exp(xi) B = A B exp(Ad_{B^-1} xi)``) is how a covariance is
    carried to another frame's axes."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = skew(t) @ R
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) pose to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle (3,) -> (3, 3) rotation."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> axis-angle (3,), angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-8:
        return 0.5 * v
    if np.pi - theta < 1e-4:
        # Near pi: sym(R) = cos I + (1 - cos) a a^T gives the axis; the sign comes from v.
        B = ((R + R.T) / 2.0 - cos * np.eye(3)) / (1.0 - cos)
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
        if axis @ v < 0:
            axis = -axis
        axis /= np.linalg.norm(axis)
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * v


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (
        np.eye(3)
        + (1 - np.cos(theta)) / theta**2 * K
        + (theta - np.sin(theta)) / theta**3 * K @ K
    )


def exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of ``xi = [rx, ry, rz, tx, ty, tz]`` (GTSAM's order) -> (4, 4)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    w, u = xi[:3], xi[3:]
    return make_pose(so3_exp(w), _left_jacobian(w) @ u)


def log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm -> ``[rx, ry, rz, tx, ty, tz]``; inverse of :func:`exp`."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[:3, :3])
    u = np.linalg.solve(_left_jacobian(w), T[:3, 3])
    return np.concatenate([w, u])


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians, in [0, pi]) of a rotation or a stack (..., 3, 3).

    ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)``: unlike ``acos((tr R - 1) / 2)`` this stays
    accurate near 0 (acos has a resolution of ~1.5e-8 rad there), and on rotations orthonormal
    only to ~2e-7, as KITTI's ground truth is, where the acos form reads a spurious ~0.02 deg.
    The KITTI devkit's own acos form is in :func:`caelo_graph.evaluation.devkit_errors`.
    """
    R = np.asarray(R, dtype=np.float64)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    s = 0.5 * np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def point_jacobians(points: np.ndarray) -> np.ndarray:
    """(P, 3, 6) Jacobians ``[-[p]x, I]`` of ``exp(xi) p`` at ``xi = 0``, ``xi = [w, v]``.

    ``exp(xi) p = p + w x p + v = p - [p]x w + v`` to first order. A right perturbation of a pose,
    ``T exp(xi) p``, has the Jacobian ``R`` times this at the untransformed point ``p``; a left one,
    ``exp(xi) T p``, has this at the transformed point ``T p``.

    points: (P, 3) float64, metres.
    """
    P = len(points)
    J = np.zeros((P, 3, 6))
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    # -[p]x = [[0, z, -y], [-z, 0, x], [y, -x, 0]]
    J[:, 0, 1], J[:, 0, 2] = z, -y
    J[:, 1, 0], J[:, 1, 2] = -z, x
    J[:, 2, 0], J[:, 2, 1] = y, -x
    J[:, :, 3:] = np.eye(3)
    return J


def kabsch(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid fit (Kabsch / Umeyama without scale) -> ``T_tgt_src`` (4, 4) float64.

    Minimises ``sum_k w_k |R src_k + t - tgt_k|^2`` over rotations R (det +1) and translations t,
    so ``T_tgt_src`` maps src points onto tgt. With ``w`` normalised to sum 1:
    ``c_s = sum w_k src_k``, ``c_t = sum w_k tgt_k``, ``H = sum w_k (src_k - c_s)(tgt_k - c_t)^T
    = U S V^T``, ``R = V diag(1, 1, d) U^T`` with ``d = sign(det(V U^T))`` (+1 when 0), and
    ``t = c_t - R c_s``.

    Args:
        src: (n, 3) float64 source points, or a stack (B, n, 3) of independent fits.
        tgt: the corresponding target points, same shape.
        weights: optional (n,) (or (B, n)) non-negative weights, not all zero; default equal.

    Returns:
        (4, 4) ``T_tgt_src``, or (B, 4, 4) for stacks. No input checks: degenerate input (fewer
        than 3 non-collinear weighted pairs) gives an arbitrary rotation about the unobserved
        axes (e.g. the identity for one pair); callers that need more check first
        (:func:`caelo_graph.frontend.matching.estimate_rigid`).
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    w = np.ones(src.shape[:-1]) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum(axis=-1, keepdims=True)
    # Every product below is a matmul on the last two axes (a 1-D operand promoted to 2-D), so
    # a stack gives each fit the very numbers the fit alone gives.
    cs = (w[..., None, :] @ src)[..., 0, :]
    ct = (w[..., None, :] @ tgt)[..., 0, :]
    H = np.swapaxes(src - cs[..., None, :], -1, -2) @ ((tgt - ct[..., None, :]) * w[..., :, None])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = np.where(np.linalg.det(V @ Ut) >= 0, 1.0, -1.0)
    R = V @ D @ Ut
    T = np.zeros(src.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = ct - (R @ cs[..., :, None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def euler_xyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """The paper's "XYZ" Euler angles (a, b, c) in radians of ``R = Rz(c) Ry(b) Rx(a)``.

    a = atan2(R21, R22), b = atan2(-R20, sqrt(R21^2 + R22^2)), c = atan2(R10, R00). Works on
    (..., 3, 3) stacks.
    """
    R = np.asarray(R, dtype=np.float64)
    a = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    b = np.arctan2(-R[..., 2, 0], np.sqrt(R[..., 2, 1] ** 2 + R[..., 2, 2] ** 2))
    c = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def matrix_from_euler_xyz(angles: np.ndarray) -> np.ndarray:
    """(a, b, c) -> ``Rz(c) @ Ry(b) @ Rx(a)``; inverse of :func:`euler_xyz_from_matrix` for |b| < pi/2."""
    a, b, c = (float(x) for x in np.asarray(angles, dtype=np.float64).reshape(3))
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation to a 3x3 matrix in the Frobenius norm: the polar factor by SVD,
    ``M = U S V^T -> U diag(1, 1, d) V^T`` with ``d = sign(det(U V^T))`` (+1 when 0)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, 1.0 if np.linalg.det(U @ Vt) >= 0 else -1.0])
    return U @ D @ Vt


#: Largest ``max |R^T R - I|`` that :func:`orthonormalise` leaves as it is. A product of exact
#: rotations drifts by ~1e-16 a factor, so a chain of a million stays below it and keeps its bits;
#: anything beyond is drift from an inexact factor, and is projected back.
ORTHONORMAL_TOL = 1e-12


def orthonormality_error(R: np.ndarray) -> float:
    """``max |R^T R - I|`` of a (3, 3) block: 0 for an exact rotation."""
    R = np.asarray(R, dtype=np.float64)
    return float(np.max(np.abs(R.T @ R - np.eye(3))))


def orthonormalise(T: np.ndarray, tol: float = ORTHONORMAL_TOL) -> np.ndarray:
    """A pose whose rotation block is within ``tol`` of orthonormal (:func:`orthonormality_error`):
    ``T`` itself when it already is, else a copy with the block replaced by its nearest rotation
    (:func:`project_to_so3`). Used where poses are chained (``T_w_j = T_w_i T_i_j``), so that the
    drift of a long chain never reaches :func:`check_se3`'s tolerance. A block that is not finite
    is returned as it is, for :func:`check_se3` to name."""
    err = orthonormality_error(T[:3, :3])
    if err <= tol or not np.isfinite(err):
        return T
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = project_to_so3(out[:3, :3])
    return out


def check_se3(T: np.ndarray, name: str = "pose", atol: float = 1e-6) -> np.ndarray:
    """Validate a (4, 4) or (N, 4, 4) stack of SE(3) matrices; raise :class:`GeometryError` naming the problem."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise GeometryError(f"{name}: expected shape (..., 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    R = T[..., :3, :3]
    RtR = np.swapaxes(R, -1, -2) @ R

    def close(a: np.ndarray, b: np.ndarray) -> bool:  # np.allclose(a, b, atol=atol) for finite a, b, ~10x cheaper
        return bool(np.all(np.abs(a - b) <= atol + 1e-5 * np.abs(b)))

    if not close(RtR, np.eye(3)):
        raise GeometryError(f"{name}: rotation block is not orthonormal")
    if not close(np.linalg.det(R), np.float64(1.0)):
        raise GeometryError(f"{name}: rotation block has determinant != +1")
    if not close(T[..., 3, :], np.array([0.0, 0.0, 0.0, 1.0])):
        raise GeometryError(f"{name}: last row is not [0, 0, 0, 1]")
    return T


def random_pose(rng: np.random.Generator, rot_scale: float = 1.0, trans_scale: float = 5.0) -> np.ndarray:
    """A random pose for tests: rotation with angle up to ~rot_scale*pi, translation ~N(0, trans_scale)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-np.pi, np.pi) * rot_scale
    return make_pose(so3_exp(axis * angle), rng.normal(scale=trans_scale, size=3))
