"""Open a dataset: a KITTI sequence (``"00"``...), the simulated drive (``"synthetic"``), or a PATH
whose dataloader is guessed (:func:`guess_dataloader`): a KITTI tree, a ROS 1/2 bag, a folder of scans.

Guessing, in this order (``--dataloader`` overrides it):

- ``kitti``: a KITTI root (``sequences/``), a sequence folder (``velodyne/`` and ``calib.txt``) or
  its ``velodyne/`` folder;
- ``rosbag``: a ``.bag`` file, a folder of ``.bag`` files, a ROS 2 bag folder (``metadata.yaml``),
  a ``.db3`` or ``.mcap`` file (:mod:`caelo_graph.io.bags`);
- ``folder``: a folder of ``.bin``/``.pcd``/``.ply``/``.npy`` scans (:mod:`caelo_graph.io.folders`).

Vertical correction (``data.vertical_correction_deg``, 0.22 deg by default) is KITTI's
intrinsic-calibration fix: KITTI trees get the config's value (a tree written by ``caelo-graph
synth`` gets 0, see :class:`~caelo_graph.io.kitti.KittiSequence`); every other input gets 0 unless
the value was set explicitly. :func:`open_path` takes that as ``vertical_correction_deg`` (the
CLI passes the config's value when ``--set data.vertical_correction_deg=...`` or the ``--config``
file names the key, so an explicit 0.22 is kept); left None, a value that differs from the
default counts as explicit.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterator, Literal, Protocol, get_args

import numpy as np

from caelo_graph.config import PipelineConfig, explicit_vertical_correction
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.io.kitti import (
    SAMPLE_ROOT,
    SAMPLE_SEQUENCE,
    KittiSequence,
    available_sequences,
    format_frames,
    resolve_root,
)
from caelo_graph.types import Scan

SYNTHETIC = "synthetic"
Dataloader = Literal["kitti", "folder", "rosbag"]
DATALOADERS: tuple[str, ...] = get_args(Dataloader)
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
StampSource = Literal["times.txt", "header", "index", "synthetic"]


class Sequence(Protocol):
    """What the pipeline needs of a dataset: a name, a length, scans by position, optional ground truth.

    ``gt_poses``: (N, 4, 4) float64 LiDAR poses or None.

    Optional attributes the commands read with ``getattr`` (:func:`stamp_source`, :func:`pose_frame`):
    ``stamp_source`` (where ``Scan.stamp`` comes from), ``to_camera`` (LiDAR -> KITTI camera
    poses, when a calibration is known), ``inputs`` (the paths read, which ``--out`` may not be).
    """

    name: str
    gt_poses: np.ndarray | None

    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> Scan: ...
    def __iter__(self) -> Iterator[Scan]: ...


def parse_frames(text: str | None) -> slice | None:
    """``"A:B"`` / ``"A:"`` / ``":B"`` / ``"A:B:S"`` -> slice, as Python slices scan positions.

    Negative values and steps work as in Python (``-5:`` the last five, ``::-1`` reversed); an
    empty or missing ``text`` is None (all scans). Raises :class:`ConfigError` (one line) for
    anything else, including a step of 0. A slice that selects no scans is refused when the
    sequence is opened (:class:`DatasetError`), since that depends on its length.
    """
    if not text:
        return None
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise ConfigError(f"--frames expects A:B (a Python slice), got '{text}'")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError as err:
        raise ConfigError(f"--frames expects integers, got '{text}'") from err
    if len(vals) == 3 and vals[2] == 0:
        raise ConfigError("--frames: step must not be 0")
    return slice(*vals)


def open_sequence(
    seq: str | None,
    cfg: PipelineConfig,
    kitti_root: str | os.PathLike | None = None,
    frames: slice | None = None,
    *,
    path: str | os.PathLike | None = None,
    dataloader: Dataloader | None = None,
    topic: str | None = None,
    vertical_correction_deg: float | None = None,
) -> Sequence:
    """``seq=None`` with no root anywhere gives the bundled sample (sequence 00, frames 16-35).

    With ``path`` the dataloader is guessed from it (or ``dataloader``): see :func:`open_path`.
    """
    if path is not None:
        if kitti_root is not None:
            raise ConfigError("give a PATH or --kitti-root, not both")
        return open_path(path, cfg, dataloader, topic=topic, frames=frames, seq=seq,
                         vertical_correction_deg=vertical_correction_deg)
    if dataloader not in (None, "kitti"):
        raise ConfigError(f"--dataloader {dataloader} needs a PATH")
    if topic is not None:
        raise ConfigError("--topic needs a bag PATH")
    if seq == SYNTHETIC:
        from caelo_graph.sim.synthetic import from_config

        syn = from_config(cfg.synthetic)
        return syn if frames is None else _Sliced(syn, frames)
    root = resolve_root(kitti_root, cfg.data.kitti_root)
    if seq is None:
        seq = SAMPLE_SEQUENCE if root == SAMPLE_ROOT else "00"
    vc = resolve_vertical_correction("kitti", cfg, vertical_correction_deg)
    return KittiSequence(root, seq, frames=frames, vertical_correction_deg=vc)


def kitti_location(path: Path) -> tuple[Path, str | None] | None:
    """``(root, sequence)`` when ``path`` is a KITTI root (sequence None), a sequence folder or its
    ``velodyne/`` folder; None otherwise."""
    if (path / "sequences").is_dir():
        return path, None
    if (path / "velodyne").is_dir() and (path / "calib.txt").is_file():
        return path.parent.parent, path.name
    if path.name == "velodyne" and (path.parent / "calib.txt").is_file():
        return path.parent.parent.parent, path.parent.name
    return None


def guess_dataloader(path: str | os.PathLike) -> Dataloader:
    """The dataloader for ``path`` (see the module docstring); one-line :class:`DatasetError` when
    it is none of them."""
    p = Path(path).expanduser()
    if not p.exists():
        raise DatasetError(f"{p}: not found")
    if p.is_file():
        if p.suffix.lower() in BAG_SUFFIXES:
            return "rosbag"
        raise DatasetError(
            f"{p}: a file that is not a bag ({', '.join(BAG_SUFFIXES)}); give a bag, a folder of scans or a KITTI tree"
        )
    if kitti_location(p) is not None:
        return "kitti"
    if (p / "metadata.yaml").is_file():
        return "rosbag"
    from caelo_graph.io.folders import SCAN_EXTENSIONS

    names = [e.suffix.lower() for e in p.iterdir() if e.is_file()]
    if any(n in SCAN_EXTENSIONS for n in names):
        return "folder"
    if ".bag" in names:
        return "rosbag"
    raise DatasetError(
        f"{p}: not a KITTI tree, a bag or a folder of {'/'.join(SCAN_EXTENSIONS)} scans; "
        "check the path, or pass --dataloader kitti|folder|rosbag"
    )


def resolve_vertical_correction(kind: Dataloader, cfg: PipelineConfig, explicit: float | None) -> float | None:
    """The vertical correction (deg) for a dataloader: ``explicit`` when given; else the config's
    value when the user set it (:func:`caelo_graph.config.explicit_vertical_correction`); else
    None for KITTI trees (the reader's default: 0.22 deg, 0 for a tree written by
    ``caelo-graph synth``) and 0 for other inputs."""
    if explicit is not None:
        return float(explicit)
    value = explicit_vertical_correction(cfg)
    if value is not None:
        return value
    return None if kind == "kitti" else 0.0


def open_path(
    path: str | os.PathLike,
    cfg: PipelineConfig,
    dataloader: Dataloader | None = None,
    *,
    topic: str | None = None,
    frames: slice | None = None,
    seq: str | None = None,
    vertical_correction_deg: float | None = None,
) -> Sequence:
    """Open ``path`` with ``dataloader`` (None: :func:`guess_dataloader`).

    topic: the bag's PointCloud2 topic (None: the only one). seq: the sequence of a KITTI root
    (None: 00, or the bundled sample's). vertical_correction_deg: see
    :func:`resolve_vertical_correction`. Raises one-line :class:`ConfigError` / :class:`DatasetError`.
    """
    p = Path(path).expanduser()
    kind = dataloader or guess_dataloader(p)
    if kind not in DATALOADERS:
        raise ConfigError(f"--dataloader must be one of {', '.join(DATALOADERS)}, got '{kind}'")
    if topic is not None and kind != "rosbag":
        raise ConfigError(f"--topic is for bags; {p} is read as '{kind}'")
    if seq is not None and kind != "kitti":
        raise ConfigError(f"--seq is for KITTI trees; {p} is read as '{kind}'")
    vc = resolve_vertical_correction(kind, cfg, vertical_correction_deg)
    if kind == "kitti":
        where = kitti_location(p)
        if where is None:
            raise DatasetError(f"{p}: not a KITTI tree (no sequences/, nor velodyne/ beside calib.txt)")
        root, named = where
        if named is not None and seq is not None and seq != named:
            raise ConfigError(f"--seq {seq} differs from the sequence folder {p} ({named})")
        name = seq or named
        if name is None:
            have = available_sequences(root)
            name = SAMPLE_SEQUENCE if root.resolve() == SAMPLE_ROOT else ("00" if "00" in have or not have else have[0])
        return KittiSequence(root, name, frames=frames, vertical_correction_deg=vc)
    if kind == "rosbag":
        from caelo_graph.io.bags import BagSequence

        return BagSequence(p, topic=topic, frames=frames, vertical_correction_deg=vc)
    from caelo_graph.io.folders import FolderSequence

    return FolderSequence(p, frames=frames, vertical_correction_deg=vc)


def stamp_source(seq: Sequence) -> StampSource:
    """Where the sequence's ``Scan.stamp`` come from: ``times.txt`` (KITTI), ``header`` (bags),
    ``synthetic`` (the simulation's clock) or ``index`` (``index / 10`` s, no stamps in the data)."""
    declared = getattr(seq, "stamp_source", None)
    if declared:
        return declared
    base = getattr(seq, "base", seq)
    if isinstance(base, KittiSequence):
        return "times.txt" if (base.root / "sequences" / base.name / "times.txt").is_file() else "index"
    if base.name == SYNTHETIC:
        return "synthetic"
    return "index"


def dataloader_name(seq: Sequence) -> str:
    """``kitti``, ``rosbag``, ``folder`` or ``synthetic``: which reader the sequence comes from."""
    declared = getattr(seq, "dataloader", None)
    if declared:
        return declared
    base = getattr(seq, "base", seq)
    if isinstance(base, KittiSequence):
        return "kitti"
    return SYNTHETIC if base.name == SYNTHETIC else type(base).__name__


def pose_frame(seq: Sequence) -> Literal["camera", "lidar"]:
    """The frame ``poses.txt`` is written in: ``camera`` when a KITTI calibration is known
    (``seq.to_camera``), else ``lidar`` (the sensor's)."""
    return "camera" if getattr(seq, "to_camera", None) is not None else "lidar"


class _Sliced:
    """A slice of another sequence, re-indexed from 0."""

    def __init__(self, base: Sequence, frames: slice) -> None:
        self.base = base
        self.name = base.name
        if frames.step == 0:
            raise ConfigError("--frames: step must not be 0")
        self.positions = np.arange(len(base))[frames]
        if len(self.positions) == 0:
            raise DatasetError(f"{base.name}: --frames {format_frames(frames)} selects no scans of {len(base)}")
        gt = base.gt_poses
        self.gt_poses = None if gt is None else gt[self.positions]
        self.motion_compensated = bool(getattr(base, "motion_compensated", False))

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, i: int) -> Scan:
        s = self.base[int(self.positions[i])]
        return dataclasses.replace(s, index=i)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]
