"""Write a drive in the KITTI odometry layout, so that every tool reads the same scans.

Layout (``caelo-graph synth``; read back by :class:`caelo_graph.io.kitti.KittiSequence`)::

    ROOT/sequences/SS/velodyne/NNNNNN.bin    float32 x, y, z, reflectance a point (LiDAR frame, m)
    ROOT/sequences/SS/calib.txt              P0..P3 and Tr (velodyne -> camera 0) of KITTI's 00
    ROOT/sequences/SS/times.txt              one stamp a line (seconds, as KITTI's: %e)
    ROOT/sequences/SS/caelo-synthetic.json   the marker: what was simulated (route, seed, frames...)
    ROOT/poses/SS.txt                        ground truth in the camera-0 frame, 12 numbers a line

Poses: ``P_i = Tr @ T_lidar_i @ inv(Tr)`` (:func:`caelo_graph.io.kitti.lidar_to_camera_poses`)
at full precision (``repr``), so the reader gives the LiDAR poses back to ~1e-13 m, with
:data:`KITTI_00_TR` as ``Tr``. The marker makes our reader default the vertical correction to 0
for this folder (simulated scans need no KITTI fix; a value the user sets still wins); what
KISS-ICP's own loader does with these trees is in docs/design/io.md.

Safety: the free space is checked first; the sequence is staged beside its target and moved into
place when complete, so an error (a full disk: one line naming the scan) or a stop leaves ROOT as
it was; only what synth wrote is ever replaced (:func:`check_target`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.errors import ConfigError, OutputError
from caelo_graph.io.files import atomic_path, write_text_atomic
from caelo_graph.io.kitti import SYNTHETIC_MARKER, lidar_to_camera_poses, read_synthetic_marker
from caelo_graph.io.poses import write_kitti_poses
from caelo_graph.se3 import project_to_so3

#: Written in the marker's ``written_by``.
WRITER = "caelo-graph synth"

#: ``--name`` defaults by route: outside KITTI's 00-21, so no real sequence is shadowed.
DEFAULT_NAMES: dict[str, str] = {"open": "90", "loop": "91", "reverse": "92"}

#: Camera projections P0..P3 of KITTI odometry sequence 00's calib.txt (3 x 4, row-major).
KITTI_00_P: dict[str, tuple[float, ...]] = {
    "P0": (718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P1": (718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P2": (718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0,
           0.003779761),
    "P3": (718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0,
           0.004915215),
}
_KITTI_00_TR_RAW = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
])
#: (4, 4) velodyne -> camera 0 of KITTI's sequence 00, the rotation projected onto SO(3): it
#: differs from KITTI's by 5e-8, and KITTI's own is orthonormal only to 1e-7, which would cost
#: 1e-7 x the distance on the way back to LiDAR poses. Written at full precision.
KITTI_00_TR = np.eye(4)
KITTI_00_TR[:3, :3] = project_to_so3(_KITTI_00_TR_RAW[:, :3])
KITTI_00_TR[:3, 3] = _KITTI_00_TR_RAW[:, 3]
KITTI_00_TR.flags.writeable = False

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
#: What synth writes inside ``sequences/SS`` (besides ``velodyne/``); ``--overwrite`` replaces these only.
#: origin.txt: frame 0's pose in the scene's frame (one KITTI row, camera frame as poses/SS.txt),
#: written for a drive that has ``origin_pose``, so that drives through one scene compare.
SEQUENCE_FILES = ("times.txt", "calib.txt", "origin.txt", SYNTHETIC_MARKER)
_SCAN = re.compile(r"[0-9]{6}\.(bin|pcd)")
#: Scan file formats: KITTI's ``.bin``, or a binary ``.pcd`` with ``x y z intensity t``.
SCAN_FORMATS = ("bin", "pcd")
#: Bytes a frame costs beside its scan: its lines in times.txt and poses/SS.txt, its directory entry.
FRAME_OVERHEAD = 512


@dataclass(frozen=True)
class ExportResult:
    """What :func:`write_kitti_sequence` did.

    sequence_dir, poses_file: where the sequence and its ground truth went (None when
    interrupted: nothing written; poses_file None for a drive without ground truth); frames: scans
    written (or done before the stop); scan_bytes: their size; seconds: wall time.
    """

    sequence_dir: Path | None
    poses_file: Path | None
    frames: int
    scan_bytes: int
    seconds: float
    interrupted: bool = False


def check_name(name: str) -> str:
    """A sequence name usable as a folder and a ``--seq``: up to 100 letters, digits, ``_.-``; not
    ``synthetic`` (``--seq synthetic`` means the simulation itself). One-line ConfigError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name in (".", ".."):
        raise ConfigError(f"--name: {name!r} is not a sequence name (up to 100 letters, digits, '_', '.', '-')")
    if name == "synthetic":
        raise ConfigError("--name: 'synthetic' would be read as the simulation itself; choose another")
    return name


