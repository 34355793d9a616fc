"""Pose files: KITTI (12 numbers a line) and TUM (``t tx ty tz qx qy qz qw``), read and written.

Formats
-------
- KITTI: one pose a line, the row-major 3x4 block ``[R | t]`` of a (4, 4) pose ``T_w_i`` (for the
  KITTI ground truth: camera 0 of frame i in camera 0 of frame 0, metres). Line i is frame i.
- TUM: ``timestamp tx ty tz qx qy qz qw`` (seconds, metres, Hamilton unit quaternion, scalar last).

Both readers skip blank lines and lines starting with ``#``, accept spaces, tabs or commas
between numbers, accept (and drop) a leading UTF-8 byte-order mark, and raise
:class:`~caelo_graph.errors.PoseFileError` with a one-line message naming the file and the
(1-based, physical) line number for: a wrong column count, a non-numeric value, NaN/inf, a zero (or
unusable) quaternion, a rotation block that is not a rotation (KITTI: ``max |R^T R - I|`` over
:data:`REORTHONORMALISE_MAX` or ``det R <= 0``; blocks off by less than that but more than
:func:`caelo_graph.se3.check_se3`'s 1e-6 are re-orthonormalised with a warning), an empty file, a
missing/unreadable file, a file that is not a regular file (``/dev/zero``, a pipe) or is larger
than :data:`MAX_POSE_FILE_BYTES`, or a file that is not UTF-8 text. The readers never raise
anything else for any byte content.

Writers write the whole file to a temporary file in the same folder and ``os.replace`` it into
place, so a failed write leaves nothing half-written. Numbers are written with Python's shortest
round-trip ``repr``, so a write/read round trip returns bit-identical float64 values (KITTI) or
identical values up to the quaternion conversion, ~1e-15 (TUM).
"""

from __future__ import annotations

import logging
import math
import os
import stat
from pathlib import Path
from typing import Literal

import numpy as np

from caelo_graph.errors import GeometryError, PoseFileError
from caelo_graph.io.files import write_text_atomic
from caelo_graph.se3 import check_se3, project_to_so3

__all__ = [
    "PoseFormat",
    "detect_pose_format",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
    "read_kitti_poses",
    "read_poses",
    "read_tum_poses",
    "write_kitti_poses",
    "write_tum_poses",
]

log = logging.getLogger(__name__)

PoseFormat = Literal["kitti", "tum"]
_COLUMNS: dict[str, int] = {"kitti": 12, "tum": 8}
_PathLike = str | os.PathLike[str]
#: Largest ``max |R^T R - I|`` of a rotation block that a reader projects onto the nearest rotation
#: (with a warning) instead of refusing: pose files written with 6-7 significant digits are off by
#: ~1e-6 (a LIO trajectory tried: 1.1e-6), just past :func:`check_se3`'s 1e-6.
REORTHONORMALISE_MAX = 1e-4
#: Largest pose file read (bytes): ~250,000 KITTI lines at full precision, 7 h of a 10 Hz drive.
MAX_POSE_FILE_BYTES = 64 * 2**20


