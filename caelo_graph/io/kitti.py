"""KITTI odometry reader: velodyne scans, ``calib.txt`` (``Tr``), ``times.txt`` and ``poses/SS.txt``.

Layout::

    <root>/sequences/SS/velodyne/NNNNNN.bin   float32 records x, y, z, reflectance (LiDAR frame)
    <root>/sequences/SS/calib.txt             with ``Tr``: velodyne -> camera 0 (3x4)
    <root>/sequences/SS/times.txt             optional, one stamp (s) per scan
    <root>/poses/SS.txt                       optional ground truth, camera-0 frame, 12 numbers a line

Scans load lazily, one at a time, in natural file-name order (:func:`natural_key`); pose line i
belongs to the i-th scan, and a snippet's first pose need not be the identity. The bundled sample
stores scans as ``NNNNNN.xz`` (:func:`pack_scan`), ``caelo-graph synth --format pcd`` as
``NNNNNN.pcd`` with per-point times; :class:`KittiSequence` reads every form, and a file that
cannot be read becomes an empty scan flagged ``"unreadable"`` instead of ending the run.

Ground truth is converted between the camera and the LiDAR frame here and only here
(:func:`camera_to_lidar_poses` / :func:`lidar_to_camera_poses`): ``T_lidar = inv(Tr) @ P @ Tr``.
KITTI's scans get a 0.22 deg vertical correction (:func:`correct_vertical_angle`) by default; a
folder written by ``caelo-graph synth`` (:data:`SYNTHETIC_MARKER`) none. See docs/design/io.md.
"""

from __future__ import annotations

import json
import logging
import lzma
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Literal

import numpy as np

from caelo_graph.errors import ConfigError, DatasetError, PoseFileError
from caelo_graph.io.poses import read_kitti_poses
from caelo_graph.se3 import inverse
from caelo_graph.types import Scan

log = logging.getLogger(__name__)

SAMPLE_ROOT = Path(__file__).resolve().parent.parent / "data" / "kitti_sample"
SAMPLE_SEQUENCE = "00"
ENV_ROOT = "CAELO_KITTI_ROOT"
#: KITTI's intrinsic-calibration fix (degrees), the default for a KITTI tree.
KITTI_VERTICAL_CORRECTION_DEG = 0.22
#: In a sequence folder: written by ``caelo-graph synth``; JSON with what was simulated.
SYNTHETIC_MARKER = "caelo-synthetic.json"
_PACK_MAGIC = b"CGS1"
#: The most points a packed scan may claim (an HDL-64E scan holds ~130k; the largest sensors ~3M).
MAX_PACKED_POINTS = 1 << 25
_DIGITS = re.compile(r"([0-9]+)")


def natural_key(name: str | os.PathLike) -> tuple:
    """Sort key for natural (numeric) order of names: ``scan_2`` before ``scan_10``, ``9.bin`` before ``10.bin``.

    The name is split into runs of ASCII digits and of other characters; digit runs compare as
    integers (ties, e.g. ``01`` and ``1``, by their text), the rest as text. For zero-padded names
    (KITTI's ``NNNNNN.bin``, ``00``...``21``) natural order is the sorted order. The one natural
    sort of the package: use it for every list of scans or sequences.
    """
    parts = _DIGITS.split(os.fspath(name))
    # re.split with a group alternates text, digits, text, ...: even positions are text, odd digits.
    return tuple((int(p), p) if k % 2 else p for k, p in enumerate(parts))


def format_frames(frames: slice) -> str:
    """``slice(2, 9, 3)`` -> ``"2:9:3"`` (as typed after ``--frames``; empty parts left out)."""
    text = f"{'' if frames.start is None else frames.start}:{'' if frames.stop is None else frames.stop}"
    return text if frames.step is None else f"{text}:{frames.step}"


def resolve_root(cli_root: str | os.PathLike | None = None, config_root: str | None = None) -> Path:
    """The KITTI root: ``--kitti-root``, else ``$CAELO_KITTI_ROOT``, else config, else the bundled sample."""
    for candidate in (cli_root, os.environ.get(ENV_ROOT), config_root):
        if candidate:
            return Path(candidate).expanduser()
    return SAMPLE_ROOT


def available_sequences(root: Path) -> list[str]:
    """Names of the sequences under ``root/sequences`` that have a ``velodyne`` folder, in natural order."""
    seq_dir = Path(root) / "sequences"
    if not seq_dir.is_dir():
        return []
    return sorted((p.name for p in seq_dir.iterdir() if (p / "velodyne").is_dir()), key=natural_key)


