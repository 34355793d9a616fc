"""Unsupervised training of the two CAEs (CAE-LO sections 3.2, 3.3; issue 3, item 5).

The only module that builds optimisers. Two entry points:

- :func:`train_cae2d`: the 2D CAE (Table 1) reconstructs spherical-ring crops, (3, 64, 1792) float32,
  LiDAR-frame metres (x, y, z), with a mean-squared-error loss.
- :func:`train_cae3d`: the 3D CAE (Table 2) reconstructs binary occupancy voxel patches,
  (1, 16, 16, 16), cut around interest points that the trained 2D CAE detects (section 3.3), at the
  three scales S = {0.02, 0.16, 0.64} m mixed in one set (one encoder for all scales), with binary
  cross-entropy on the logits of :meth:`CAE3D.forward` (= sigmoid output + BCE).

Both precompute their inputs once (ring crops: 100 scans are 138 MB; patches are kept sparse and
densified per batch), then run :func:`_fit`: Adam, a fixed shuffling per epoch drawn from
``np.random.default_rng([seed, epoch])``, an atomic checkpoint (model, optimiser, epoch, step, RNG
states, loss history) every ``checkpoint_every`` steps and at every epoch end, a loss-curve PNG,
and the final weights written with :func:`caelo_graph.models.loading.save_weights`. A run stopped
anywhere and restarted with ``resume=True`` continues from its last checkpoint and, given the same
inputs, ends with the same weights as an uninterrupted run (on the same device and thread count).

Loss choices (documented in the saved meta):

- 2D, masked MSE (``masked=True``, default): the mean squared error over the valid pixels of the
  crop only (all three channels), not over empty ones. Empty pixels hold zeros that are not
  measurements; at every valid/empty boundary the target jumps by tens of metres, so unmasked
  those few pixels dominate the loss and the network spends its capacity drawing the hole
  pattern, which the detector never looks at (eq. 4 uses valid neighbours only). The input still
  carries the zeros, so the network sees where the holes are. ``masked=False`` is the authors'
  unmasked MSE. Inputs stay in metres, unnormalised, as the authors': the detection threshold
  delta = 0.2 is in response units that depend on that scale.
- 3D, ``pos_weight="auto"`` (default): BCE with occupied voxels weighted by
  ``sqrt(n_empty / n_occupied)`` measured on the training patches (about 95 % empty at 0.16 m and far
  more at 0.02 m). Unweighted, "everything empty" is a near-optimum and sparse patches get codes
  that say little; full balancing (``n_empty / n_occupied``, tens to hundreds here) rewards blobs
  that over-fill. The square root is the usual middle ground; a float sets it, ``None`` disables it.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch import nn

from caelo_graph.config import DescriptionConfig, DetectionConfig, ProjectionConfig
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.cae3d import CAE3D
from caelo_graph.models.loading import atomic_torch_save, save_weights
from caelo_graph.types import Scan

logger = logging.getLogger(__name__)

Kind = Literal["cae2d", "cae3d"]
CHECKPOINT_NAME = "checkpoint.pt"
_PROJECTION = ProjectionConfig()
_DETECTION = DetectionConfig()
_DESCRIPTION = DescriptionConfig()


class TrainHooks(Protocol):
    """Progress callbacks; the CLI wires them to a progress bar."""

    def on_step(self, step: int, total: int, loss: float) -> None:
        """After optimiser step ``step`` (1-based, global over epochs) of ``total``."""

    def on_epoch(self, epoch: int, loss: float) -> None:
        """After epoch ``epoch`` (1-based) with its mean training loss."""


class _NoHooks:
    def on_step(self, step: int, total: int, loss: float) -> None:
        pass

    def on_epoch(self, epoch: int, loss: float) -> None:
        pass


@dataclass(frozen=True)
class TrainResult:
    """What a training run wrote and measured.

    weights: the final weights file (``<out_dir>/<kind>.pt``, :func:`save_weights` format).
    checkpoint: the last checkpoint (``<out_dir>/checkpoint.pt``).
    curve: the loss-curve PNG (``<out_dir>/loss_<kind>.png``), None if matplotlib is missing.
    epochs: completed epochs; steps: optimiser steps in total (resumed runs included).
    final_loss: mean loss of the last (possibly partial) epoch.
    step_losses: (steps,) loss of every step; epoch_losses: mean loss of every completed epoch.
    samples: training samples (crops or patches); seconds_per_step: mean wall time of this run's steps.
    """

    weights: Path
    checkpoint: Path
    curve: Path | None
    epochs: int
    steps: int
    final_loss: float
    step_losses: list[float]
    epoch_losses: list[float]
    samples: int
    seconds_per_step: float
    meta: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# data: ring crops (2D) and voxel patches (3D), computed once
# --------------------------------------------------------------------------------------------------
def ring_crops(
    scans: Sequence[Scan], cfg: ProjectionConfig = _PROJECTION
) -> tuple[np.ndarray, np.ndarray]:
    """The 2D CAE's training inputs: every scan's spherical ring crop (eq. 1-2, section 4.1.1).

    Returns crops (N, 3, 64, 1792) float32 (x, y, z, LiDAR frame metres, zero where empty) and
    masks (N, 64, 1792) bool (valid pixels). Raises DatasetError for an empty scan list.
    """
    from caelo_graph.frontend.projection import cae_input, crop_mask, project_scan

    n = len(scans)
    if n == 0:
        raise DatasetError("training set is empty: no scans given")
    crops = np.empty((n, 3, cfg.crop_rows, cfg.crop_cols), dtype=np.float32)
    masks = np.empty((n, cfg.crop_rows, cfg.crop_cols), dtype=bool)
    for i in range(n):
        ring = project_scan(scans[i].points, cfg)
        crops[i] = cae_input(ring, cfg)
        masks[i] = crop_mask(ring, cfg)
    return crops, masks


@dataclass(frozen=True)
class PatchSet:
    """Binary 16^3 occupancy patches stored as occupied cells, compressed by patch (CSR).

    flat: (M,) int64 flat cell ``d * 256 + h * 16 + w`` of every occupied cell, grouped by patch.
    offsets: (K + 1,) int64, patch k's cells are ``flat[offsets[k]:offsets[k + 1]]``.
    scale: (K,) int64, index into the voxel sizes of each patch; size: S_P (16).
    """

    flat: np.ndarray
    offsets: np.ndarray
    scale: np.ndarray
    size: int = 16

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def occupied_fraction(self) -> float:
        return float(len(self.flat)) / max(1, len(self) * self.size**3)

    def dense(self, index: np.ndarray) -> np.ndarray:
        """Patches ``index`` ((B,) int) -> (B, 1, S, S, S) float32 occupancy, axes (x, y, z)."""
        index = np.asarray(index, dtype=np.int64)
        start, stop = self.offsets[index], self.offsets[index + 1]
        n = stop - start
        rows = np.repeat(np.arange(len(index)), n)
        cells = np.arange(int(n.sum())) + np.repeat(start - (np.cumsum(n) - n), n)
        out = np.zeros((len(index), self.size**3), dtype=np.float32)
        out[rows, self.flat[cells]] = 1.0
        s = self.size
        return out.reshape(len(index), 1, s, s, s)

    @staticmethod
    def from_sparse(parts: Sequence[Any], scales: Sequence[int]) -> PatchSet:
        """From ``description.SparsePatches`` sets (one per scan and scale) and their scale indices."""
        flats, counts, scale = [], [], []
        size = 16
        for p, s in zip(parts, scales):
            size = p.size
            flats.append(np.asarray(p.flat, dtype=np.int64))  # grouped by patch (ascending)
            counts.append(np.bincount(p.patch, minlength=p.count))
            scale.append(np.full(p.count, s, dtype=np.int64))
        if not flats:
            return PatchSet(np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64), size)
        cnt = np.concatenate(counts)
        offsets = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        return PatchSet(np.concatenate(flats), offsets, np.concatenate(scale), size)


def training_patches(
    scans: Sequence[Scan],
    cae2d: CAE2D,
    patches_per_scan: int = 64,
    seed: int = 0,
    device: str = "cpu",
    voxel_sizes: Sequence[float] = _DESCRIPTION.voxel_sizes_m,
    patch_size: int = _DESCRIPTION.patch_size,
    detection: DetectionConfig = _DETECTION,
    projection: ProjectionConfig = _PROJECTION,
    batch_size: int = 4,
) -> PatchSet:
    """The 3D CAE's training patches (section 3.3): interest points of every scan, detected with the
    trained 2D CAE (eq. 3-5), a random subset of at most ``patches_per_scan`` of them per scan
    (``np.random.default_rng(seed)``), and a centred binary occupancy patch around each at every voxel
    size (0.02, 0.16, 0.64 m) -> ``len(scans) * min(K, patches_per_scan) * 3`` patches.

    The three steps are :func:`scan_keypoints`, :func:`pick_centers` and :func:`scan_patches`
    (``train --ray`` runs the first and the last as Ray Data stages, with the same result).
    """
    if len(scans) == 0:
        raise DatasetError("training set is empty: no scans given")
    if patches_per_scan < 1:
        raise ConfigError(f"patches_per_scan must be >= 1, got {patches_per_scan}")
    keypoints = scan_keypoints(scans, cae2d, device, detection, projection, batch_size)
    centers = pick_centers(keypoints, patches_per_scan, seed)
    parts, scales = [], []
    for i, c in enumerate(centers):
        if len(c):
            for si, part in enumerate(scan_patches(scans[i].points, c, voxel_sizes, patch_size)):
                parts.append(part)
                scales.append(si)
    n_kp = sum(len(c) for c in centers)
    if n_kp == 0:
        raise DatasetError(f"no training patches: the 2D CAE found no interest points in {len(scans)} scans")
    ps = PatchSet.from_sparse(parts, scales)
    logger.info(
        "training_patches: %d patches (%d keypoints x %d scales), %.2f %% occupied",
        len(ps), n_kp, len(voxel_sizes), 100 * ps.occupied_fraction,
    )
    return ps


def scan_keypoints(
    scans: Sequence[Scan],
    cae2d: CAE2D,
    device: str = "cpu",
    detection: DetectionConfig = _DETECTION,
    projection: ProjectionConfig = _PROJECTION,
    batch_size: int = 4,
) -> list[np.ndarray]:
    """Every scan's interest points (eq. 3-5) as (K, 3) xyz (``Keypoints.xyz``), K <= 1024, in scan order.
    A scan's points do not depend on the scans it is batched with."""
    from caelo_graph.frontend.detection import Detector
    from caelo_graph.frontend.projection import project_scan

    det = Detector(cae2d, detection, projection, device=device, batch_size=batch_size)
    out: list[np.ndarray] = []
    for s0 in range(0, len(scans), batch_size):
        chunk = [scans[i] for i in range(s0, min(len(scans), s0 + batch_size))]
        rings = [project_scan(s.points, projection) for s in chunk]
        out.extend(kps.xyz for kps, _ in det.detect_rings(rings, [s.points for s in chunk]))
    return out


