"""``caelo-graph train cae2d|cae3d|distil3d [PATH]``: unsupervised training with progress, checkpoints and
resume; in one process (:mod:`caelo_graph.train.local`) or, with ``--ray``, data-parallel on Ray
workers (:mod:`caelo_graph.train.ray`), writing the same files. The scans come from PATH (any input
``odom`` reads, its ring inferred as ``odom`` does) or from ``--kitti-root``/``--seqs``."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path
from typing import Any

from caelo_graph.commands.common import command_line, config_from_args
from caelo_graph.commands.options import (
    add_config_args,
    add_ray_arg,
    add_source_args,
    command_parser,
    positive_float,
    positive_int,
)
from caelo_graph.config import PipelineConfig, TrainConfig
from caelo_graph.config.train import NETS
from caelo_graph.errors import ConfigError, DatasetError, OutputError
from caelo_graph.io.datasets import SYNTHETIC, Sequence, open_sequence

log = logging.getLogger(__name__)


DESCRIPTION = """\
Unsupervised training. cae2d: MSE reconstruction of spherical-ring crops. cae3d: BCE reconstruction of voxel patches around interest points detected by the trained cae2d. distil3d: the small 3D encoder that odom uses by default, taught the codes a trained cae3d (--teacher) gives the same patches (model.cae3d takes the distil3d.pt it writes)."""
EXAMPLES = """\
caelo-graph train cae2d --kitti-root ~/kitti --epochs 10 --out runs/cae2d
caelo-graph train cae2d my_drive.bag --epochs 10 --out runs/cae2d_mine  # the ring inferred from the bag
caelo-graph train cae3d scans/ --sensor VLP-16 --cae2d runs/cae2d_mine/cae2d.pt --out runs/cae3d_mine
caelo-graph train cae3d --kitti-root /data/kitti --ray auto --workers 8 --out /shared/runs/cae3d
caelo-graph train distil3d scans/ --teacher runs/cae3d_mine/cae3d.pt --epochs 12 --out runs/distil3d_mine"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph train``'s options: the net, the data, the training settings, the run folder, Ray."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    p.add_argument("net", choices=["cae2d", "cae3d", "distil3d"])
    g = add_source_args(p, "the scans to train on: a KITTI root (all its sequences, or --seqs) or sequence folder, a "
                        "ROS 1 .bag, a ROS 2 bag (folder, .db3, .mcap) or a folder of .bin/.pcd/.ply/.npy scans "
                        "(default: --kitti-root)", "input")
    g.add_argument("--frames", metavar="A:B", help="scans by position, as a Python slice (e.g. 0:100)")
    p.add_argument("--kitti-root", metavar="PATH")
    p.add_argument("--seqs", nargs="+", metavar="SS", help="sequences (default: all under the root)")
    add_config_args(p, "YAML config, a file or a bundled name (train, projection, detection, description sections)")
    p.add_argument("--epochs", type=positive_int, help="passes over the training set (train.epochs, default 10)")
    p.add_argument("--batch-size", type=positive_int,
                   help="patches or crops per step (train.<net>.batch_size, default 4 crops, 256 patches)")
    p.add_argument("--lr", type=positive_float, help="Adam learning rate (> 0; train.lr, default 1e-3)")
    p.add_argument("--seed", type=int, help="weights, shuffling and patch draws (train.seed, default 0)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (train.device, default cpu)")
    p.add_argument("--cae2d", default="cae2d.pt",
                   help="cae2d weights for the interest points of cae3d and distil3d: the shipped 'cae2d.pt' or a path")
    p.add_argument("--teacher", default="cae3d.pt",
                   help="distil3d: the Table 2 encoder whose codes it learns: the shipped 'cae3d.pt' or a path")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="run folder (default runs/<net>): a new or empty one, or an earlier run's with --resume or --overwrite")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an earlier training run's folder (only the files training writes are replaced)")
    g = p.add_argument_group("data-parallel on Ray (pip install '.[ray]' in the checkout)")
    add_ray_arg(g, "extract the samples with Ray Data and train with Ray Train (DDP): a local Ray sized to the "
                "machine, or the cluster at ADDRESS ('auto', 'ray://host:10001'); the same files as without it")
    g.add_argument("--workers", type=positive_int, metavar="N",
                   help="training workers (default 1: the single-process result); --batch-size is per worker")
    g.add_argument("--cpus-per-worker", type=positive_int, metavar="C", help="CPUs (torch threads) per worker (default 1)")
    p.add_argument("--no-progress", action="store_true")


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


