"""Unsupervised training of the two CAEs in one process (CAE-LO sections 3.2, 3.3).

- :func:`train_cae2d`: the 2D CAE (Table 1) reconstructs spherical-ring crops (:func:`ring_crops`),
  with the mean squared error over the valid pixels (:func:`masked_mse`).
- :func:`train_cae3d`: the 3D CAE (Table 2) reconstructs binary 16^3 occupancy patches around the
  interest points the trained 2D CAE detects, at the three voxel sizes mixed in one set
  (:func:`training_patches`), with binary cross-entropy on the logits of :meth:`CAE3D.forward`.
- :func:`train_cae3d` with a teacher: the distilled 3D encoder (:mod:`caelo_graph.models.distilled`) learns
  the trained Table 2 encoder's codes of the same kind of patches (all of a scan's interest
  points), with the squared error summed over the 20 code values.

Both precompute their inputs once, then run the shared loop (:func:`caelo_graph.train.loop.fit`)
under a :class:`~caelo_graph.config.train.TrainConfig`; :func:`cae2d_task` and :func:`cae3d_task`
build the loop's task from precomputed inputs. The loss choices are explained in ``docs/design/training.md``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from caelo_graph.config import DescriptionConfig, DetectionConfig, ProjectionConfig
from caelo_graph.config.train import TrainConfig
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.cae3d import CAE3D, Encoder3D
from caelo_graph.models.distilled import DistilledEncoder3D
from caelo_graph.train.data import (
    DESCRIPTION,
    DETECTION,
    PROJECTION,
    PatchSet,
    pick_centers,
    ring_crops,
    scan_keypoints,
    scan_patches,
    training_patches,
)
from caelo_graph.train.loop import (
    CHECKPOINT_NAME,
    Replica,
    Task,
    TrainHooks,
    TrainResult,
    checkpoint_identity,
    fit,
    read_checkpoint,
)
from caelo_graph.types import Scan

__all__ = [
    "CHECKPOINT_NAME", "PatchSet", "Replica", "TrainConfig", "TrainHooks", "TrainResult", "auto_pos_weight",
    "cae2d_task", "cae3d_task", "checkpoint_identity", "fit", "masked_mse", "pick_centers",
    "pos_weight_from_counts", "read_checkpoint", "ring_crops", "scan_keypoints", "scan_patches", "train_cae2d",
    "train_cae3d", "distil3d_task", "teacher_codes", "training_patches",
]

logger = logging.getLogger(__name__)

DEFAULT = TrainConfig()


def masked_mse(recon: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of (recon - target)^2 over the valid pixels (all channels); plain MSE if ``mask`` is None.

    recon, target: (B, 3, H, W); mask: (B, H, W) bool.
    """
    if mask is None:
        return torch.mean((recon - target) ** 2)
    m = mask.unsqueeze(1).to(recon.dtype)
    return torch.sum(((recon - target) ** 2) * m) / torch.clamp(m.sum() * recon.shape[1], min=1.0)


def auto_pos_weight(patches: PatchSet) -> float:
    """``sqrt(n_empty / n_occupied)`` over the training patches: the middle ground between
    unweighted BCE and full class balancing (``docs/design/training.md``)."""
    return pos_weight_from_counts(len(patches), len(patches.flat), patches.size)


def pos_weight_from_counts(n_patches: int, n_occupied: int, size: int = 16) -> float:
    """:func:`auto_pos_weight` from the counts: ``n_patches`` patches of ``size**3`` cells of which
    ``n_occupied`` are occupied."""
    empty = n_patches * size**3 - n_occupied
    return float(math.sqrt(max(empty, 1) / max(n_occupied, 1)))


