"""Open a sequence by name: a KITTI sequence (``"00"``...) or the simulated drive (``"synthetic"``)."""

from __future__ import annotations

import os
from typing import Iterator, Protocol

import numpy as np

from caelo_graph.config import PipelineConfig
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.io.kitti import SAMPLE_ROOT, SAMPLE_SEQUENCE, KittiSequence, format_frames, resolve_root
from caelo_graph.types import Scan

SYNTHETIC = "synthetic"


class Sequence(Protocol):
    """What the pipeline needs of a dataset: a name, a length, scans by position, optional ground truth.

    ``gt_poses``: (N, 4, 4) float64 LiDAR poses or None.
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
) -> Sequence:
    """``seq=None`` with no root anywhere gives the bundled sample (sequence 00, frames 16-35)."""
    if seq == SYNTHETIC:
        from caelo_graph.synthetic import SyntheticSequence

        syn = SyntheticSequence(
            frames=cfg.synthetic.frames, seed=cfg.synthetic.seed, range_noise_m=cfg.synthetic.range_noise_m
        )
        return syn if frames is None else _Sliced(syn, frames)
    root = resolve_root(kitti_root, cfg.data.kitti_root)
    if seq is None:
        seq = SAMPLE_SEQUENCE if root == SAMPLE_ROOT else "00"
    return KittiSequence(root, seq, frames=frames, vertical_correction_deg=cfg.data.vertical_correction_deg)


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

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, i: int) -> Scan:
        s = self.base[int(self.positions[i])]
        return Scan(index=i, stamp=s.stamp, points=s.points, intensity=s.intensity, flags=s.flags)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]