def training_scans(root: str | None, seqs: list[str] | None, cfg: PipelineConfig,
                   frames: slice | None = None) -> tuple[_ConcatScans, str]:
    """The scans of ``seqs`` (default: all) under the KITTI root ``root`` (``frames`` of each)."""
    from caelo_graph.io.kitti import available_sequences, resolve_root

    r = resolve_root(root, cfg.data.kitti_root)
    if not r.is_dir():
        raise DatasetError(f"{r}: KITTI root not found")
    names = seqs or available_sequences(r)
    if not names:
        raise DatasetError(f"{r}: no sequences to train on (the training set has no scans)")
    opened = [open_sequence(n, cfg, r, frames) if n != SYNTHETIC else open_sequence(n, cfg, frames=frames)
              for n in names]
    scans = _ConcatScans(opened)
    if len(scans) == 0:
        raise DatasetError(f"{r}: the training set has no scans")
    return scans, f"{r} sequences {','.join(names)} ({len(scans)} scans)"


def input_scans(args: argparse.Namespace, cfg: PipelineConfig) -> tuple[_ConcatScans, str, PipelineConfig, dict]:
    """The training scans, what they are (for the weights' meta), the config again with the ring
    inferred from PATH's first scans (``--sensor auto``, the default for bags and folders, as
    ``odom``'s) and the ring: the sensor, the projection trained on, what was inferred."""
    from caelo_graph.config import explicit_vertical_correction
    from caelo_graph.io.datasets import dataloader_name, parse_frames
    from caelo_graph.sensors import DEFAULT_SENSOR, infer_ring

    frames, inferred = parse_frames(args.frames), None
    root_path = kitti_root_path(args)
    if root_path is not None:  # a KITTI root as PATH: all its sequences (or --seqs), as --kitti-root
        if args.kitti_root is not None:
            raise ConfigError("give a PATH or --kitti-root, not both")
        args.kitti_root, args.path = str(root_path), None
    if args.path is None:
        if args.dataloader is not None or args.topic is not None:
            raise ConfigError(f"--{'dataloader' if args.dataloader else 'topic'} needs a PATH")
        scans, data = training_scans(args.kitti_root, args.seqs, cfg, frames)
        inferred = infer_ring(scans.seqs[0], args)  # --sensor auto: from the first sequence's scans
        if inferred is not None:
            cfg = config_from_args(args, train_sets(args))
    else:
        if args.kitti_root is not None or args.seqs:
            raise ConfigError("give a PATH or --kitti-root/--seqs, not both")
        seq = open_sequence(None, cfg, None, frames, path=args.path, dataloader=args.dataloader, topic=args.topic,
                            vertical_correction_deg=explicit_vertical_correction(cfg, args.set or []))
        if args.ray is not None and dataloader_name(seq) != "kitti":
            raise ConfigError(f"train --ray reads KITTI trees; {args.path} is read as '{dataloader_name(seq)}' "
                              "(drop --ray to train on it in one process)")
        inferred = infer_ring(seq, args)
        if inferred is not None:
            cfg = config_from_args(args, train_sets(args))
        scans = _ConcatScans([seq])
        if len(scans) == 0:
            raise DatasetError(f"{args.path}: the training set has no scans")
        data = f"{Path(args.path).expanduser().resolve()} ({dataloader_name(seq)}, {len(scans)} scans)"
    ring: dict[str, Any] = {"sensor": getattr(args, "sensor", None) or DEFAULT_SENSOR,
                            "projection": dataclasses.asdict(cfg.projection)}
    if inferred is not None:
        ring["inferred"] = inferred
    return scans, data, cfg, ring