def _is_ours(seq_dir: Path) -> bool:
    info = read_synthetic_marker(seq_dir)
    return info is not None and info.get("written_by") == WRITER


def check_target(root: str | os.PathLike, name: str, overwrite: bool = False) -> tuple[Path, Path]:
    """``(ROOT/sequences/SS, ROOT/poses/SS.txt)`` when the sequence may be written there; else a
    one-line :class:`OutputError`, with nothing written.

    A non-empty ``sequences/SS`` needs ``overwrite`` and the marker (written by synth); ``overwrite``
    then replaces only what synth wrote (``velodyne/``, :data:`SEQUENCE_FILES`), refused when
    ``velodyne/`` holds other files. An existing ``poses/SS.txt`` is refused on the same terms.
    """
    name = check_name(name)
    try:
        return _check_target(Path(root).expanduser(), name, overwrite)
    except RuntimeError:  # Python < 3.13: a link loop
        raise OutputError(f"--out {root}: a loop of symbolic links") from None
    except OSError as err:
        raise OutputError(f"--out {root}: {err.strerror or err}") from None


def _check_target(root: Path, name: str, overwrite: bool) -> tuple[Path, Path]:
    root.resolve()
    if root.exists() and not root.is_dir():
        raise OutputError(f"{root}: exists and is not a folder")
    for sub in ("sequences", "poses"):
        if (root / sub).exists() and not (root / sub).is_dir():
            raise OutputError(f"{root / sub}: exists and is not a folder")
    seq_dir, poses_file = root / "sequences" / name, root / "poses" / f"{name}.txt"
    ours = seq_dir.is_dir() and _is_ours(seq_dir)
    if seq_dir.exists() or seq_dir.is_symlink():
        if not seq_dir.is_dir() or seq_dir.is_symlink():
            raise OutputError(f"{seq_dir}: exists and is not a folder; choose another --name")
        if any(seq_dir.iterdir()):
            if not ours:
                raise OutputError(f"{seq_dir}: exists, is not empty and was not written by {WRITER}; "
                                  "choose another --name")
            if not overwrite:
                raise OutputError(f"{seq_dir}: exists (written by {WRITER}); --overwrite replaces it")
            _check_scans_are_ours(seq_dir)
    if poses_file.exists() or poses_file.is_symlink():
        if not poses_file.is_file() or poses_file.is_symlink():
            raise OutputError(f"{poses_file}: exists and is not a file; choose another --name")
        if not (ours and overwrite):
            raise OutputError(f"{poses_file}: exists and does not belong to a sequence written by "
                              f"{WRITER}; choose another --name")
    return seq_dir, poses_file


def _check_scans_are_ours(seq_dir: Path) -> None:
    """``overwrite`` replaces ``velodyne/`` as a whole: refused when it holds anything but the
    ``NNNNNN.bin`` scans synth wrote (the marker's ``frames``), or is not a plain folder."""
    velo = seq_dir / "velodyne"
    if not velo.exists() and not velo.is_symlink():
        return
    if velo.is_symlink() or not velo.is_dir():
        raise OutputError(f"{velo}: is not the folder {WRITER} wrote; choose another --name")
    frames = int((read_synthetic_marker(seq_dir) or {}).get("frames", 0))
    theirs = sorted(e.name for e in velo.iterdir()
                    if not (_SCAN.fullmatch(e.name) and int(e.name[:6]) < frames and e.is_file()))
    if theirs:
        raise OutputError(f"{velo} holds files {WRITER} did not write ({', '.join(theirs[:3])}); "
                          "move them away or choose another --name")


def check_free_space(root: Path, frames: int, scan_bytes: int) -> None:
    """Refuse, before anything is written, a drive whose ``frames`` scans of ``scan_bytes`` each
    (and :data:`FRAME_OVERHEAD`) do not fit the free space of the disk holding ``root``."""
    need = frames * (scan_bytes + FRAME_OVERHEAD)
    where = root
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    if need > free:
        raise OutputError(f"{root}: {frames} scans need about {need / 1e6:,.0f} MB, the disk has "
                          f"{free / 1e6:,.0f} MB free; give fewer --frames or another --out")


