"""The paper's backward pose update (CAE-LO section 3.4, eq. 8-14), in two readings.

After ICP refines keyframe ``n`` (relative to keyframe ``0``), the correction is spread back over
the frames between the two keyframes, so the trajectory does not jump at the keyframe (Figure 10).

``T_k`` is the absolute pose ``T_w_k`` (4, 4) of frame ``k = 0 .. n`` of the segment (0 and n are
keyframes); ``T_0n(Ori) = inv(T_0) T_n`` (eq. 8) the drifted keyframe-to-keyframe pose and
``T_0n(ref) = inv(T_0) T_n^ref`` the refined one. The correction Delta T* (eq. 9):

- ``form="paper"`` (eq. 9 as printed), on the left: ``Delta T* = T_0n(ref) inv(T_0n(Ori))``;
- ``form="code"`` (the authors' ``BackwardUpdatePoses``), on the right:
  ``Delta T* = inv(T_n(Ori)) T_n(ref)``.

Frame i gets the fraction i/n of it (eq. 13-14): ``R_i* = Rz(i/n c*) Ry(i/n b*) Rx(i/n a*)`` with
``(a*, b*, c*)`` the paper's XYZ Euler angles of ``R*`` (:mod:`caelo_graph.se3`) and
``t_i* = i/n t*``. The stepwise solve of eq. 10-12 corrects link i by a right factor
``D_i = inv(P_i) G_i inv(N_i)``; keyframe n then lands on ``T_n^ref`` exactly. Its closed forms
(tested against it): ``T'_i = F Delta T_i* inv(F) T_i`` with ``F = T_0`` (paper) or ``F = T_n``
(code). The readings agree exactly when the correction has no rotation. The derivation:
docs/design/online.md.
"""

from __future__ import annotations

import itertools
import logging
from typing import Literal

import numpy as np

from caelo_graph import se3
from caelo_graph.errors import GeometryError

logger = logging.getLogger(__name__)

BackwardForm = Literal["paper", "code"]
_FORMS = ("paper", "code")


def _check_form(form: str) -> None:
    if form not in _FORMS:
        raise GeometryError(f"backward_update: form must be 'paper' or 'code', got {form!r}")


def _check_pose_stack(poses: np.ndarray, name: str, min_len: int) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise GeometryError(f"{name}: expected shape (N, 4, 4), got {arr.shape}")
    if len(arr) < min_len:
        raise GeometryError(f"{name}: need at least {min_len} poses, got {len(arr)}")
    return se3.check_se3(arr, name=name)