def pick_centers(keypoints: Sequence[np.ndarray], patches_per_scan: int, seed: int) -> list[np.ndarray]:
    """A sorted random subset of at most ``patches_per_scan`` of each scan's keypoints, drawn in scan
    order from one ``np.random.default_rng(seed)`` (a scan without keypoints draws nothing)."""
    rng = np.random.default_rng(seed)
    out = []
    for xyz in keypoints:
        k = len(xyz)
        if k == 0:
            out.append(np.zeros((0, 3)))
            continue
        out.append(xyz[np.sort(rng.choice(k, size=min(k, patches_per_scan), replace=False))])
    return out


def scan_patches(points: np.ndarray, centers: np.ndarray, voxel_sizes: Sequence[float] = _DESCRIPTION.voxel_sizes_m,
                 patch_size: int = _DESCRIPTION.patch_size) -> list[Any]:
    """One ``description.SparsePatches`` per voxel size: a centred occupancy patch around each centre."""
    from caelo_graph.frontend.description import voxel_patches

    return [voxel_patches(points, centers, vs, patch_size, layout="centred") for vs in voxel_sizes]


# --------------------------------------------------------------------------------------------------
# losses
# --------------------------------------------------------------------------------------------------
def masked_mse(recon: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of (recon - target)^2 over the valid pixels (all channels); plain MSE if ``mask`` is None.

    recon, target: (B, 3, H, W); mask: (B, H, W) bool.
    """
    if mask is None:
        return torch.mean((recon - target) ** 2)
    m = mask.unsqueeze(1).to(recon.dtype)
    return torch.sum(((recon - target) ** 2) * m) / torch.clamp(m.sum() * recon.shape[1], min=1.0)


def auto_pos_weight(patches: PatchSet) -> float:
    """``sqrt(n_empty / n_occupied)`` over the training patches (see the module docstring)."""
    return pos_weight_from_counts(len(patches), len(patches.flat), patches.size)


def pos_weight_from_counts(n_patches: int, n_occupied: int, size: int = 16) -> float:
    """:func:`auto_pos_weight` from the counts: ``n_patches`` patches of ``size**3`` cells of which
    ``n_occupied`` are occupied."""
    empty = n_patches * size**3 - n_occupied
    return float(math.sqrt(max(empty, 1) / max(n_occupied, 1)))


# --------------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------------
def save_loss_curve(step_losses: Sequence[float], epoch_losses: Sequence[float], steps_per_epoch: int,
                    path: Path, title: str) -> Path | None:
    """Loss per step and per-epoch mean against the step, as a PNG (matplotlib Agg, imported lazily)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        logger.warning("matplotlib is not installed: no loss curve written")
        return None
    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(np.arange(1, len(step_losses) + 1), step_losses, lw=0.8, alpha=0.6, label="step")
    if epoch_losses:
        ax.plot(np.arange(1, len(epoch_losses) + 1) * steps_per_epoch, epoch_losses, "o-", label="epoch mean")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if len(step_losses) and min(step_losses) > 0:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    from caelo_graph.viz.plots import save_figure

    save_figure(fig, path, dpi="figure")
    return path


@dataclass
class Replica:
    """This process's place in a data-parallel run (:mod:`caelo_graph.train.ray`).

    rank, world_size: of this worker; samples: the training samples of all workers (this one holds
    its share); wrap: the model -> its DDP wrapper; mean: a scalar tensor -> its mean over the workers
    (a float, the same on every worker); checkpoint: the run's checkpoint to resume (read once by
    the driver, :func:`read_checkpoint`), or None.
    """

    rank: int
    world_size: int
    samples: int
    wrap: Callable[[nn.Module], nn.Module]
    mean: Callable[[torch.Tensor], float]
    checkpoint: dict[str, Any] | None = None


def checkpoint_identity(kind: Kind, samples: int, batch_size: int, seed: int, workers: int = 1) -> dict[str, Any]:
    """What a checkpoint must match to be resumed. A run on several workers adds ``workers``
    (its shuffling depends on it); one worker's is a single-process run's, so either resumes the other."""
    identity: dict[str, Any] = {"kind": kind, "samples": samples, "batch_size": batch_size, "seed": seed}
    if workers > 1:
        identity["workers"] = workers
    return identity


CHECKPOINT_KEYS = ("identity", "model", "optimizer", "epoch", "step_in_epoch", "step", "step_losses",
                   "epoch_losses", "torch_rng")


def read_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (None when there is none), read with ``torch.load(weights_only=True)``:
    tensors, numbers, strings and their dicts, lists and tuples only, so a file whose pickle names
    anything else (a function to call, a class to build) is refused unread, in one line, and so is
    one without the keys :func:`_fit` writes."""
    import pickle

    path = Path(path)
    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise DatasetError(f"{path}: refused: this checkpoint needs more than tensors, numbers and lists to load "
                           "(its pickle would build objects or call functions); remove it or give another "
                           "--out") from None
    except Exception as err:  # noqa: BLE001 - a truncated or foreign file: one line
        raise DatasetError(f"{path}: unreadable checkpoint ({type(err).__name__})") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise DatasetError(f"{path}: not a caelo-graph training checkpoint (no {', '.join(missing)})")
    return ck


def shuffle_seed(seed: int, epoch: int, rank: int = 0) -> list[int]:
    """The seed of epoch ``epoch``'s shuffling: ``[seed, epoch]`` (a single process and rank 0),
    ``[seed, epoch, rank]`` on the other workers of a data-parallel run."""
    return [seed, epoch] if rank == 0 else [seed, epoch, rank]


class _Deterministic:
    """Context: deterministic torch kernels (restored afterwards; torch's flag is global)."""

    def __init__(self, device: str) -> None:
        self.device = device

    def __enter__(self) -> None:
        self.prev = torch.are_deterministic_algorithms_enabled()
        self.prev_cudnn = (torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
        if torch.device(self.device).type == "cuda":
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False

    def __exit__(self, *exc: object) -> None:
        torch.use_deterministic_algorithms(self.prev)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = self.prev_cudnn


def _fit(
    kind: Kind,
    model: nn.Module,
    n_samples: int,
    batch_fn: Callable[[np.ndarray], tuple[torch.Tensor, ...]],
    loss_fn: Callable[..., torch.Tensor],
    out_dir: Path,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int,
    device: str,
    resume: bool,
    hooks: TrainHooks | None,
    max_steps: int | None,
    checkpoint_every: int,
    meta: dict[str, Any],
    replica: Replica | None = None,
) -> TrainResult:
    """Adam on ``loss_fn(model, *batch_fn(index))``, with checkpoints, resume and a loss curve.

    With ``replica`` (a data-parallel run, :mod:`caelo_graph.train.ray`): ``n_samples`` are this
    worker's, the model is ``replica.wrap(model)`` (DDP), the losses are the mean over the workers,
    the checkpoint to resume comes from ``replica.checkpoint``, and only rank 0 writes and calls
    ``hooks``; the files are those of a single-process run."""
    if epochs < 1:
        raise ConfigError(f"epochs must be >= 1, got {epochs}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    if max_steps is not None and max_steps < 0:
        raise ConfigError(f"max_steps must be >= 0, got {max_steps}")
    rank0 = replica is None or replica.rank == 0
    hooks = (hooks or _NoHooks()) if rank0 else _NoHooks()
    out_dir = Path(out_dir)
    if rank0:
        out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / CHECKPOINT_NAME
    steps_per_epoch = math.ceil(n_samples / batch_size)
    total = epochs * steps_per_epoch if max_steps is None else min(max_steps, epochs * steps_per_epoch)
    model.to(device)
    net = model if replica is None else replica.wrap(model)
    optim = torch.optim.Adam(model.parameters(), lr=lr)
    samples = n_samples if replica is None else replica.samples
    identity = checkpoint_identity(kind, samples, batch_size, seed, 1 if replica is None else replica.world_size)

    epoch, step_in_epoch, step = 0, 0, 0
    step_losses: list[float] = []
    epoch_losses: list[float] = []
    ck = None
    if resume:
        ck = replica.checkpoint if replica is not None else read_checkpoint(ckpt_path)
    if ck is not None:
        if ck.get("identity") != identity:
            raise ConfigError(f"{ckpt_path}: checkpoint of a different run {ck.get('identity')}, this is {identity}")
        model.load_state_dict(ck["model"])
        optim.load_state_dict(ck["optimizer"])
        epoch, step_in_epoch, step = ck["epoch"], ck["step_in_epoch"], ck["step"]
        step_losses, epoch_losses = list(ck["step_losses"]), list(ck["epoch_losses"])
        torch.set_rng_state(ck["torch_rng"])
        if ck.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
        logger.info("%s: resumed from %s at epoch %d, step %d", kind, ckpt_path, epoch, step)
    elif resume:
        logger.info("%s: no checkpoint in %s, starting afresh", kind, out_dir)
    elif rank0 and ckpt_path.is_file():
        logger.warning("%s: %s exists and resume is off: starting afresh, overwriting it", kind, ckpt_path)

    def checkpoint() -> None:
        if not rank0:
            return
        atomic_torch_save(
            {
                "identity": identity,
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": optim.state_dict(),
                "epoch": epoch,
                "step_in_epoch": step_in_epoch,
                "step": step,
                "step_losses": step_losses,
                "epoch_losses": epoch_losses,
                "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "shuffle": f"np.random.default_rng([{seed}, epoch{f', {rank}' if rank else ''}]).permutation({n_samples})",
            },
            ckpt_path,
        )

    rank = 0 if replica is None else replica.rank
    t_run = time.perf_counter()
    steps_run = 0
    model.train()
    with _Deterministic(device):
        while epoch < epochs and (max_steps is None or step < max_steps):
            order = np.random.default_rng(shuffle_seed(seed, epoch, rank)).permutation(n_samples)
            first = step - step_in_epoch  # global index of this epoch's first step
            while step_in_epoch < steps_per_epoch and (max_steps is None or step < max_steps):
                idx = order[step_in_epoch * batch_size : (step_in_epoch + 1) * batch_size]
                batch = [t.to(device) for t in batch_fn(idx)]
                optim.zero_grad(set_to_none=True)
                loss = loss_fn(net, *batch)
                value = float(loss.item()) if replica is None else replica.mean(loss.detach())
                if not math.isfinite(value):  # the same value on every worker: all stop
                    raise DatasetError(f"{kind}: the loss became {value} at step {step + 1}; lower lr")
                loss.backward()
                optim.step()
                step += 1
                step_in_epoch += 1
                steps_run += 1
                step_losses.append(value)
                hooks.on_step(step, total, step_losses[-1])
                if step % checkpoint_every == 0 and step_in_epoch < steps_per_epoch:
                    checkpoint()
            if step_in_epoch == steps_per_epoch:
                epoch_losses.append(float(np.mean(step_losses[first:step])))
                epoch += 1
                step_in_epoch = 0
                hooks.on_epoch(epoch, epoch_losses[-1])
                logger.info("%s: epoch %d/%d, loss %.6g", kind, epoch, epochs, epoch_losses[-1])
            checkpoint()
    seconds = time.perf_counter() - t_run
    model.eval()

    last = step_losses[step - step_in_epoch :] if step_in_epoch else step_losses[-steps_per_epoch:]
    final_loss = float(np.mean(last)) if last else float("nan")
    full_meta = {
        **meta,
        "epochs": epoch + (step_in_epoch / steps_per_epoch),
        "steps": step,
        "final_loss": final_loss,
        "epoch_losses": epoch_losses,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "optimizer": "Adam",
        "samples": samples,
        "device": device,
    }
    weights = out_dir / f"{kind}.pt"
    curve: Path | None = out_dir / f"loss_{kind}.png"
    if rank0:
        save_weights(model, weights, kind, meta=full_meta)
        curve = save_loss_curve(step_losses, epoch_losses, steps_per_epoch, curve,
                                f"{kind}: {samples} samples, batch {batch_size}")
    return TrainResult(
        weights=weights,
        checkpoint=ckpt_path,
        curve=curve,
        epochs=epoch,
        steps=step,
        final_loss=final_loss,
        step_losses=step_losses,
        epoch_losses=epoch_losses,
        samples=samples,
        seconds_per_step=seconds / steps_run if steps_run else float("nan"),
        meta=full_meta,
    )


# --------------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------------
def fit_cae2d(
    crops: np.ndarray,
    masks: np.ndarray | None,
    out_dir: Path,
    epochs: int,
    batch_size: int = 4,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    hooks: TrainHooks | None = None,
    max_steps: int | None = None,
    checkpoint_every: int = 10,
    model: CAE2D | None = None,
    meta: dict[str, Any] | None = None,
    replica: Replica | None = None,
) -> TrainResult:
    """Train the 2D CAE on precomputed crops (B, 3, H, W) float32 (H, W divisible by 4) and their
    valid-pixel masks (B, H, W) bool (None: the authors' unmasked MSE). ``model`` defaults to a fresh
    CAE2D initialised under ``torch.manual_seed(seed)``. ``replica``: see :func:`_fit`."""
    crops = np.asarray(crops)
    if len(crops) == 0:
        raise DatasetError("training set is empty: no ring crops")
    if crops.ndim != 4 or crops.shape[1] != 3 or crops.shape[2] % 4 or crops.shape[3] % 4:
        raise ConfigError(f"crops must be (B, 3, H, W) with H, W divisible by 4, got {crops.shape}")
    if masks is not None and np.shape(masks) != (crops.shape[0], *crops.shape[2:]):
        raise ConfigError(f"masks must be {(crops.shape[0], *crops.shape[2:])}, got {np.shape(masks)}")
    if model is None:
        torch.manual_seed(seed)
        model = CAE2D()
    crops_t = torch.from_numpy(np.ascontiguousarray(crops, dtype=np.float32))
    masks_t = None if masks is None else torch.from_numpy(np.ascontiguousarray(masks, dtype=bool))

    def batch_fn(idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        i = torch.from_numpy(idx)
        return (crops_t[i],) if masks_t is None else (crops_t[i], masks_t[i])

    def loss_fn(m: nn.Module, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return masked_mse(m(x), x, mask)

    meta = {"loss": "masked MSE (valid pixels)" if masks is not None else "MSE (all pixels)", **(meta or {})}
    return _fit("cae2d", model, len(crops), batch_fn, loss_fn, out_dir, epochs, batch_size, lr, seed,
                device, resume, hooks, max_steps, checkpoint_every, meta, replica)


def fit_cae3d(
    patches: PatchSet,
    out_dir: Path,
    epochs: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    hooks: TrainHooks | None = None,
    max_steps: int | None = None,
    checkpoint_every: int = 50,
    pos_weight: float | Literal["auto"] | None = "auto",
    model: CAE3D | None = None,
    meta: dict[str, Any] | None = None,
    replica: Replica | None = None,
) -> TrainResult:
    """Train the 3D CAE (paper activations, ReLU) on precomputed patches with BCE on the logits.
    ``model`` defaults to a fresh CAE3D initialised under ``torch.manual_seed(seed)``.
    ``replica``: see :func:`_fit` (give it the ``pos_weight`` of all workers' patches)."""
    if len(patches) == 0:
        raise DatasetError("training set is empty: no voxel patches")
    pw = auto_pos_weight(patches) if pos_weight == "auto" else pos_weight
    if pw is not None and not (np.isfinite(pw) and pw > 0):
        raise ConfigError(f"pos_weight must be a positive number, 'auto' or None, got {pos_weight}")
    if model is None:
        torch.manual_seed(seed)
        model = CAE3D()
    bce = nn.BCEWithLogitsLoss(
        pos_weight=None if pw is None else torch.tensor([pw], dtype=torch.float32, device=device)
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
    return _fit("cae3d", model, len(patches), batch_fn, loss_fn, out_dir, epochs, batch_size, lr, seed,
                device, resume, hooks, max_steps, checkpoint_every, meta, replica)


def train_cae2d(
    scans: Sequence[Scan],
    out_dir: Path,
    epochs: int,
    batch_size: int = 4,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    hooks: TrainHooks | None = None,
    max_steps: int | None = None,
    masked: bool = True,
    checkpoint_every: int = 10,
    projection: ProjectionConfig = _PROJECTION,
    data: str = "",
    command: str = "",
) -> TrainResult:
    """Unsupervised training of the 2D CAE (Table 1) on the scans' ring crops, MSE loss (section 3.2).

    scans: any sequence of :class:`Scan` (e.g. ``KittiSequence``), read once. Writes ``cae2d.pt``,
    ``checkpoint.pt`` and ``loss_cae2d.png`` into ``out_dir``; ``data`` and ``command`` go into the
    weights' meta. See the module docstring for the masking choice.
    """
    if len(scans) == 0:
        raise DatasetError("training set is empty: no scans given")
    t = time.perf_counter()
    crops, masks = ring_crops(scans, projection)
    logger.info("train_cae2d: %d ring crops in %.1f s (%.1f %% valid pixels)",
                len(crops), time.perf_counter() - t, 100 * masks.mean())
    return fit_cae2d(crops, masks if masked else None, out_dir, epochs, batch_size, lr, seed, device,
                     resume, hooks, max_steps, checkpoint_every,
                     meta={"data": data or f"{len(scans)} scans", "command": command})


def train_cae3d(
    scans: Sequence[Scan],
    cae2d: CAE2D,
    out_dir: Path,
    epochs: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    hooks: TrainHooks | None = None,
    max_steps: int | None = None,
    patches_per_scan: int = 64,
    pos_weight: float | Literal["auto"] | None = "auto",
    checkpoint_every: int = 50,
    detection: DetectionConfig = _DETECTION,
    description: DescriptionConfig = _DESCRIPTION,
    projection: ProjectionConfig = _PROJECTION,
    data: str = "",
    command: str = "",
) -> TrainResult:
    """Unsupervised training of the 3D CAE (Table 2) on voxel patches around the interest points that
    the trained ``cae2d`` detects (section 3.3), all three scales in one set, BCE loss.

    Up to ``patches_per_scan`` keypoints per scan (a seeded random subset of the <= 1024 detected),
    each giving one patch per voxel size. Writes ``cae3d.pt``, ``checkpoint.pt``, ``loss_cae3d.png``.
    """
    if len(scans) == 0:
        raise DatasetError("training set is empty: no scans given")
    t = time.perf_counter()
    patches = training_patches(scans, cae2d, patches_per_scan, seed, device, description.voxel_sizes_m,
                               description.patch_size, detection, projection)
    logger.info("train_cae3d: %d patches in %.1f s", len(patches), time.perf_counter() - t)
    return fit_cae3d(patches, out_dir, epochs, batch_size, lr, seed, device, resume, hooks, max_steps,
                     checkpoint_every, pos_weight,
                     meta={"data": data or f"{len(scans)} scans", "command": command,
                           "patches_per_scan": patches_per_scan,
                           "voxel_sizes_m": list(description.voxel_sizes_m)})
