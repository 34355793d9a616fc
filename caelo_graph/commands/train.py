"""``caelo-graph train cae2d|cae3d``: unsupervised training with progress, checkpoints and resume;
in one process (:mod:`caelo_graph.train.local`) or, with ``--ray``, data-parallel on Ray workers
(:mod:`caelo_graph.train.ray`), writing the same files."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from caelo_graph.commands.common import command_line, config_from_args
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import ConfigError, DatasetError, OutputError
from caelo_graph.io.datasets import SYNTHETIC, Sequence, open_sequence

log = logging.getLogger(__name__)


class _ConcatScans:
    """Several sequences seen as one list of scans (for training)."""

    def __init__(self, seqs: list[Sequence]) -> None:
        self.seqs = seqs
        self.index = [(s, i) for s in seqs for i in range(len(s))]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int):
        s, i = self.index[k]
        return s[i]

    def __iter__(self):
        for k in range(len(self)):
            yield self[k]


def training_scans(root: str | None, seqs: list[str] | None, cfg: PipelineConfig) -> tuple[_ConcatScans, str]:
    from caelo_graph.io.kitti import available_sequences, resolve_root

    r = resolve_root(root, cfg.data.kitti_root)
    if not r.is_dir():
        raise DatasetError(f"{r}: KITTI root not found")
    names = seqs or available_sequences(r)
    if not names:
        raise DatasetError(f"{r}: no sequences to train on (the training set has no scans)")
    opened = [open_sequence(n, cfg, r) if n != SYNTHETIC else open_sequence(n, cfg) for n in names]
    scans = _ConcatScans(opened)
    if len(scans) == 0:
        raise DatasetError(f"{r}: the training set has no scans")
    return scans, f"{r} sequences {','.join(names)} ({len(scans)} scans)"


class _TrainBar:
    def __init__(self, bar_cls: Any, enabled: bool) -> None:
        self.bar_cls, self.enabled, self.bar = bar_cls, enabled, None

    def on_step(self, step: int, total: int, loss: float) -> None:
        if self.bar is None:
            self.bar = self.bar_cls(total, "train", "step", self.enabled)
            self.bar.bar.n = step - 1
        self.bar.update(1, loss=f"{loss:.4g}")

    def on_epoch(self, epoch: int, loss: float) -> None:
        log.info("epoch %d: mean loss %.5g", epoch, loss)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.train import local as training
    from caelo_graph.config import check_device
    from caelo_graph.models.loading import load_cae2d

    cfg = config_from_args(args)
    ray_address = getattr(args, "ray", None)
    if ray_address is None and (getattr(args, "workers", None) or getattr(args, "cpus_per_worker", None)):
        raise ConfigError("--workers and --cpus-per-worker need --ray")
    if ray_address is not None:
        args.workers, args.cpus_per_worker = args.workers or 1, args.cpus_per_worker or 1
        # The GPUs are the workers', which this machine need not have: checked against the cluster.
        device = args.device
        if device not in ("cpu", "cuda", "auto"):
            raise ConfigError(f"--device {device}: with --ray, cpu, cuda or auto (one GPU per worker)")
    else:
        device = check_device(args.device, "--device")
    out = Path(args.out or Path("runs") / args.net)
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: is a file, not a folder")
    if (out / training.CHECKPOINT_NAME).exists() and not args.resume:
        raise OutputError(f"--out {out}: holds a training checkpoint; pass --resume to continue it, or give another folder")
    scans, data = training_scans(args.kitti_root, args.seqs, cfg)
    hooks = _TrainBar(bar_cls, not args.no_progress)
    kw: dict[str, Any] = dict(epochs=args.epochs, lr=args.lr, seed=args.seed, device=device,
                              resume=args.resume, hooks=hooks, data=data, command=command_line())
    if args.batch_size is not None:
        kw["batch_size"] = args.batch_size
    try:
        if ray_address is not None:
            from caelo_graph.train.ray import train_on_ray

            print(f"caelo-graph train {args.net}: Ray ({ray_address}), {args.workers} worker(s) x "
                  f"{args.cpus_per_worker} CPU, device {device}, {data} -> {out}", file=sys.stderr)
            res = train_on_ray(args.net, scans.seqs, out, address=ray_address, workers=args.workers,
                               cpus_per_worker=args.cpus_per_worker, progress=not args.no_progress,
                               cae2d=load_cae2d(args.cae2d, "cpu") if args.net == "cae3d" else None,
                               detection=cfg.detection, description=cfg.description,
                               projection=cfg.projection, **kw)
        elif args.net == "cae2d":
            res = training.train_cae2d(scans, out, projection=cfg.projection, **kw)
        else:
            res = training.train_cae3d(scans, load_cae2d(args.cae2d, device), out,
                                       detection=cfg.detection, description=cfg.description,
                                       projection=cfg.projection, **kw)
    finally:
        hooks.close()
    print(f"{args.net}: {res.epochs} epochs, {res.steps} steps, {res.samples} samples, final loss {res.final_loss:.5g}, "
          f"{res.seconds_per_step:.3g} s/step")
    print(f"weights: {res.weights}\ncheckpoint: {res.checkpoint}\nloss curve: {res.curve}")
    return 0
