"""A folder of scan files, one scan a file, in natural order (``scan_2`` before ``scan_10``).

Formats, by extension:

- ``.bin``: KITTI's float32 records x, y, z, reflectance (:func:`caelo_graph.io.kitti.read_velodyne`);
- ``.pcd``, ``.ply``: :func:`caelo_graph.io.pointclouds.read_point_cloud`: numpy readers of the
  common variants (binary, ascii, PCD binary_compressed), Open3D's tensor readers
  (``open3d.t.io.read_point_cloud``) for the rest; the ``intensity`` (or ``reflectance``,
  ``reflectivity``, ``scalar_intensity``, ``i``) field is kept as recorded where present, else
  zeros; a ``ring`` (``channel``, ``line``) field fills ``Scan.ring``, a time field
  (:func:`caelo_graph.frontend.deskew.time_from_fields`) ``Scan.time``;
- ``.npy``: an (N, 3) or (N, >= 4) array (column 3: intensity), or a structured array with fields
  x, y, z (and intensity, ring, time).

A folder holds one of these kinds (a mix is a one-line :class:`DatasetError` naming the counts).
Scans load lazily, one at a time, in :func:`caelo_graph.io.kitti.natural_key` order of the file
names. A file that cannot be read is an empty scan flagged ``"unreadable"`` (logged), as in the
KITTI reader; non-finite points are dropped. Stamps are ``index / 10`` s (no stamps in the files;
``stamp_source = "index"``). Points are (N, 3) float64 in the sensor frame; ``gt_poses`` is None.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections import Counter
from pathlib import Path

import numpy as np

from caelo_graph.errors import DatasetError
from caelo_graph.frontend.deskew import time_from_fields
from caelo_graph.io.kitti import ScanFiles, natural_key, read_velodyne, scan_from_file, select_positions
from caelo_graph.io.pointclouds import INTENSITY_FIELDS, RING_FIELDS, read_point_cloud
from caelo_graph.types import Scan

log = logging.getLogger(__name__)

SCAN_EXTENSIONS = (".bin", ".pcd", ".ply", ".npy")
FRAME_RATE_HZ = 10.0


def scan_files(folder: Path) -> list[Path]:
    """The scan files of ``folder`` (one kind of :data:`SCAN_EXTENSIONS`) in natural order.

    Raises :class:`DatasetError` when there are none or several kinds.
    """
    if not folder.is_dir():
        raise DatasetError(f"{folder}: folder not found")
    found = [p for p in folder.iterdir() if p.suffix.lower() in SCAN_EXTENSIONS and p.is_file()]
    kinds = Counter(p.suffix.lower() for p in found)
    if not kinds:
        raise DatasetError(f"{folder}: no {'/'.join(SCAN_EXTENSIONS)} scan files")
    if len(kinds) > 1:
        listing = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
        raise DatasetError(f"{folder}: holds several kinds of scan files ({listing}); keep one kind per folder")
    return sorted(found, key=lambda p: natural_key(p.name))


def _npy_array(path: Path) -> np.ndarray:
    """The array of a ``.npy`` file, memory-mapped (``np.load(mmap_mode="r")``): a header claiming
    more data than the file holds is refused before anything is allocated. A one-line
    :class:`DatasetError` for anything else (an empty file, an ``.npz`` archive, pickled objects)."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise DatasetError(f"{path}: not a numpy .npy array ({err})") from None
    if not isinstance(arr, np.ndarray):  # np.load opens a zip (.npz) whatever its name
        arr.close()
        raise DatasetError(f"{path}: an .npz archive, not a numpy .npy array")
    return arr


Columns = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]  # xyzi, ring, time


def _npy_scan(path: Path) -> Columns:
    arr = _npy_array(path)
    if arr.dtype.names:
        if not {"x", "y", "z"} <= set(arr.dtype.names):
            raise DatasetError(f"{path}: structured array without x, y, z fields ({', '.join(arr.dtype.names)})")
        out = np.zeros((arr.size, 4), np.float64)
        for k, c in enumerate("xyz"):
            out[:, k] = arr[c].reshape(-1)
        name = next((n for n in INTENSITY_FIELDS if n in arr.dtype.names), None)
        if name is not None:
            out[:, 3] = arr[name].reshape(-1)
        ring = next((n for n in RING_FIELDS if n in arr.dtype.names), None)
        time = time_from_fields(lambda c: arr[c].reshape(-1), arr.dtype.names)
        return out, None if ring is None else arr[ring].reshape(-1).astype(np.int32), time
    if arr.ndim != 2 or arr.shape[1] < 3 or arr.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: expected an (N, 3) or (N, 4) numeric array, got {arr.dtype} {arr.shape}")
    out = np.zeros((len(arr), 4), np.float64)
    out[:, : min(arr.shape[1], 4)] = arr[:, :4]
    return out, None, None