#: The most ``Tr``'s rotation block may deviate from orthonormal (max |R^T R - I|, and |det R - 1|):
#: KITTI's calibrations, printed to 10 digits, deviate by < 1e-7; one written to 6 digits by ~1e-6.
TR_ROTATION_TOL = 1e-4


def read_calib_tr(path: Path) -> np.ndarray:
    """``Tr`` of ``calib.txt`` as a (4, 4) float64 pose T_cam0_velo; a one-line
    :class:`DatasetError` when it is missing, not 12 finite numbers, or not a rigid transform (its
    rotation block off orthonormal by more than :data:`TR_ROTATION_TOL`, e.g. a scaled ``Tr``)."""
    if not path.is_file():
        raise DatasetError(f"{path}: calib.txt not found")
    for line in path.read_text(errors="replace").splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
            except ValueError as err:
                raise DatasetError(f"{path}: Tr has a non-numeric value") from err
            if vals.size != 12 or not np.all(np.isfinite(vals)):
                raise DatasetError(f"{path}: Tr must have 12 finite numbers, got {vals.size}")
            T = np.eye(4)
            T[:3, :] = vals.reshape(3, 4)
            R = T[:3, :3]
            off = max(float(np.max(np.abs(R.T @ R - np.eye(3)))), abs(float(np.linalg.det(R)) - 1.0))
            if off > TR_ROTATION_TOL:
                raise DatasetError(
                    f"{path}: Tr is not a rigid transform (its rotation block is off a rotation by {off:.3g};"
                    f" max |R^T R - I| and |det R - 1| must be <= {TR_ROTATION_TOL:g})"
                )
            return T
    raise DatasetError(f"{path}: no 'Tr' line (velodyne to camera 0 calibration)")


