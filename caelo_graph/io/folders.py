"""A folder of scan files, one scan a file, in natural order (``scan_2`` before ``scan_10``).

Formats, by extension:

- ``.bin``: KITTI's float32 records x, y, z, reflectance (:func:`caelo_graph.io.kitti.read_velodyne`);
- ``.pcd``, ``.ply``: Open3D's tensor readers (``open3d.t.io.read_point_cloud``); the
  ``intensity`` (or ``reflectance``, ``reflectivity``, ``scalar_intensity``) attribute is kept
  where present, else zeros;
- ``.npy``: an (N, 3) or (N, >= 4) array (column 3: intensity), or a structured array with fields
  x, y, z (and intensity).

A folder holds one of these kinds (a mix is a one-line :class:`DatasetError` naming the counts).
Scans load lazily, one at a time, in :func:`caelo_graph.io.kitti.natural_key` order of the file
names. A file that cannot be read is an empty scan flagged ``"unreadable"`` (logged), as in the
KITTI reader; non-finite points are dropped. Stamps are ``index / 10`` s (no stamps in the files;
``stamp_source = "index"``). Points are (N, 3) float64 in the sensor frame; ``gt_poses`` is None.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from caelo_graph.errors import DatasetError
from caelo_graph.io.kitti import natural_key, read_velodyne, scan_from_file, select_positions
from caelo_graph.types import Scan

log = logging.getLogger(__name__)

SCAN_EXTENSIONS = (".bin", ".pcd", ".ply", ".npy")
FRAME_RATE_HZ = 10.0
_INTENSITY = ("intensity", "reflectance", "reflectivity", "scalar_intensity", "i")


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


def _open3d_scan(path: Path) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        if path.stat().st_size == 0:
            return np.zeros((0, 4), np.float32)
        raise DatasetError(f"{path}: Open3D cannot read it")
    xyz = cloud.point["positions"].numpy()
    out = np.zeros((len(xyz), 4), np.float64)
    out[:, :3] = xyz
    name = next((n for n in _INTENSITY if n in cloud.point), None)
    if name is not None:
        out[:, 3] = cloud.point[name].numpy().reshape(len(xyz), -1)[:, 0]
    return out


def _npy_scan(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: not a numpy .npy array ({err})") from None
    if arr.dtype.names:
        if not {"x", "y", "z"} <= set(arr.dtype.names):
            raise DatasetError(f"{path}: structured array without x, y, z fields ({', '.join(arr.dtype.names)})")
        out = np.zeros((arr.size, 4), np.float64)
        for k, c in enumerate("xyz"):
            out[:, k] = arr[c].reshape(-1)
        name = next((n for n in _INTENSITY if n in arr.dtype.names), None)
        if name is not None:
            out[:, 3] = arr[name].reshape(-1)
        return out
    if arr.ndim != 2 or arr.shape[1] < 3 or arr.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: expected an (N, 3) or (N, 4) numeric array, got {arr.dtype} {arr.shape}")
    out = np.zeros((len(arr), 4), np.float64)
    out[:, : min(arr.shape[1], 4)] = arr[:, :4]
    return out


def read_scan_file(path: str | os.PathLike) -> np.ndarray:
    """One scan file -> (N, 4) (x, y, z, intensity), float32 for ``.bin``, float64 otherwise.

    Raises :class:`DatasetError` for a file that cannot be read.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".bin":
        return read_velodyne(path)
    if ext == ".npy":
        return _npy_scan(path)
    if ext in (".pcd", ".ply"):
        try:
            return _open3d_scan(path)
        except OSError as err:
            raise DatasetError(f"{path}: cannot read scan ({err.strerror or err})") from None
    raise DatasetError(f"{path}: unknown scan format '{ext}' (expected {', '.join(SCAN_EXTENSIONS)})")


class FolderSequence:
    """The scans of a folder, read lazily: ``len(seq)``, ``seq[i] -> Scan``, ``iter(seq)``.

    folder: the folder; frames: a Python slice over the files in natural order;
    vertical_correction_deg: see :func:`caelo_graph.io.kitti.correct_vertical_angle` (default 0).
    """

    stamp_source = "index"
    pose_frame = "lidar"
    dataloader = "folder"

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
        i = i % len(self)
        return scan_from_file(self._files[i], read_scan_file, i, float(self.positions[i]) / FRAME_RATE_HZ,
                              self.vertical_correction_deg)
