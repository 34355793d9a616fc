"""The ``train`` section: the options of an unsupervised training run of either CAE.

The options both nets share sit at the top (``train.epochs``, ``train.lr``, ...); those whose
good values differ by net sit in ``train.cae2d``, ``train.cae3d`` and ``train.distil3d``
(``train.cae3d.batch_size``), so one config file serves ``train cae2d``, ``train cae3d`` and
``train distil3d``. The loss choices behind
``masked`` and ``pos_weight`` are in ``docs/design/training.md``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Literal

from caelo_graph.config.rules import Count, NonNegativeInt, PositiveFloat
from caelo_graph.errors import ConfigError

Net = Literal["cae2d", "cae3d", "distil3d"]
NETS: tuple[str, ...] = ("cae2d", "cae3d", "distil3d")


@dataclass(frozen=True)
class Cae2dTraining:
    """The 2D CAE's options (section 3.2).

    batch_size: ring crops per optimiser step (per worker with ``--ray``).
    checkpoint_every: steps between checkpoints (one is also written at every epoch end).
    masked: the MSE over the valid pixels only; false: over every pixel, as the authors'.
    """

    batch_size: Count = 4
    checkpoint_every: Count = 10
    masked: bool = True


@dataclass(frozen=True)
class Cae3dTraining:
    """The 3D CAE's options (section 3.3).

    batch_size: voxel patches per optimiser step (per worker with ``--ray``).
    checkpoint_every: steps between checkpoints (one is also written at every epoch end).
    patches_per_scan: detected interest points kept per scan (a seeded subset), one patch per voxel size each.
    pos_weight: the BCE weight of occupied voxels: ``auto`` (sqrt(empty / occupied) over the
        training patches), a positive number, or null (unweighted).
    """

    batch_size: Count = 256
    checkpoint_every: Count = 50
    patches_per_scan: Count = 64
    pos_weight: float | Literal["auto"] | None = "auto"

    def __post_init__(self) -> None:
        pw = self.pos_weight
        number = isinstance(pw, numbers.Real) and not isinstance(pw, bool)
        if not (pw is None or pw == "auto" or (number and math.isfinite(pw) and pw > 0)):
            raise ConfigError(f"config train.cae3d.pos_weight: {pw!r} must be auto, a positive number or null")
        if number:
            object.__setattr__(self, "pos_weight", float(pw))  # 2 from YAML is the weight 2.0


@dataclass(frozen=True)
class Distil3dTraining:
    """The distilled 3D encoder's options (:mod:`caelo_graph.models.distilled`).

    batch_size: patches per optimiser step.
    checkpoint_every: steps between checkpoints (one is also written at every epoch end).
    patches_per_scan: detected interest points kept per scan (all of a default run's 1,024), one
        patch per voxel size each; the teacher's code of each patch is its target.
    hidden: the width H of the encoder's two hidden layers.
    augment: copies of the patches added, each patch's axes flipped or swapped at random (the
        teacher's codes of the copies are their targets); 0: the patches as detected.
    """

    batch_size: Count = 512
    checkpoint_every: Count = 200
    patches_per_scan: Count = 1024
    hidden: Count = 256
    augment: NonNegativeInt = 1


@dataclass(frozen=True)
class TrainConfig:
    """One training run: Adam for ``epochs`` epochs, seeded.

    epochs: passes over the training set.
    lr: Adam's learning rate.
    lr_schedule: ``constant`` (``lr`` at every step) or ``cosine`` (from ``lr`` down to 0 over the
        run's steps, half a cosine).
    seed: the initial weights (``torch.manual_seed``), each epoch's shuffling and the 3D CAE's choice
        of interest points (``np.random.default_rng``).
    device: cpu, cuda, cuda:N or auto (with ``--ray``: cpu, cuda or auto, one GPU per worker).
    max_steps: stop after this many optimiser steps in all (0: every step of every epoch).
    cae2d, cae3d, distil3d: each net's own options.
    """

    epochs: Count = 10
    lr: PositiveFloat = 1e-3
    lr_schedule: Literal["constant", "cosine"] = "constant"
    seed: NonNegativeInt = 0
    device: str = "cpu"
    max_steps: NonNegativeInt = 0
    cae2d: Cae2dTraining = field(default_factory=Cae2dTraining)
    cae3d: Cae3dTraining = field(default_factory=Cae3dTraining)
    distil3d: Distil3dTraining = field(default_factory=Distil3dTraining)

    def net(self, kind: Net) -> Cae2dTraining | Cae3dTraining | Distil3dTraining:
        """The options of net ``kind``."""
        if kind not in NETS:
            raise ConfigError(f"no training options for {kind!r} ({', '.join(NETS)})")
        return getattr(self, kind)

    def with_options(self, kind: Net, **options: Any) -> TrainConfig:
        """A copy with ``options`` set, each a field of this section or of net ``kind``'s
        (``cfg.with_options("cae2d", epochs=2, batch_size=8)``)."""
        top = {f.name for f in dataclasses.fields(self)} - set(NETS)
        net = self.net(kind)
        own = {f.name for f in dataclasses.fields(net)}
        unknown = sorted(set(options) - top - own)
        if unknown:
            raise ConfigError(f"unknown training option(s) {', '.join(unknown)} for {kind} "
                              f"(known: {', '.join(sorted(top | own))})")
        changes: dict[str, Any] = {k: v for k, v in options.items() if k in top}
        net_changes = {k: v for k, v in options.items() if k in own}
        if net_changes:
            changes[kind] = dataclasses.replace(net, **net_changes)
        return dataclasses.replace(self, **changes)


def train_config(kind: Net, **options: Any) -> TrainConfig:
    """The default :class:`TrainConfig` with ``options`` set (see :meth:`TrainConfig.with_options`)."""
    return TrainConfig().with_options(kind, **options)