def camera_to_lidar_poses(poses_cam: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """KITTI camera-0 poses P_i -> LiDAR poses ``inv(Tr) @ P_i @ Tr`` (N, 4, 4). The only conversion."""
    return inverse(Tr) @ poses_cam @ Tr


def lidar_to_camera_poses(poses_lidar: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Inverse of :func:`camera_to_lidar_poses`: ``Tr @ T_i @ inv(Tr)``."""
    return Tr @ poses_lidar @ inverse(Tr)


def correct_vertical_angle(
    points: np.ndarray, angle_deg: float, kernels: ModuleType | Literal["loaded"] | None = "loaded"
) -> np.ndarray:
    """KITTI's intrinsic-calibration fix (CAE-LO section 4; also KISS-ICP): rotate every point by
    ``angle_deg`` about the axis ``p x z``, i.e. tilt it upwards in its own vertical plane.

    points: (N, 3) float64, LiDAR frame. Returns a new array. kernels: the compute path: the
    kernels package runs :func:`caelo_graph.kernels.vertical_correction` (the same bits, ~1 ms
    instead of ~12-18 for a 120k-point scan), None this numpy path; ``"loaded"`` (default: a
    reader holds no stage) the kernels once the front end has loaded them
    (:func:`caelo_graph.frontend.compiled.loaded`), so that reading never imports numba itself.
    """
    if angle_deg == 0.0 or len(points) == 0:
        return points
    theta = np.deg2rad(angle_deg)
    if kernels == "loaded":
        from caelo_graph.frontend.compiled import loaded

        kernels = loaded()
    if kernels is not None:
        return kernels.vertical_correction(np.ascontiguousarray(points, dtype=np.float64),
                                           float(np.cos(theta)), float(np.sin(theta)))
    k = np.cross(points, np.array([0.0, 0.0, 1.0]))
    norm = np.linalg.norm(k, axis=1, keepdims=True)
    ok = norm[:, 0] > 1e-12
    k[ok] /= norm[ok]
    # Rodrigues with k orthogonal to p: p cos + (k x p) sin.
    rotated = points * np.cos(theta) + np.cross(k, points) * np.sin(theta)
    rotated[~ok] = points[~ok]
    return rotated


def pack_scan(xyzr: np.ndarray) -> bytes:
    """(N, 4) float32 -> bytes: b'CGS1', uint32 N, int32 (3, N) deltas of round(xyz * 1000), uint8 round(r * 100); lzma."""
    q = np.round(xyzr[:, :3].astype(np.float64) * 1000.0).astype(np.int64)
    d = np.diff(q, axis=0, prepend=np.zeros((1, 3), np.int64)).T.astype(np.int32)
    r = np.clip(np.round(xyzr[:, 3] * 100.0), 0, 255).astype(np.uint8)
    raw = _PACK_MAGIC + np.uint32(len(xyzr)).tobytes() + d.tobytes() + r.tobytes()
    return lzma.compress(raw, preset=9 | lzma.PRESET_EXTREME)


def unpack_scan(blob: bytes, path: Path) -> np.ndarray:
    """:func:`pack_scan`'s bytes -> (N, 4) float32; decompressed no further than the point count
    in its header says (at most :data:`MAX_PACKED_POINTS`), so a small file never inflates to more."""
    dec = lzma.LZMADecompressor()
    try:
        raw = dec.decompress(blob, max_length=8)
        n = int(np.frombuffer(raw[4:8], np.uint32)[0]) if len(raw) == 8 else 0
        if raw[:4] != _PACK_MAGIC or len(raw) < 8 or n > MAX_PACKED_POINTS:
            raise DatasetError(f"{path}: not a packed scan (bad header)")
        raw += dec.decompress(b"", max_length=13 * n + 1)
    except lzma.LZMAError as err:
        raise DatasetError(f"{path}: not a packed scan (lzma: {err})") from err
    if not dec.eof and len(raw) < 8 + 13 * n:
        raise DatasetError(f"{path}: not a packed scan (the lzma stream ends early)")
    if len(raw) != 8 + 13 * n:
        raise DatasetError(f"{path}: packed scan is truncated")
    d = np.frombuffer(raw[8 : 8 + 12 * n], np.int32).reshape(3, n).T
    out = np.empty((n, 4), np.float32)
    out[:, :3] = np.cumsum(d, axis=0, dtype=np.int64) / 1000.0
    out[:, 3] = np.frombuffer(raw[8 + 12 * n :], np.uint8) / 100.0
    return out


def read_velodyne(path: Path) -> np.ndarray:
    """One scan file -> (N, 4) float32 (x, y, z, reflectance). Raises DatasetError on a malformed file."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: cannot read scan ({err.strerror or err})") from err
    if path.suffix == ".xz":
        return unpack_scan(blob, path)
    if len(blob) % 16 != 0:
        raise DatasetError(f"{path}: size {len(blob)} bytes is not a multiple of 16 (float32 x, y, z, r)")
    return np.frombuffer(blob, dtype=np.float32).reshape(-1, 4).copy()


def read_synthetic_marker(seq_dir: Path) -> dict | None:
    """The :data:`SYNTHETIC_MARKER` of a sequence folder as a dict; None when there is none.

    A marker that is not a JSON object still marks the folder (an empty dict, with a warning).
    """
    path = Path(seq_dir) / SYNTHETIC_MARKER
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        log.warning("%s: unreadable (%s); taking the folder as synthetic all the same", path, err)
        return {}
    return info if isinstance(info, dict) else {}


def read_times(path: Path, n: int) -> np.ndarray:
    """The first ``n`` stamps (s) of ``times.txt`` (``index / 10`` without the file); a one-line
    :class:`DatasetError` for a non-numeric or non-finite stamp (line named) or too few."""
    if not path.is_file():
        return np.arange(n) * 0.1
    try:
        stamps = np.array([float(v) for v in path.read_text(errors="replace").split()], dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: non-numeric timestamp") from err
    if len(stamps) < n:
        raise DatasetError(f"{path}: {len(stamps)} timestamps for {n} scans")
    bad = np.flatnonzero(~np.isfinite(stamps[:n]))
    if len(bad):
        raise DatasetError(f"{path}: value {bad[0] + 1} (the stamp of scan {bad[0]}) is {stamps[bad[0]]}, not a finite time")
    return stamps[:n]


def _is_sample_root(root: Path) -> bool:
    try:
        return Path(root).resolve() == SAMPLE_ROOT
    except OSError:
        return False


def select_positions(n: int, frames: slice | None, where: os.PathLike | str) -> np.ndarray:
    """Scan positions ``frames`` selects of ``n`` (``--frames``, a Python slice); one-line errors
    for a step of 0 or an empty selection."""
    sel = frames if frames is not None else slice(None)
    if sel.step == 0:
        raise ConfigError("--frames: step must not be 0")
    positions = np.arange(n)[sel]
    if len(positions) == 0:
        raise DatasetError(f"{where}: --frames {format_frames(sel)} selects no scans of {n}")
    return positions


def scan_from_file(
    path: Path, read: Callable[[Path], np.ndarray], index: int, stamp: float, vertical_correction_deg: float
) -> Scan:
    """One scan file as a :class:`Scan`: ``read`` gives (N, 4) float32 x, y, z, reflectance.

    A file that cannot be read becomes an empty scan flagged ``"unreadable"`` (with a warning), an
    empty one is flagged ``"empty"``; points with a non-finite coordinate are dropped (counted in a
    warning), a non-finite reflectance reads 0; the vertical correction is applied
    (:func:`correct_vertical_angle`).
    """
    flags: tuple[str, ...] = ()
    try:
        data = read(path)
    except DatasetError as err:
        log.warning("%s; using an empty scan (flagged 'unreadable') in its place", err)
        data, flags = np.zeros((0, 4), dtype=np.float32), ("unreadable",)
    if len(data) == 0 and not flags:
        log.warning("%s: empty scan (0 points)", path)
        flags = ("empty",)
    # One sum is finite exactly when every coordinate is (barring an overflow, which the per-point
    # check then sorts out): ~0.2 ms instead of ~3 ms for the per-point test on a 120k-point scan.
    with np.errstate(over="ignore", invalid="ignore"):
        all_finite = bool(np.isfinite(data[:, :3].sum()))
    if not all_finite:
        finite = np.all(np.isfinite(data[:, :3]), axis=1)
        if not finite.all():
            log.warning("%s: dropped %d NaN or infinite points", path, int((~finite).sum()))
            data = data[finite]
    points = correct_vertical_angle(data[:, :3].astype(np.float64), vertical_correction_deg)
    intensity = np.nan_to_num(data[:, 3], nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
    return Scan(index=index, stamp=stamp, points=points, intensity=intensity, flags=flags)


class ScanFiles:
    """The sequence protocol of a reader over the scan files ``self._files`` (``len``, ``iter``,
    ``seq[i]`` with negative ``i``, ``files``); a reader adds ``_read(i)``, ``i`` in range."""

    _files: list[Path]

    @property
    def files(self) -> list[Path]:
        return list(self._files)

    def __len__(self) -> int:
        return len(self._files)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> Scan:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return self._read(i % len(self))

    def _read(self, i: int) -> Scan:
        raise NotImplementedError


class KittiSequence(ScanFiles):
    """A KITTI odometry sequence read lazily: ``len(seq)``, ``seq[i] -> Scan``, ``iter(seq)``.

    root: KITTI root; seq: sequence name ("00"); frames: a Python slice over scan positions
    (``--frames A:B``); vertical_correction_deg: see :func:`correct_vertical_angle` (0 disables;
    None: KITTI's 0.22 deg, or 0 for a folder written by ``caelo-graph synth``).
    ``synthetic_info``: that folder's :data:`SYNTHETIC_MARKER` as a dict (route, seed, frames...),
    None for any other folder.

    Scan files (``.bin`` or ``.xz``) are taken in :func:`natural_key` order of their names; a
    warning is logged once when that differs from the plain text order (names not zero-padded).
    ``.pcd`` scans (``synth --format pcd``: ``x y z intensity t``, read only where there are no
    ``.bin``/``.xz``) go through :func:`caelo_graph.io.folders.read_scan` and keep their per-point
    time (``Scan.time``). ``seq[i]`` of a file that cannot be read (permissions, a size that is not a
    multiple of 16 bytes, a truncated ``.xz``) logs a warning and returns an empty :class:`Scan`
    (0 points) flagged ``("unreadable",)``, so one bad file does not end a run;
    :func:`read_velodyne` itself raises :class:`DatasetError`.

    ``motion_compensated``: whether the scans are already deskewed: KITTI's odometry scans are
    (its readme); a ``.pcd`` tree, or a synthetic one written with a sweep (``sweep_s`` > 0), is not.
    Vertical correction: a value passed explicitly wins over both defaults.

    ``gt_poses`` (N, 4, 4) float64 is the LiDAR pose T_w_lidar_i in the LiDAR frame of the
    world where the KITTI world is camera 0 of the sequence's first frame; ``gt_poses_camera``
    is the file's camera-frame poses. Both are None for sequences without ground truth.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        seq: str,
        frames: slice | None = None,
        vertical_correction_deg: float | None = None,
    ) -> None:
        self.root = Path(root)
        self.name = str(seq)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: KITTI root not found")
        seq_dir = self.root / "sequences" / self.name
        if not seq_dir.is_dir():
            have = available_sequences(self.root)
            msg = f"{seq_dir}: sequence '{self.name}' not found (available: {', '.join(have) or 'none'})"
            if _is_sample_root(self.root):
                msg += (
                    ": no KITTI root was given, so only the bundled sample was searched;"
                    f" pass --kitti-root PATH or set {ENV_ROOT}"
                )
            raise DatasetError(msg)
        self.synthetic_info = read_synthetic_marker(seq_dir)
        if vertical_correction_deg is None:
            synthetic = self.synthetic_info is not None
            vertical_correction_deg = 0.0 if synthetic else KITTI_VERTICAL_CORRECTION_DEG
        self.vertical_correction_deg = float(vertical_correction_deg)
        velo = seq_dir / "velodyne"
        if not velo.is_dir():
            raise DatasetError(f"{velo}: velodyne folder not found")
        found = [p for p in velo.iterdir() if p.suffix in (".bin", ".xz")]
        found = found or [p for p in velo.iterdir() if p.suffix == ".pcd"]
        all_scans = sorted(found, key=lambda p: natural_key(p.name))
        if not all_scans:
            raise DatasetError(f"{velo}: no .bin or .pcd scans")
        swept = float((self.synthetic_info or {}).get("sweep_s", 0.0) or 0.0) > 0
        self.motion_compensated = all_scans[0].suffix != ".pcd" and not swept
        if all_scans != sorted(found, key=lambda p: p.name):
            shown = ", ".join(p.name for p in all_scans[:3])
            log.warning(
                "%s: scan file names are not zero-padded (text order differs from numeric order);"
                " taking them in numeric order: %s, ...",
                velo,
                shown,
            )
        self.Tr = read_calib_tr(seq_dir / "calib.txt")
        all_stamps = read_times(seq_dir / "times.txt", len(all_scans))
        pose_file = self.root / "poses" / f"{self.name}.txt"
        poses_cam = None
        if pose_file.is_file():
            poses_cam = read_kitti_poses(pose_file)
            if len(poses_cam) != len(all_scans):
                raise PoseFileError(
                    f"{pose_file}: {len(poses_cam)} poses for {len(all_scans)} scans in {velo}"
                )
        positions = select_positions(len(all_scans), frames, velo)
        self.positions = positions
        self._files = [all_scans[k] for k in positions]
        self._stamps = all_stamps[positions]
        self.gt_poses_camera = None if poses_cam is None else poses_cam[positions]
        self.gt_poses = None if poses_cam is None else camera_to_lidar_poses(self.gt_poses_camera, self.Tr)

    @property
    def stamps(self) -> np.ndarray:
        """(N,) float64 seconds of the selected scans (``times.txt``), without reading a scan."""
        return self._stamps.copy()

    def _read(self, i: int) -> Scan:
        if self._files[i].suffix == ".pcd":
            from caelo_graph.io.folders import read_scan

            return read_scan(self._files[i], i, float(self._stamps[i]), self.vertical_correction_deg)
        return scan_from_file(self._files[i], read_velodyne, i, float(self._stamps[i]), self.vertical_correction_deg)

    def to_camera(self, poses_lidar: np.ndarray) -> np.ndarray:
        """Estimated LiDAR poses -> KITTI camera-frame poses for writing ``poses.txt``."""
        return lidar_to_camera_poses(poses_lidar, self.Tr)


# Original KITTI frame numbers whose ground truth has known artifacts (GPS/IMU; the developer set's
# README, ../shared/data/README.md): 00 frames 0-15, 08 frames 0-9. A run that covers any of them is
# pooled apart from the clean ones (the bundled sample, 00 frames 16-35, is clean).
GT_ARTIFACT_FRAMES = {"00": range(0, 16), "08": range(0, 10)}


def has_gt_artifacts(seq: object) -> bool:
    """Whether ``seq`` covers a frame of :data:`GT_ARTIFACT_FRAMES` (frame numbers from the scan
    file names; a sequence whose files are not numbered counts as covering them)."""
    known = GT_ARTIFACT_FRAMES.get(seq.name)
    files = getattr(seq, "files", None)
    if known is None or files is None:
        return False
    try:
        numbers = {int(Path(f).stem) for f in files}
    except ValueError:
        return True
    return any(n in known for n in numbers)