def kitti_root_path(args: argparse.Namespace) -> Path | None:
    """PATH when it is a KITTI root (a ``sequences/`` folder inside; not one sequence), else None."""
    from caelo_graph.io.datasets import kitti_location

    if args.path is None or args.dataloader not in (None, "kitti"):
        return None
    where = kitti_location(Path(args.path).expanduser())
    return where[0] if where is not None and where[1] is None else None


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


def training_files(net: str) -> list[str]:
    """The files a training run of ``net`` writes into its folder."""
    from caelo_graph.train.loop import CHECKPOINT_NAME

    return [CHECKPOINT_NAME, f"{net}.pt", f"loss_{net}.png"]


def training_inputs(seqs: list[Sequence], extra: list[str | None]) -> tuple[list[Path], list[Path]]:
    """What a training run reads: the data (every sequence's files and scan folder: no output inside
    their folders) and the other inputs (the weights, the config)."""
    from caelo_graph.runs.outputs import sequence_inputs

    data = [p for s in seqs for p in sequence_inputs(s)]
    data += sorted({Path(f).parent for s in seqs for f in (getattr(s, "files", None) or [])[:1]})
    return data, [Path(e) for e in extra if e]


def open_training_folder(args: argparse.Namespace, out: Path, data: list[Path], inputs: list[Path]) -> Any:
    """``--out`` under the results-folder rules (:class:`caelo_graph.io.results.ResultsFolder`): a
    new or empty folder, or an earlier training run with ``--resume`` (continue it) or
    ``--overwrite`` (start afresh; only the files training writes are replaced), never one holding
    files caelo-graph did not write, nor one inside the data's folders or above an input. Marked at
    once, so a run killed outright can be resumed."""
    from caelo_graph.io.results import ResultsFolder, read_marker
    from caelo_graph.runs.batch import mark_folder
    from caelo_graph.train.loop import CHECKPOINT_NAME, read_checkpoint

    if read_marker(out) is not None and not (args.resume or args.overwrite):
        raise OutputError(f"--out {out}: holds an earlier training run; pass --resume to continue it, --overwrite "
                          "to start afresh, or give another folder")
    folder = ResultsFolder.open(out, f"train_{args.net}", inputs, overwrite=args.resume or args.overwrite, data=data)
    ours = {n for net in NETS for n in training_files(net)}
    earlier = [f for f in (folder.previous or {}).get("files", []) if f in ours]
    files = sorted(set(earlier) | set(training_files(args.net)))
    try:
        if args.resume:  # refused here, before anything is written or read
            read_checkpoint(folder.path / CHECKPOINT_NAME)
        mark_folder(folder.path, "interrupted", files, {"net": args.net, "command": command_line()})
    except BaseException:
        folder.abandon()
        raise
    return folder, files


def train_sets(args: argparse.Namespace) -> list[str]:
    """The training flags given, as the ``--set`` items they stand for; they apply after ``--set``
    (``--epochs 3`` is ``train.epochs=3``, ``--batch-size 8`` is ``train.<net>.batch_size=8``)."""
    flags = {"epochs": args.epochs, "lr": args.lr, "seed": args.seed, "device": args.device,
             f"{args.net}.batch_size": args.batch_size}
    return [f"train.{key}={value}" for key, value in flags.items() if value is not None]