def cae2d_task(
    crops: np.ndarray, masks: np.ndarray | None, cfg: TrainConfig = DEFAULT, meta: dict[str, Any] | None = None,
) -> Task:
    """The 2D CAE's training task for :func:`fit`: precomputed crops (B, 3, H, W) float32 (H, W
    divisible by 4) and their valid-pixel masks (B, H, W) bool (None: the authors' unmasked MSE), a
    fresh CAE2D initialised under ``torch.manual_seed(cfg.seed)``; ``meta`` goes into the weights."""
    crops = np.asarray(crops)
    if len(crops) == 0:
        raise DatasetError("training set is empty: no ring crops")
    if crops.ndim != 4 or crops.shape[1] != 3 or crops.shape[2] % 4 or crops.shape[3] % 4:
        raise ConfigError(f"crops must be (B, 3, H, W) with H, W divisible by 4, got {crops.shape}")
    if masks is not None and np.shape(masks) != (crops.shape[0], *crops.shape[2:]):
        raise ConfigError(f"masks must be {(crops.shape[0], *crops.shape[2:])}, got {np.shape(masks)}")
    torch.manual_seed(cfg.seed)
    model = CAE2D()
    crops_t = torch.from_numpy(np.ascontiguousarray(crops, dtype=np.float32))
    masks_t = None if masks is None else torch.from_numpy(np.ascontiguousarray(masks, dtype=bool))

    def batch_fn(idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        i = torch.from_numpy(idx)
        return (crops_t[i],) if masks_t is None else (crops_t[i], masks_t[i])

    def loss_fn(m: nn.Module, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return masked_mse(m(x), x, mask)

    meta = {"loss": "masked MSE (valid pixels)" if masks is not None else "MSE (all pixels)", **(meta or {})}
    return Task("cae2d", model, len(crops), batch_fn, loss_fn, meta)


def cae3d_task(patches: PatchSet, cfg: TrainConfig = DEFAULT, meta: dict[str, Any] | None = None) -> Task:
    """The 3D CAE's training task for :func:`fit` (paper activations, ReLU): BCE on the logits of
    precomputed patches, occupied voxels weighted by ``cfg.cae3d.pos_weight`` (``auto``:
    :func:`auto_pos_weight`; in a data-parallel run give the ``pos_weight`` of all workers'
    patches), a fresh CAE3D initialised under ``torch.manual_seed(cfg.seed)``."""
    if len(patches) == 0:
        raise DatasetError("training set is empty: no voxel patches")
    pos_weight = cfg.cae3d.pos_weight
    pw = auto_pos_weight(patches) if pos_weight == "auto" else pos_weight
    torch.manual_seed(cfg.seed)
    model = CAE3D()
    bce = nn.BCEWithLogitsLoss(
        pos_weight=None if pw is None else torch.tensor([pw], dtype=torch.float32, device=cfg.device)
    )

    def batch_fn(idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        return (torch.from_numpy(patches.dense(idx)),)

    def loss_fn(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
        return bce(m(x), x)

    meta = {
        "loss": "BCE with logits" + ("" if pw is None else f", pos_weight {pw:.4g}"),
        "pos_weight": pw,
        "occupied_fraction": patches.occupied_fraction,
        **(meta or {}),
    }
    return Task("cae3d", model, len(patches), batch_fn, loss_fn, meta)


def teacher_codes(teacher: Encoder3D, patches: PatchSet) -> np.ndarray:
    """(K, 20) float32 codes of ``patches`` by the Table 2 encoder ``teacher`` in float32 (the exact
    path, compiled layers 1-2 where numba is there): the distillation's targets."""
    from caelo_graph.frontend.compiled import select
    from caelo_graph.frontend.description import encode_patches

    return encode_patches(teacher, patches.sparse(), 1024, "float32", "cpu", kernels=select().kernels())


def distil3d_task(patches: PatchSet, teacher: Encoder3D, cfg: TrainConfig = DEFAULT,
                  meta: dict[str, Any] | None = None) -> Task:
    """The distilled encoder's task for :func:`fit`: the squared error, summed over the 20 code
    values and averaged over the batch, between a fresh :class:`DistilledEncoder3D` (width
    ``cfg.distil3d.hidden``, initialised under ``torch.manual_seed(cfg.seed)``) and ``teacher``'s
    codes of the patches (:func:`teacher_codes`, computed once). ``cfg.distil3d.augment`` copies of
    the patches join them, each patch turned by a random axis flip / swap
    (:meth:`PatchSet.transformed`, seeded), with the teacher's codes of what they became: the
    teacher is taught on shapes the training scans hold in one orientation only (a room's ceiling
    for a street's ground)."""
    if len(patches) == 0:
        raise DatasetError("training set is empty: no voxel patches")
    t = time.perf_counter()
    rng = np.random.default_rng([cfg.seed, 0xD157])
    copies = [patches.transformed(rng.integers(0, 16, len(patches))) for _ in range(cfg.distil3d.augment)]
    patches = PatchSet.concatenate([patches, *copies])
    targets = torch.from_numpy(teacher_codes(teacher.to("cpu").eval(), patches))
    logger.info("distil3d: the teacher's codes of %d patches in %.1f s", len(patches), time.perf_counter() - t)
    torch.manual_seed(cfg.seed)
    model = DistilledEncoder3D(cfg.distil3d.hidden)

    def batch_fn(idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        cells, offsets = patches.cells(idx)
        return torch.from_numpy(cells), torch.from_numpy(offsets), targets[torch.from_numpy(idx)]

    def loss_fn(m: nn.Module, cells: torch.Tensor, offsets: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ((m.encode_cells(cells, offsets) - target) ** 2).sum(dim=1).mean()

    var = float(targets.var(dim=0).sum()) if len(targets) > 1 else float("nan")
    meta = {"loss": "squared error of the teacher's codes (sum over the code)", "hidden": cfg.distil3d.hidden,
            "augment": cfg.distil3d.augment,
            "teacher_code_variance": var, **(meta or {})}
    return Task("distil3d", model, len(patches), batch_fn, loss_fn, meta)


def train_cae2d(
    scans: Sequence[Scan],
    out_dir: Path,
    cfg: TrainConfig = DEFAULT,
    *,
    resume: bool = False,
    hooks: TrainHooks | None = None,
    projection: ProjectionConfig = PROJECTION,
    data: str = "",
    command: str = "",
    ring: dict[str, Any] | None = None,
) -> TrainResult:
    """Unsupervised training of the 2D CAE (Table 1) on the scans' ring crops, MSE loss (section 3.2),
    over the valid pixels when ``cfg.cae2d.masked``.

    scans: any sequence of :class:`Scan` (e.g. ``KittiSequence``), read once. Writes ``cae2d.pt``,
    ``checkpoint.pt`` and ``loss_cae2d.png`` into ``out_dir``; ``data``, ``command`` and ``ring``
    (the sensor and projection trained on, when given) go into the weights' meta.
    """
    if len(scans) == 0:
        raise DatasetError("training set is empty: no scans given")
    t = time.perf_counter()
    crops, masks = ring_crops(scans, projection)
    logger.info("train_cae2d: %d ring crops in %.1f s (%.1f %% valid pixels)",
                len(crops), time.perf_counter() - t, 100 * masks.mean())
    meta = {"data": data or f"{len(scans)} scans", "command": command, **({"ring": ring} if ring else {})}
    return fit(cae2d_task(crops, masks if cfg.cae2d.masked else None, cfg, meta), out_dir, cfg, resume, hooks)


def train_cae3d(
    scans: Sequence[Scan],
    cae2d: CAE2D,
    out_dir: Path,
    cfg: TrainConfig = DEFAULT,
    *,
    resume: bool = False,
    hooks: TrainHooks | None = None,
    detection: DetectionConfig = DETECTION,
    description: DescriptionConfig = DESCRIPTION,
    projection: ProjectionConfig = PROJECTION,
    data: str = "",
    command: str = "",
    ring: dict[str, Any] | None = None,
    teacher: Encoder3D | None = None,
    teacher_record: dict[str, Any] | None = None,
) -> TrainResult:
    """Unsupervised training of the 3D CAE (Table 2) on voxel patches around the interest points that
    the trained ``cae2d`` detects (section 3.3), all three scales in one set, BCE loss.

    Up to ``cfg.cae3d.patches_per_scan`` keypoints per scan (a seeded random subset of the <= 1024
    detected), each giving one patch per voxel size. Writes ``cae3d.pt``, ``checkpoint.pt``,
    ``loss_cae3d.png``; ``ring`` as :func:`train_cae2d`'s.

    With a ``teacher`` (a trained Table 2 encoder) it distils it instead (``train distil3d``): a
    :class:`DistilledEncoder3D` learns the teacher's codes of the patches of up to
    ``cfg.distil3d.patches_per_scan`` keypoints a scan (:func:`distil3d_task`), no labels;
    writes ``distil3d.pt`` (arch ``distil3d``, which ``model.cae3d`` takes), ``checkpoint.pt`` and
    ``loss_distil3d.png``; ``teacher_record`` (its path and SHA-256) goes into the meta.
    """
    if len(scans) == 0:
        raise DatasetError("training set is empty: no scans given")
    t = time.perf_counter()
    kind = "cae3d" if teacher is None else "distil3d"
    per_scan = cfg.net(kind).patches_per_scan  # type: ignore[union-attr]
    patches = training_patches(scans, cae2d, per_scan, cfg.seed, cfg.device, detection, description, projection)
    logger.info("train %s: %d patches in %.1f s", kind, len(patches), time.perf_counter() - t)
    meta = {"data": data or f"{len(scans)} scans", "command": command, "patches_per_scan": per_scan,
            "voxel_sizes_m": list(description.voxel_sizes_m), **({"ring": ring} if ring else {})}
    if teacher is not None:
        return fit(distil3d_task(patches, teacher, cfg, {**meta, "teacher": teacher_record or {}}),
                   out_dir, cfg, resume, hooks)
    return fit(cae3d_task(patches, cfg, meta), out_dir, cfg, resume, hooks)