def _check_single_pose(pose: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        raise GeometryError(f"{name}: expected shape (4, 4), got {arr.shape}")
    return se3.check_se3(arr, name=name)


def correction(
    T_0n_ori: np.ndarray, T_0n_ref: np.ndarray, form: BackwardForm = "paper"
) -> np.ndarray:
    """Delta T* of eq. 9: (4, 4) float64.

    T_0n_ori, T_0n_ref: (4, 4) drifted and refined pose of keyframe n in keyframe 0's frame.
    paper: ``T_0n_ref @ inv(T_0n_ori)``; code: ``inv(T_0n_ori) @ T_0n_ref``.
    """
    _check_form(form)
    if form == "paper":
        return np.asarray(T_0n_ref, dtype=np.float64) @ se3.inverse(T_0n_ori)
    return se3.inverse(T_0n_ori) @ np.asarray(T_0n_ref, dtype=np.float64)


def fractional_correction(delta: np.ndarray, fraction: float) -> np.ndarray:
    """Delta T_i* of eq. 13-14: ``fraction`` of delta's XYZ-Euler angles and of its translation.

    delta: (4, 4) float64 Delta T*; fraction: i/n in [0, 1]. Returns (4, 4) float64.
    """
    angles = se3.euler_xyz_from_matrix(delta[:3, :3])
    return se3.make_pose(se3.matrix_from_euler_xyz(fraction * angles), fraction * delta[:3, 3])


def backward_update(
    poses: np.ndarray, refined_pose: np.ndarray, form: BackwardForm = "paper"
) -> np.ndarray:
    """Spread keyframe n's refinement back over the segment (CAE-LO eq. 8-14, solved stepwise).

    Args:
        poses: (n+1, 4, 4) float64 absolute poses ``T_w_k`` from keyframe 0 to keyframe n, the
            frames between included (any world frame; metres).
        refined_pose: (4, 4) float64, the refined absolute pose ``T_w_n`` of keyframe n.
        form: ``"paper"`` (Delta T* on the left, keyframe 0's coordinates, eq. 9 as printed) or
            ``"code"`` (Delta T* = inv(T_n) T_n^ref on the right, the authors' code). See the module
            docstring for the equations and the closed forms.

    Returns:
        (n+1, 4, 4) float64: frame 0 unchanged, frames 1..n-1 corrected by the stepwise solve of
        eq. 9 with Delta T_i* = i/n of Delta T* (eq. 13-14), frame n equal to ``refined_pose``.

    Raises:
        GeometryError: fewer than two poses, wrong shapes, NaNs, non-SE(3) matrices, bad form.
    """
    _check_form(form)
    T = _check_pose_stack(poses, "backward_update: poses", min_len=2)
    T_ref = _check_single_pose(refined_pose, "backward_update: refined_pose")
    n = len(T) - 1

    links = se3.relative(T[:-1], T[1:])  # (n, 4, 4): links[k-1] = T_(k-1)k
    T_0n_ori = se3.relative(T[0], T[n])
    T_0n_ref = se3.relative(T[0], T_ref)
    delta = correction(T_0n_ori, T_0n_ref, form)

    # N_i = T_i(i+1) ... T_(n-1)n from the original links; suffix[i] = N_i, suffix[n] = I.
    suffix = np.empty((n + 1, 4, 4))
    suffix[n] = np.eye(4)
    for k in range(n - 1, -1, -1):
        suffix[k] = links[k] @ suffix[k + 1]

    new_links = links.copy()
    T_0prev = np.eye(4)  # T'_0(i-1), the updated chain up to frame i-1
    for i in range(1, n):
        delta_i = fractional_correction(delta, i / n)
        G_i = delta_i @ T_0n_ori if form == "paper" else T_0n_ori @ delta_i
        P_i = T_0prev @ links[i - 1]
        D_i = se3.inverse(P_i) @ G_i @ se3.inverse(suffix[i])
        new_links[i - 1] = links[i - 1] @ D_i
        T_0prev = T_0prev @ new_links[i - 1]
    new_links[n - 1] = se3.inverse(T_0prev) @ T_0n_ref

    out = np.empty_like(T)
    out[0] = T[0]
    for k in range(1, n + 1):
        out[k] = out[k - 1] @ new_links[k - 1]
        # Keep rotations exactly orthonormal: the rounding would otherwise compound from one
        # segment to the next in apply_backward_updates.
        out[k, :3, :3] = se3.project_to_so3(out[k, :3, :3])
    out[n] = T_ref  # exact, not up to the rounding of the chain
    logger.debug(
        "backward_update(%s): n=%d, correction %.4f rad / %.4f m",
        form,
        n,
        float(se3.rotation_angle(delta[:3, :3])),
        float(np.linalg.norm(delta[:3, 3])),
    )
    return out


def apply_backward_updates(
    poses_all: np.ndarray,
    keyframes: list[int],
    refined_keyframe_poses: dict[int, np.ndarray],
    form: BackwardForm = "paper",
) -> np.ndarray:
    """Apply :func:`backward_update` keyframe segment by keyframe segment over a trajectory.

    Args:
        poses_all: (N, 4, 4) float64 absolute odometry poses ``T_w_k`` of every frame.
        keyframes: strictly increasing frame indices in [0, N) of the keyframes.
        refined_keyframe_poses: keyframe index -> (4, 4) float64 absolute pose that keyframe must
            land on (final world frame). Keys must be keyframes other than the first one.
        form: see :func:`backward_update`.

    Returns:
        (N, 4, 4) float64. Walking the keyframes in order, for each consecutive pair (k0, k1):
        if k1 is refined, frames k0..k1 (k0 already in its final place) get the backward update
        towards the refined pose, and every frame after k1 moves rigidly with k1
        (``T_j <- T_k1^ref inv(T_k1) T_j``: their relative poses are kept); otherwise the segment
        moves rigidly with k0. Frames before the first keyframe are unchanged.

    Raises:
        GeometryError: bad poses, unsorted or out-of-range keyframes, refined poses for frames that
        are not keyframes (or for the first keyframe), non-SE(3) refined poses.
    """
    _check_form(form)
    out = _check_pose_stack(poses_all, "apply_backward_updates: poses_all", min_len=1).copy()
    N = len(out)
    kf = [int(k) for k in keyframes]
    if any(b <= a for a, b in itertools.pairwise(kf)):
        raise GeometryError(
            f"apply_backward_updates: keyframes must be strictly increasing, got {kf}"
        )
    if kf and (kf[0] < 0 or kf[-1] >= N):
        raise GeometryError(
            f"apply_backward_updates: keyframes must lie in [0, {N}), got {kf[0]}..{kf[-1]}"
        )
    kf_set = set(kf)
    for key, pose in refined_keyframe_poses.items():
        if int(key) not in kf_set:
            raise GeometryError(f"apply_backward_updates: refined frame {key} is not a keyframe")
        if kf and int(key) == kf[0]:
            raise GeometryError(
                f"apply_backward_updates: frame {key} is the first keyframe; it anchors the "
                "trajectory and cannot be refined"
            )
        _check_single_pose(pose, f"apply_backward_updates: refined pose of frame {key}")

    for k0, k1 in itertools.pairwise(kf):
        if k1 not in refined_keyframe_poses:
            continue
        T_ref = np.asarray(refined_keyframe_poses[k1], dtype=np.float64)
        old_k1 = out[k1].copy()
        out[k0 : k1 + 1] = backward_update(out[k0 : k1 + 1], T_ref, form)
        if k1 + 1 < N:
            move = T_ref @ se3.inverse(old_k1)
            move[:3, :3] = se3.project_to_so3(move[:3, :3])
            out[k1 + 1 :] = move @ out[k1 + 1 :]
    return out