def write_scan(path: Path, rec: np.ndarray) -> None:
    """One scan as KITTI's ``.bin``: the float32 rows as they are."""
    rec.tofile(path)


def write_scan_pcd(path: Path, rec: np.ndarray) -> None:
    """One scan as a binary PCD with fields ``x y z intensity t`` (float32; ``t``: each point's
    time in seconds from the scan's start)."""
    n = len(rec)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity t\n"
              "SIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(rec, dtype="<f4").tobytes())


def calib_text(Tr: np.ndarray = KITTI_00_TR) -> str:
    """calib.txt as KITTI's: P0..P3 (sequence 00's) and ``Tr`` (3 x 4, full precision)."""
    lines = [f"{key}: " + " ".join(f"{v:.12e}" for v in vals) for key, vals in KITTI_00_P.items()]
    lines.append("Tr: " + " ".join(repr(float(v)) for v in np.asarray(Tr)[:3, :4].ravel()))
    return "\n".join(lines) + "\n"


def _times_text(stamps: np.ndarray) -> str:
    """times.txt: KITTI's %e format where it gives the stamp back exactly, else repr."""
    out = []
    for t in np.asarray(stamps, dtype=np.float64):
        text = f"{t:e}"
        out.append(text if float(text) == t else repr(float(t)))
    return "\n".join(out) + "\n"


