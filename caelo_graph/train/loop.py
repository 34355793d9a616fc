"""The fitting loop both CAEs share: Adam, seeded shuffling, checkpoints, resume, a loss curve.

:func:`fit` runs a :class:`Task` (a model, a way to build a batch from sample indices, a loss)
under a :class:`~caelo_graph.config.train.TrainConfig`. Each epoch shuffles the samples with
``np.random.default_rng(shuffle_seed(seed, epoch, rank))``; a checkpoint (model, optimiser,
progress, RNG states, loss history) is written atomically every ``checkpoint_every`` steps and at
every epoch end, so a run stopped anywhere and resumed ends with the weights of an uninterrupted
one (on the same device and thread count). With a :class:`Replica` the same loop is one worker of
a data-parallel run (:mod:`caelo_graph.train.ray`). See ``docs/design/training.md``.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch import nn

from caelo_graph.config.train import TrainConfig
from caelo_graph.errors import ConfigError, DatasetError
from caelo_graph.models.loading import atomic_torch_save, save_weights

logger = logging.getLogger(__name__)

Kind = Literal["cae2d", "cae3d", "distil3d"]
CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_KEYS = ("identity", "model", "optimizer", "epoch", "step_in_epoch", "step", "step_losses",
                   "epoch_losses", "torch_rng")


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


@dataclass(frozen=True)
class Task:
    """What :func:`fit` trains: ``loss_fn(model, *batch_fn(index))`` over ``n_samples`` samples
    (this worker's, in a data-parallel run); ``meta`` goes into the weights' meta."""

    kind: Kind
    model: nn.Module
    n_samples: int
    batch_fn: Callable[[np.ndarray], tuple[torch.Tensor, ...]]
    loss_fn: Callable[..., torch.Tensor]
    meta: dict[str, Any] = field(default_factory=dict)


def checkpoint_identity(kind: Kind, samples: int, batch_size: int, seed: int, workers: int = 1,
                        lr_schedule: str = "constant") -> dict[str, Any]:
    """What a checkpoint must match to be resumed. A run on several workers adds ``workers``
    (its shuffling depends on it); one worker's is a single-process run's, so either resumes the other.
    A cosine ``lr_schedule`` adds itself (its rates depend on the run's length)."""
    identity: dict[str, Any] = {"kind": kind, "samples": samples, "batch_size": batch_size, "seed": seed}
    if workers > 1:
        identity["workers"] = workers
    if lr_schedule != "constant":
        identity["lr_schedule"] = lr_schedule
    return identity


def read_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (None when there is none), read with ``torch.load(weights_only=True)``:
    tensors, numbers, strings and their dicts, lists and tuples only, so a file whose pickle names
    anything else (a function to call, a class to build) is refused unread, in one line, and so is
    one without the keys :func:`fit` writes."""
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


def _check(cfg: TrainConfig, batch_size: int, checkpoint_every: int) -> None:
    """The options the loop relies on (a config loaded from YAML is checked at load already)."""
    if cfg.epochs < 1:
        raise ConfigError(f"epochs must be >= 1, got {cfg.epochs}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    if cfg.max_steps < 0:
        raise ConfigError(f"max_steps must be >= 0 (0: no limit), got {cfg.max_steps}")


class _Run:
    """One run of :func:`fit`: the model, its optimiser and the progress a checkpoint keeps."""

    def __init__(self, task: Task, out_dir: Path, cfg: TrainConfig, hooks: TrainHooks | None,
                 replica: Replica | None) -> None:
        net_cfg = cfg.net(task.kind)
        self.batch_size, self.checkpoint_every = net_cfg.batch_size, net_cfg.checkpoint_every
        _check(cfg, self.batch_size, self.checkpoint_every)
        self.task, self.cfg, self.replica = task, cfg, replica
        self.rank = 0 if replica is None else replica.rank
        self.hooks = (hooks or _NoHooks()) if self.rank == 0 else _NoHooks()
        self.out_dir = Path(out_dir)
        if self.rank == 0:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out_dir / CHECKPOINT_NAME
        self.steps_per_epoch = math.ceil(task.n_samples / self.batch_size)
        self.max_steps = cfg.max_steps or None
        every = cfg.epochs * self.steps_per_epoch
        self.total = every if self.max_steps is None else min(self.max_steps, every)
        task.model.to(cfg.device)
        self.net = task.model if replica is None else replica.wrap(task.model)
        self.optim = torch.optim.Adam(task.model.parameters(), lr=cfg.lr)
        self.samples = task.n_samples if replica is None else replica.samples
        workers = 1 if replica is None else replica.world_size
        self.identity = checkpoint_identity(task.kind, self.samples, self.batch_size, cfg.seed, workers,
                                            cfg.lr_schedule)
        self.epoch, self.step_in_epoch, self.step = 0, 0, 0
        self.step_losses: list[float] = []
        self.epoch_losses: list[float] = []

    def restore(self, resume: bool) -> None:
        """Continue from the checkpoint when ``resume`` and there is one (the replica's, in a
        data-parallel run); refuse one of another run."""
        kind = self.task.kind
        ck = None
        if resume:
            ck = self.replica.checkpoint if self.replica is not None else read_checkpoint(self.ckpt_path)
        if ck is None:
            if resume:
                logger.info("%s: no checkpoint in %s, starting afresh", kind, self.out_dir)
            elif self.rank == 0 and self.ckpt_path.is_file():
                logger.warning("%s: %s exists and resume is off: starting afresh, overwriting it", kind,
                               self.ckpt_path)
            return
        if ck.get("identity") != self.identity:
            raise ConfigError(f"{self.ckpt_path}: checkpoint of a different run {ck.get('identity')}, "
                              f"this is {self.identity}")
        self.task.model.load_state_dict(ck["model"])
        self.optim.load_state_dict(ck["optimizer"])
        self.epoch, self.step_in_epoch, self.step = ck["epoch"], ck["step_in_epoch"], ck["step"]
        self.step_losses, self.epoch_losses = list(ck["step_losses"]), list(ck["epoch_losses"])
        torch.set_rng_state(ck["torch_rng"])
        if ck.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
        logger.info("%s: resumed from %s at epoch %d, step %d", kind, self.ckpt_path, self.epoch, self.step)

    def checkpoint(self) -> None:
        """Write the checkpoint atomically (rank 0 only)."""
        if self.rank != 0:
            return
        seed, rank, n = self.cfg.seed, self.rank, self.task.n_samples
        atomic_torch_save(
            {
                "identity": self.identity,
                "model": {k: v.detach().cpu() for k, v in self.task.model.state_dict().items()},
                "optimizer": self.optim.state_dict(),
                "epoch": self.epoch,
                "step_in_epoch": self.step_in_epoch,
                "step": self.step,
                "step_losses": self.step_losses,
                "epoch_losses": self.epoch_losses,
                "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "shuffle": f"np.random.default_rng([{seed}, epoch{f', {rank}' if rank else ''}]).permutation({n})",
            },
            self.ckpt_path,
        )

    def _more(self) -> bool:
        return self.max_steps is None or self.step < self.max_steps

    def one_step(self, idx: np.ndarray) -> None:
        """Adam on the batch of samples ``idx``; the loss (the workers' mean) must stay finite."""
        batch = [t.to(self.cfg.device) for t in self.task.batch_fn(idx)]
        self.optim.zero_grad(set_to_none=True)
        loss = self.task.loss_fn(self.net, *batch)
        value = float(loss.item()) if self.replica is None else self.replica.mean(loss.detach())
        if not math.isfinite(value):  # the same value on every worker: all stop
            raise DatasetError(f"{self.task.kind}: the loss became {value} at step {self.step + 1}; lower lr")
        loss.backward()
        self._set_lr()
        self.optim.step()
        self.step += 1
        self.step_in_epoch += 1
        self.step_losses.append(value)
        self.hooks.on_step(self.step, self.total, value)
        if self.step % self.checkpoint_every == 0 and self.step_in_epoch < self.steps_per_epoch:
            self.checkpoint()

    def _set_lr(self) -> None:
        """``cfg.lr`` for this step: constant, or with ``lr_schedule: cosine`` from ``lr`` at the
        first step down to 0 at the last (a function of the step alone, so a resumed run takes the
        same rates)."""
        if self.cfg.lr_schedule == "cosine":
            lr = 0.5 * self.cfg.lr * (1.0 + math.cos(math.pi * self.step / max(self.total, 1)))
            for group in self.optim.param_groups:
                group["lr"] = lr

    def run(self) -> int:
        """The remaining epochs (or steps up to ``max_steps``); returns the steps run here."""
        steps_run = 0
        kind, bs = self.task.kind, self.batch_size
        while self.epoch < self.cfg.epochs and self._more():
            seed = shuffle_seed(self.cfg.seed, self.epoch, self.rank)
            order = np.random.default_rng(seed).permutation(self.task.n_samples)
            first = self.step - self.step_in_epoch  # global index of this epoch's first step
            while self.step_in_epoch < self.steps_per_epoch and self._more():
                self.one_step(order[self.step_in_epoch * bs : (self.step_in_epoch + 1) * bs])
                steps_run += 1
            if self.step_in_epoch == self.steps_per_epoch:
                self.epoch_losses.append(float(np.mean(self.step_losses[first : self.step])))
                self.epoch += 1
                self.step_in_epoch = 0
                self.hooks.on_epoch(self.epoch, self.epoch_losses[-1])
                logger.info("%s: epoch %d/%d, loss %.6g", kind, self.epoch, self.cfg.epochs, self.epoch_losses[-1])
            self.checkpoint()
        return steps_run

    def finish(self, seconds: float, steps_run: int) -> TrainResult:
        """The weights and the loss curve (rank 0), and what the run measured."""
        kind, spe = self.task.kind, self.steps_per_epoch
        last = self.step_losses[self.step - self.step_in_epoch :] if self.step_in_epoch else self.step_losses[-spe:]
        final_loss = float(np.mean(last)) if last else float("nan")
        meta = {
            **self.task.meta,
            "epochs": self.epoch + (self.step_in_epoch / spe),
            "steps": self.step,
            "final_loss": final_loss,
            "epoch_losses": self.epoch_losses,
            "batch_size": self.batch_size,
            "lr": self.cfg.lr,
            "lr_schedule": self.cfg.lr_schedule,
            "seed": self.cfg.seed,
            "optimizer": "Adam",
            "samples": self.samples,
            "device": self.cfg.device,
        }
        weights = self.out_dir / f"{kind}.pt"
        curve: Path | None = self.out_dir / f"loss_{kind}.png"
        if self.rank == 0:
            save_weights(self.task.model, weights, kind, meta=meta)
            curve = save_loss_curve(self.step_losses, self.epoch_losses, spe, curve,
                                    f"{kind}: {self.samples} samples, batch {self.batch_size}")
        return TrainResult(
            weights=weights, checkpoint=self.ckpt_path, curve=curve, epochs=self.epoch, steps=self.step,
            final_loss=final_loss, step_losses=self.step_losses, epoch_losses=self.epoch_losses,
            samples=self.samples, seconds_per_step=seconds / steps_run if steps_run else float("nan"), meta=meta,
        )


def fit(task: Task, out_dir: Path, cfg: TrainConfig, resume: bool = False, hooks: TrainHooks | None = None,
        replica: Replica | None = None) -> TrainResult:
    """Adam on ``task`` for ``cfg.epochs`` epochs of ``cfg.net(task.kind).batch_size`` samples a step,
    with checkpoints into ``out_dir``, resume and a loss curve.

    With ``replica`` (a data-parallel run, :mod:`caelo_graph.train.ray`): ``task.n_samples`` are this
    worker's, the model is ``replica.wrap(model)`` (DDP), the losses are the mean over the workers,
    the checkpoint to resume comes from ``replica.checkpoint``, and only rank 0 writes and calls
    ``hooks``; the files are those of a single-process run."""
    run = _Run(task, out_dir, cfg, hooks, replica)
    run.restore(resume)
    t_run = time.perf_counter()
    task.model.train()
    with _Deterministic(cfg.device):
        steps_run = run.run()
    seconds = time.perf_counter() - t_run
    task.model.eval()
    return run.finish(seconds, steps_run)