def read_scan_fields(path: str | os.PathLike) -> Columns:
    """One scan file -> ``(xyzi, ring, time)``: :func:`read_scan_columns` and the (N,) float32
    seconds of each row from the earliest (None without a time field; ``.bin`` has none)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".bin":
        return read_velodyne(path), None, None
    if ext == ".npy":
        return _npy_scan(path)
    if ext in (".pcd", ".ply"):
        cols = read_point_cloud(path)
        return cols.xyzi, cols.ring, cols.time
    raise DatasetError(f"{path}: unknown scan format '{ext}' (expected {', '.join(SCAN_EXTENSIONS)})")


def read_scan_columns(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """One scan file -> ``(xyzi, ring)``: (N, 4) x, y, z, intensity (float32 for ``.bin``, float32 or
    float64 for ``.pcd``/``.ply`` (:class:`~caelo_graph.io.pointclouds.PointColumns`), float64 for
    ``.npy``; rows as stored) and the (N,) int32 ring of each row, or None without a ring field.

    Raises :class:`DatasetError` for a file that cannot be read.
    """
    return read_scan_fields(path)[:2]


def read_scan_file(path: str | os.PathLike) -> np.ndarray:
    """One scan file -> (N, 4) (x, y, z, intensity), float32 or float64 (:func:`read_scan_columns`
    without the ring). Raises :class:`DatasetError` for a file that
    cannot be read."""
    return read_scan_columns(path)[0]


def read_scan(path: Path, index: int, stamp: float, vertical_correction_deg: float) -> Scan:
    """One scan file as a :class:`Scan` (:func:`caelo_graph.io.kitti.scan_from_file`'s rules:
    unreadable and empty flags, non-finite points dropped), ``ring`` and ``time`` filled where the
    file has them."""
    read: dict[str, Columns] = {}

    def columns(p: Path) -> np.ndarray:
        read["data"] = read_scan_fields(p)
        return read["data"][0]

    scan = scan_from_file(path, columns, index, stamp, vertical_correction_deg)
    data, ring, time = read.get("data", (None, None, None))
    if (ring is None and time is None) or data is None or "unreadable" in scan.flags:
        return scan
    if len(data) != len(scan.points):  # scan_from_file dropped the non-finite points
        finite = np.all(np.isfinite(data[:, :3]), axis=1)
        ring = None if ring is None else ring[finite]
        time = None if time is None else time[finite]
    return dataclasses.replace(scan, ring=ring, time=time)


class FolderSequence(ScanFiles):
    """The scans of a folder, read lazily: ``len(seq)``, ``seq[i] -> Scan``, ``iter(seq)``.

    folder: the folder; frames: a Python slice over the files in natural order;
    vertical_correction_deg: see :func:`caelo_graph.io.kitti.correct_vertical_angle` (default 0).
    """

    stamp_source = "index"
    pose_frame = "lidar"
    dataloader = "folder"
    motion_compensated = False  # scans as a sensor wrote them (KITTI's odometry tree: KittiSequence)

    def __init__(
        self, folder: str | os.PathLike, frames: slice | None = None, vertical_correction_deg: float = 0.0
    ) -> None:
        self.folder = Path(folder).expanduser()
        self.inputs = [self.folder]
        self.name = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.folder.resolve().name) or "scans"
        self.gt_poses: np.ndarray | None = None
        self.vertical_correction_deg = float(vertical_correction_deg)
        all_files = scan_files(self.folder)
        names = [p.name for p in all_files]
        if names != sorted(names):
            log.warning("%s: file names are not zero-padded; taking them in numeric order: %s, ...",
                        self.folder, ", ".join(names[:3]))
        positions = select_positions(len(all_files), frames, self.folder)
        self.positions = positions
        self._files = [all_files[k] for k in positions]

    def _read(self, i: int) -> Scan:
        return read_scan(self._files[i], i, float(self.positions[i]) / FRAME_RATE_HZ, self.vertical_correction_deg)