def write_kitti_sequence(
    seq: Any,
    root: str | os.PathLike,
    name: str,
    *,
    overwrite: bool = False,
    info: dict[str, Any] | None = None,
    Tr: np.ndarray = KITTI_00_TR,
    on_start: Callable[[], None] | None = None,
    on_frame: Callable[[int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    fmt: str = "bin",
) -> ExportResult:
    """Write ``seq`` as ``ROOT/sequences/SS`` and ``ROOT/poses/SS.txt`` (see the module docstring).

    seq: any sequence of scans (``len``, ``seq[i]`` -> Scan with points (N, 3) LiDAR frame,
    intensity (N,)), with ``gt_poses`` (N, 4, 4) LiDAR poses ``T_w_lidar_i`` or None (no poses
    file then) and optionally ``stamps`` (N,) seconds (else each scan's ``stamp``). Points are
    stored as float32. info: what to record in the marker (route, seed...). Tr: the calibration
    (4, 4) velodyne -> camera 0 written to calib.txt and used for the poses. on_start(): once the
    target and the free space are checked, before anything is written. on_frame(i): after
    scan i is written. should_stop(): checked between scans; when it turns true nothing is
    written and the result says ``interrupted``. fmt: ``bin`` (``NNNNNN.bin``) or ``pcd``
    (``NNNNNN.pcd``: x, y, z, intensity and ``t``, each point's ``Scan.time``, 0 without one).

    Refusals (:func:`check_target`) are one-line :class:`OutputError` / :class:`ConfigError`
    before anything is written.
    """
    t0 = time.perf_counter()
    if fmt not in SCAN_FORMATS:
        raise ConfigError(f"synth --format {fmt!r}: not one of {', '.join(SCAN_FORMATS)}")
    seq_dir, poses_file = check_target(root, name, overwrite)
    n = len(seq)
    if n < 1:
        raise ConfigError("synth: the drive has no frames")
    first = seq[0]
    check_free_space(Path(root).expanduser(), n, (20 if fmt == "pcd" else 16) * len(first.points))
    if on_start is not None:
        on_start()
    gt = getattr(seq, "gt_poses", None)
    stamps = getattr(seq, "stamps", None)
    created = [p for p in (seq_dir.parent.parent, seq_dir.parent, poses_file.parent) if not p.exists()]
    done = False
    staging: Path | None = None
    try:
        for p in (seq_dir.parent, poses_file.parent):
            p.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{name}.synth-", dir=seq_dir.parent))
        stage = staging / name  # one level down: no reader takes the staging folder for a sequence
        size, seen = _write_scans(seq, first, stage / "velodyne", seq_dir, should_stop, on_frame, fmt)
        if len(seen) < n or (should_stop is not None and should_stop()):
            return ExportResult(None, None, len(seen), size, time.perf_counter() - t0, interrupted=True)
        write_text_atomic(stage / "times.txt", _times_text(seen if stamps is None else stamps))
        write_text_atomic(stage / "calib.txt", calib_text(Tr))
        origin = getattr(seq, "origin_pose", None)
        if origin is not None:
            write_kitti_poses(stage / "origin.txt", lidar_to_camera_poses(np.asarray(origin)[None], Tr))
        marker = {"written_by": WRITER, "frames": n, "vertical_correction_deg": 0.0,
                  "calibration": "KITTI 00 (Tr's rotation orthonormalised)", **(info or {})}
        write_text_atomic(stage / SYNTHETIC_MARKER, json.dumps(marker, indent=2) + "\n")
        _commit(stage, seq_dir, staging / "replaced", poses_file, gt, Tr)
        done = True
        return ExportResult(seq_dir, poses_file if gt is not None else None, n, size,
                            time.perf_counter() - t0)
    except OSError as err:
        raise OutputError(f"{seq_dir}: cannot write ({err.strerror or err}); nothing written") from None
    except OutputError as err:
        if staging is None or "nothing written" in str(err):
            raise
        raise OutputError(f"{str(err).replace(str(staging / name), str(seq_dir))}; nothing written") from None
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if not done:
            for p in reversed(created):  # folders this call made, if still empty
                try:
                    p.rmdir()
                except OSError:
                    pass


def _write_scans(seq: Any, first: Any, velo: Path, seq_dir: Path, should_stop: Callable[[], bool] | None,
                 on_frame: Callable[[int], None] | None, fmt: str = "bin") -> tuple[int, list[float]]:
    """Write the scans into ``velo`` (made here) until done or ``should_stop()``: (bytes, stamps
    of the scans written). A failed write is a one-line :class:`OutputError` naming the scan."""
    velo.mkdir(parents=True)
    size = 0
    seen: list[float] = []
    for i in range(len(seq)):
        if should_stop is not None and should_stop():
            break
        scan = first if i == 0 else seq[i]
        rec = np.empty((len(scan.points), 5 if fmt == "pcd" else 4), dtype=np.float32)
        rec[:, :3] = scan.points
        rec[:, 3] = scan.intensity
        if fmt == "pcd":
            rec[:, 4] = 0.0 if scan.time is None else scan.time
        try:
            if fmt == "pcd":
                write_scan_pcd(velo / f"{i:06d}.pcd", rec)
            else:
                write_scan(velo / f"{i:06d}.bin", rec)
        except OSError as err:
            raise OutputError(f"{seq_dir}: scan {i}: cannot write ({err.strerror or err}); nothing written") from None
        size += rec.nbytes
        seen.append(float(scan.stamp))
        if on_frame is not None:
            on_frame(i)
    return size, seen


def _commit(stage: Path, seq_dir: Path, old: Path, poses_file: Path, gt: np.ndarray | None,
            Tr: np.ndarray) -> None:
    """Move the staged sequence into place (an earlier one of ours to ``old``, inside the staging
    folder, which the caller removes), then the poses file, which was written beforehand."""
    if gt is None:
        _swap(stage, seq_dir, old)
        if poses_file.exists():
            poses_file.unlink()  # check_target allowed it: it belonged to our earlier sequence
        return
    with atomic_path(poses_file) as tmp:
        write_kitti_poses(tmp, lidar_to_camera_poses(np.asarray(gt, dtype=np.float64), Tr))
        _swap(stage, seq_dir, old)


def _swap(stage: Path, seq_dir: Path, old: Path) -> None:
    """Move ``stage`` into place. A new or empty ``seq_dir``: one rename. An earlier sequence of
    ours: its ``velodyne/`` and :data:`SEQUENCE_FILES` move to ``old`` and the new ones take their
    place, the marker last; anything else in ``seq_dir`` (the user's notes) stays where it is.
    When a rename fails the earlier entries are put back."""
    if not (seq_dir.is_dir() and any(seq_dir.iterdir())):
        os.rename(stage, seq_dir)
        return
    entries = ("velodyne", *SEQUENCE_FILES)
    old.mkdir()
    moved: list[str] = []
    placed: list[str] = []
    try:
        for e in entries:
            if (seq_dir / e).exists() or (seq_dir / e).is_symlink():
                os.rename(seq_dir / e, old / e)
                moved.append(e)
        for e in entries:
            if (stage / e).exists():  # origin.txt only for a drive that has one
                os.rename(stage / e, seq_dir / e)
                placed.append(e)
    except BaseException:
        for e in placed:
            os.rename(seq_dir / e, stage / e)
        for e in moved:
            os.rename(old / e, seq_dir / e)
        raise