def _train_config(args: argparse.Namespace, cfg: PipelineConfig) -> TrainConfig:
    """``cfg.train`` with its device checked: resolved here, or, with ``--ray``, against the cluster
    later (the GPUs are the workers', which this machine need not have)."""
    from caelo_graph.config import check_device

    train = cfg.train
    where = "--device" if args.device is not None else "config train.device"
    if args.ray is not None:
        if train.device not in ("cpu", "cuda", "auto"):
            raise ConfigError(f"{where} {train.device}: with --ray, cpu, cuda or auto (one GPU per worker)")
        return train
    return dataclasses.replace(train, device=check_device(train.device, where))


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.models.weights_files import resolve_weights
    from caelo_graph.runs.batch import abandon_marked, mark_folder

    cfg = config_from_args(args, train_sets(args))
    args.ray = getattr(args, "ray", None)
    if args.ray is None and (getattr(args, "workers", None) or getattr(args, "cpus_per_worker", None)):
        raise ConfigError("--workers and --cpus-per-worker need --ray")
    if args.resume and getattr(args, "overwrite", False):
        raise ConfigError("--resume continues the run in --out, --overwrite starts it afresh: give one")
    args.overwrite = getattr(args, "overwrite", False)
    if args.ray is not None:
        args.workers, args.cpus_per_worker = args.workers or 1, args.cpus_per_worker or 1
    if args.ray is not None and args.net == "distil3d":
        raise ConfigError("train distil3d runs in one process (a few minutes on 2 cores): drop --ray")
    train = _train_config(args, cfg)
    out = Path(args.out or Path("runs") / args.net)
    scans, data, cfg, ring = input_scans(args, cfg)
    weights = str(resolve_weights(args.cae2d)) if args.net != "cae2d" else None
    args.teacher_path = str(resolve_weights(getattr(args, "teacher", "cae3d.pt"))) if args.net == "distil3d" else None
    data_paths, inputs = training_inputs(scans.seqs, [weights, args.teacher_path, getattr(args, "config", None)])
    folder, files = open_training_folder(args, out, data_paths, inputs)
    out = folder.path
    try:
        res = _train(args, bar_cls, cfg, train, scans, data, out, weights, ring)
    except BaseException:
        abandon_marked(folder)
        raise
    mark_folder(out, "complete", [f for f in files if (out / f).is_file()],
                {"net": args.net, "command": command_line(), "steps": res.steps, "ring": ring})
    folder.close()
    print(f"{args.net}: {res.epochs} epochs, {res.steps} steps, {res.samples} samples, final loss {res.final_loss:.5g}, "
          f"{res.seconds_per_step:.3g} s/step")
    print(f"weights: {res.weights}\ncheckpoint: {res.checkpoint}\nloss curve: {res.curve}")
    return 0


def _train(args: argparse.Namespace, bar_cls: Any, cfg: PipelineConfig, train: TrainConfig, scans: _ConcatScans,
           data: str, out: Path, weights: str | None, ring: dict) -> Any:
    """One training run into ``out`` (already opened and marked), in one process or on Ray (whose
    weights' meta leaves out the ``ring``; the run folder's marker has it)."""
    from caelo_graph.models.loading import load_cae2d
    from caelo_graph.train import local as training

    hooks = _TrainBar(bar_cls, not args.no_progress)
    kw: dict[str, Any] = dict(resume=args.resume, hooks=hooks, data=data, command=command_line())
    try:
        if args.ray is not None:
            from caelo_graph.train.ray import RayWorkers, train_on_ray

            print(f"caelo-graph train {args.net}: Ray ({args.ray}), {args.workers} worker(s) x "
                  f"{args.cpus_per_worker} CPU, device {train.device}, {data} -> {out}", file=sys.stderr)
            cluster = RayWorkers(args.ray, args.workers, args.cpus_per_worker, progress=not args.no_progress)
            return train_on_ray(args.net, scans.seqs, out, train, cluster,
                                cae2d=load_cae2d(weights, "cpu") if args.net == "cae3d" else None,
                                detection=cfg.detection, description=cfg.description,
                                projection=cfg.projection, **kw)
        if args.net == "cae2d":
            return training.train_cae2d(scans, out, train, projection=cfg.projection, ring=ring, **kw)
        teacher = record = None
        if args.net == "distil3d":
            from caelo_graph.models.loading import load_cae3d, weights_record

            teacher, record = load_cae3d(args.teacher_path, "cpu").encoder, weights_record(args.teacher_path)
        return training.train_cae3d(scans, load_cae2d(weights, train.device), out, train, detection=cfg.detection,
                                    description=cfg.description, projection=cfg.projection, ring=ring,
                                    teacher=teacher, teacher_record=record, **kw)
    finally:
        hooks.close()