# ----------------------------------------------------------------------------------------------
# Quaternions (TUM); Hamilton convention, [qx, qy, qz, qw].
# ----------------------------------------------------------------------------------------------
def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) ``[qx, qy, qz, qw]`` -> rotations (..., 3, 3) float64.

    The input is normalised first; it must have a non-zero, finite norm.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) -> unit quaternions (..., 4) ``[qx, qy, qz, qw]`` with ``qw >= 0``.

    Shepperd's method: the largest of the four candidate squares is used as the pivot, so the
    result is accurate to ~1e-16 for every rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    m00, m01, m02 = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    m10, m11, m12 = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    m20, m21, m22 = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    # Row k: 4 * q_k * q, for the pivot k = x, y, z, w (each row is the quaternion up to scale).
    cand = np.stack(
        [
            np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], axis=1),
            np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], axis=1),
            np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], axis=1),
            np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], axis=1),
        ],
        axis=1,
    )  # (M, 4, 4)
    k = np.argmax(np.stack([m00, m11, m22, m00 + m11 + m22], axis=1), axis=1)
    q = cand[np.arange(M.shape[0]), k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(shape + (4,))


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------
def _read_bounded(path: Path) -> bytes:
    """The bytes of a regular file of at most :data:`MAX_POSE_FILE_BYTES`; a device
    (``/dev/zero``), FIFO, socket or folder is refused before it is opened, and the read stops one
    byte past the bound (a file that grows while read is refused too)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise PoseFileError(f"{path}: pose file not found") from None
    except OSError as err:
        raise PoseFileError(f"{path}: cannot read pose file ({err.strerror or err})") from None
    if stat.S_ISDIR(st.st_mode):
        raise PoseFileError(f"{path}: is a directory, not a pose file")
    if not stat.S_ISREG(st.st_mode):
        raise PoseFileError(f"{path}: not a regular file (a device, pipe or socket); give a pose file")
    too_big = (f"{path}: larger than {MAX_POSE_FILE_BYTES // 2**20} MiB, the bound of a pose file "
               f"(~{MAX_POSE_FILE_BYTES // 250:,} KITTI lines); not a pose file?")
    if st.st_size > MAX_POSE_FILE_BYTES:
        raise PoseFileError(too_big)
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_POSE_FILE_BYTES + 1)
    except OSError as err:
        raise PoseFileError(f"{path}: cannot read pose file ({err.strerror or err})") from None
    if len(data) > MAX_POSE_FILE_BYTES:
        raise PoseFileError(too_big)
    return data


def _read_text(path: Path) -> str:
    data = _read_bounded(path)
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise PoseFileError(f"{path}, line 1: not a UTF-8 pose file (UTF-16 byte-order mark; save it as UTF-8)")
    try:
        # "utf-8-sig" drops one leading UTF-8 byte-order mark (Windows editors write one).
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        lineno = data.count(b"\n", 0, err.start) + 1
        msg = f"{path}, line {lineno}: not a text pose file (invalid UTF-8)"
        raise PoseFileError(msg) from None


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    """(physical line number, tokens) of every data line; blank and '#' lines skipped."""
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(_read_text(path).split("\n"), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        rows.append((lineno, s.replace(",", " ").split()))
    if not rows:
        raise PoseFileError(f"{path}: empty pose file (no pose lines)")
    return rows


def _parse(path: Path, fmt: str) -> tuple[np.ndarray, list[int]]:
    """Parse the data lines of ``path`` as ``fmt`` -> ((N, columns) float64, line numbers)."""
    ncol = _COLUMNS[fmt]
    rows = _rows(path)
    out = np.empty((len(rows), ncol))
    for r, (lineno, tokens) in enumerate(rows):
        if len(tokens) != ncol:
            what = "KITTI: row-major 3x4 [R|t]" if fmt == "kitti" else "TUM: t tx ty tz qx qy qz qw"
            raise PoseFileError(
                f"{path}, line {lineno}: expected {ncol} columns ({what}), got {len(tokens)}"
            )
        for c, tok in enumerate(tokens):
            try:
                v = float(tok)
            except ValueError:
                raise PoseFileError(
                    f"{path}, line {lineno}: non-numeric value {tok[:24]!r} in column {c + 1}"
                ) from None
            if not math.isfinite(v):
                raise PoseFileError(
                    f"{path}, line {lineno}: NaN or infinite value {tok[:24]!r} in column {c + 1}"
                )
            out[r, c] = v
    return out, [lineno for lineno, _ in rows]


def _check_rotations(path: Path, poses: np.ndarray, lines: list[int]) -> np.ndarray:
    """``poses`` with every rotation block a rotation, or the first pose that cannot be one refused.

    A block that passes :func:`caelo_graph.se3.check_se3` (the package's one SE(3) check, 1e-6)
    is kept as written. One off by at most :data:`REORTHONORMALISE_MAX` (``max |R^T R - I|``;
    files written with 6-7 digits are off by ~1e-6), with ``det R > 0`` and a last row
    ``[0, 0, 0, 1]``, is replaced by its nearest rotation (:func:`caelo_graph.se3.project_to_so3`,
    the translation kept), with one warning for the file. Anything else is a
    :class:`PoseFileError` naming the file, the line and the size of the defect.
    """
    with np.errstate(all="ignore"):  # huge entries overflow R^T R to inf: "not orthonormal"
        try:
            check_se3(poses)
            return poses
        except GeometryError:
            pass
        fixed, worst = poses.copy(), 0.0
        for k, T in enumerate(poses):
            try:
                check_se3(T, name=f"{path}, line {lines[k]}")
                continue
            except GeometryError as err:
                R = T[:3, :3]
                off = float(np.max(np.abs(R.T @ R - np.eye(3))))
                det = float(np.linalg.det(R))
                last_ok = np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6)
                if not (off <= REORTHONORMALISE_MAX and det > 0 and last_ok):
                    raise PoseFileError(f"{err} (max |R^T R - I| = {off:.3g}, det = {det:.6g}); up to "
                                        f"{REORTHONORMALISE_MAX:g} with det > 0 is re-orthonormalised") from None
            fixed[k, :3, :3] = project_to_so3(T[:3, :3])
            worst = max(worst, off)
    bad = int(np.count_nonzero(np.any(fixed != poses, axis=(1, 2))))
    log.warning("%s: %d rotation block(s) off orthonormal by up to %.2g (max |R^T R - I|, <= %g): "
                "re-orthonormalised to the nearest rotations", path, bad, worst, REORTHONORMALISE_MAX)
    return fixed


def _kitti_from_values(values: np.ndarray) -> np.ndarray:
    poses = np.zeros((values.shape[0], 4, 4))
    poses[:, :3, :] = values.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


def _tum_from_values(
    path: Path, values: np.ndarray, lines: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    q = values[:, 4:8]
    scale = np.max(np.abs(q), axis=1)
    bad = np.flatnonzero(~(scale > 0))
    if bad.size:
        raise PoseFileError(f"{path}, line {lines[bad[0]]}: quaternion has zero norm")
    q = q / scale[:, None]  # avoids overflow of the norm for huge components
    poses = np.zeros((values.shape[0], 4, 4))
    poses[:, :3, :3] = matrix_from_quaternion(q)
    poses[:, :3, 3] = values[:, 1:4]
    poses[:, 3, 3] = 1.0
    poses = _check_rotations(path, poses, lines)  # a normalised quaternion always passes; kept as a guard
    return values[:, 0].copy(), poses


def read_kitti_poses(path: _PathLike) -> np.ndarray:
    """Read a KITTI pose file -> (N, 4, 4) float64, pose i from line i (12 numbers, row-major 3x4).

    The frame is whatever the file holds (KITTI ground truth: camera 0 of frame i in camera 0 of
    frame 0). The rotation blocks are returned as written when they are rotations (orthonormal,
    det +1) to the tolerance of :func:`caelo_graph.se3.check_se3` (1e-6; the KITTI ground truth,
    rounded to ~1e-7, passes); blocks off by up to :data:`REORTHONORMALISE_MAX` are replaced by
    the nearest rotation with one warning; the rest are refused.
    Raises :class:`PoseFileError` (file and line named) on any malformed content.
    """
    path = Path(path)
    values, lines = _parse(path, "kitti")
    return _check_rotations(path, _kitti_from_values(values), lines)


def read_tum_poses(path: _PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM pose file -> (stamps (N,) float64 s, poses (N, 4, 4) float64).

    Each line is ``t tx ty tz qx qy qz qw``; the quaternion is normalised (any non-zero finite
    quaternion is accepted; a zero one is refused).
    Raises :class:`PoseFileError` (file and line named) on any malformed content.
    """
    path = Path(path)
    values, lines = _parse(path, "tum")
    return _tum_from_values(path, values, lines)


def detect_pose_format(path: _PathLike) -> PoseFormat:
    """'kitti' if the first data line has 12 columns, 'tum' if 8; else :class:`PoseFileError`."""
    path = Path(path)
    lineno, tokens = _rows(path)[0]
    for fmt, n in _COLUMNS.items():
        if len(tokens) == n:
            return fmt  # type: ignore[return-value]
    raise PoseFileError(
        f"{path}, line {lineno}: expected 12 columns (KITTI) or 8 columns (TUM), got {len(tokens)}"
    )


def read_poses(path: _PathLike) -> np.ndarray:
    """Read a KITTI or TUM pose file (detected from the first data line) -> (N, 4, 4) float64.

    TUM timestamps are dropped; use :func:`read_tum_poses` to keep them.
    """
    path = Path(path)
    fmt = detect_pose_format(path)
    log.debug("%s: %s pose file", path, fmt)
    if fmt == "kitti":
        return read_kitti_poses(path)
    return read_tum_poses(path)[1]


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------
def _check_stack(poses: np.ndarray) -> np.ndarray:
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[1:] not in ((4, 4), (3, 4)):
        raise GeometryError(f"poses: expected shape (N, 4, 4) or (N, 3, 4), got {np.shape(poses)}")
    if P.shape[0] == 0:
        raise GeometryError("poses: no poses to write")
    if not np.all(np.isfinite(P)):
        raise GeometryError("poses: contain NaN or infinite values")
    return P


def _atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically with the user's umask (:func:`write_text_atomic`);
    :class:`~caelo_graph.errors.OutputError` where it cannot."""
    write_text_atomic(path, text, what="pose file")
    log.debug("wrote %s", path)


def _fmt(values: np.ndarray) -> str:
    return "\n".join(" ".join(repr(float(v)) for v in row) for row in values) + "\n"


def write_kitti_poses(path: _PathLike, poses: np.ndarray) -> None:
    """Write (N, 4, 4) (or (N, 3, 4)) poses as a KITTI file, atomically, at full precision.

    Raises :class:`GeometryError` for a bad shape, no poses or non-finite values, and
    :class:`PoseFileError` if the file cannot be written (nothing is left behind).
    """
    P = _check_stack(poses)
    _atomic_write(Path(path), _fmt(P[:, :3, :].reshape(-1, 12)))


def write_tum_poses(path: _PathLike, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps (N,) s and (N, 4, 4) poses as TUM (``t tx ty tz qx qy qz qw``), atomically.

    The rotation blocks must be rotations (orthonormal, det +1, to :func:`caelo_graph.se3.check_se3`'s
    tolerance, 1e-6): a quaternion cannot hold anything else. Raises :class:`GeometryError` for bad input, :class:`PoseFileError` on I/O
    failure.
    """
    P = _check_stack(poses)
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if t.shape[0] != P.shape[0]:
        raise GeometryError(f"stamps: {t.shape[0]} stamps for {P.shape[0]} poses")
    if not np.all(np.isfinite(t)):
        raise GeometryError("stamps: contain NaN or infinite values")
    R = P[:, :3, :3]
    T = np.tile(np.eye(4), (R.shape[0], 1, 1))
    T[:, :3, :3] = R
    try:
        check_se3(T)  # the same test and tolerance as the readers
    except GeometryError:
        raise GeometryError("poses: rotation blocks are not rotations; TUM needs unit quaternions") from None
    values = np.concatenate([t[:, None], P[:, :3, 3], quaternion_from_matrix(R)], axis=1)
    _atomic_write(Path(path), _fmt(values))
