"""``caelo-graph train cae2d|cae3d --ray [ADDRESS] --workers N``: the CAEs trained data-parallel on
Ray (a local Ray sized to the machine, or a cluster; ``pip install 'caelo-graph[ray]'``).

Two steps, both on Ray: a Ray Data pipeline over the scan files extracts the training samples
(:func:`crops_dataset`, :func:`patches_dataset`: the single-process samples, in the same order),
split into ``N`` equal contiguous parts; then Ray Train's ``TorchTrainer`` runs one DDP replica of
the single-process loop (:func:`caelo_graph.train.loop.fit`) per worker, ``batch_size`` samples
per worker and step. Rank 0 writes the single-process files into ``out_dir``: a Ray-trained model
loads everywhere, and a one-worker checkpoint resumes as a single-process run and vice versa. One
worker gives the single-process weights bit for bit (same device and thread count). Ray Train's
own storage is a temporary folder, removed afterwards. ``out_dir`` must be reachable by the rank-0
worker at the same path (on a cluster, a shared filesystem). See ``docs/design/training.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from caelo_graph.config import DescriptionConfig, DetectionConfig, ProjectionConfig
from caelo_graph.config.train import TrainConfig
from caelo_graph.errors import CaeloError, ConfigError, DatasetError
from caelo_graph.train import data as train_data
from caelo_graph.train.local import cae2d_task, cae3d_task, fit, pos_weight_from_counts
from caelo_graph.train.loop import (
    CHECKPOINT_NAME,
    Replica,
    TrainHooks,
    TrainResult,
    checkpoint_identity,
    read_checkpoint,
)

log = logging.getLogger(__name__)

SHARD = "train_{rank}"  # each worker's dataset: its part of the training set


@dataclass(frozen=True)
class RayWorkers:
    """Where and on how many workers ``train --ray`` trains.

    address: ``local`` (a local Ray sized to the machine, bound to 127.0.0.1, shut down at the end),
        ``auto`` or ``ray://host:10001`` (a running cluster).
    workers: Ray Train workers (DDP replicas); cpus_per_worker: CPUs, and torch threads, of each.
    progress: Ray Data's progress bars.
    """

    address: str = "local"
    workers: int = 1
    cpus_per_worker: int = 1
    progress: bool = True


def scan_items(sequences: Iterable[Any]) -> list[dict[str, Any]]:
    """One item per scan of ``sequences`` (KITTI sequences: scan files), in training-set order:
    ``index``, ``path`` (absolute: a Ray worker runs in another folder), ``vc`` (the sequence's
    vertical correction, degrees)."""
    items: list[dict[str, Any]] = []
    for seq in sequences:
        files = getattr(seq, "files", None)
        if files is None:
            raise ConfigError(f"train --ray: sequence {getattr(seq, 'name', seq)} has no scan files; "
                              "--ray trains on KITTI trees")
        vc = float(getattr(seq, "vertical_correction_deg", 0.0) or 0.0)
        for f in files:
            items.append({"index": len(items), "path": str(Path(f).resolve()), "vc": vc})
    return items


def _read_scans(batch: dict[str, np.ndarray]) -> list[Any]:
    from caelo_graph.io.kitti import read_velodyne, scan_from_file

    return [scan_from_file(Path(str(p)), read_velodyne, int(i), 0.0, float(v))
            for i, p, v in zip(batch["index"], batch["path"], batch["vc"])]


def _ragged(arrays: list[np.ndarray]) -> np.ndarray:
    """A 1-D object array holding ``arrays`` (Ray Data's variable-shaped tensor column)."""
    out = np.empty(len(arrays), dtype=object)
    for k, a in enumerate(arrays):
        out[k] = a
    return out


def _crops_batch(batch: dict[str, np.ndarray], projection: ProjectionConfig) -> dict[str, np.ndarray]:
    crops, masks = train_data.ring_crops(_read_scans(batch), projection)
    return {"index": np.asarray(batch["index"], dtype=np.int64), "crop": crops, "mask": masks}


def _keypoints_batch(batch: dict[str, np.ndarray], cae2d: Any, detection: DetectionConfig,
                     projection: ProjectionConfig) -> dict[str, np.ndarray]:
    xyz = train_data.scan_keypoints(_read_scans(batch), cae2d, "cpu", detection, projection)
    return {"index": np.asarray(batch["index"], dtype=np.int64), "xyz": _ragged(xyz)}


def _patches_batch(batch: dict[str, np.ndarray], voxel_sizes: tuple[float, ...],
                   patch_size: int) -> dict[str, np.ndarray]:
    """One row per patch: ``index`` (its place in the single-process :class:`PatchSet`: scan by
    scan, scale by scale, keypoint by keypoint), ``cells`` (its occupied flat cells, int16),
    ``scale`` and ``occupied`` (the number of cells)."""
    index, cells, scale = [], [], []
    for scan, centers, first in zip(_read_scans(batch), batch["centers"], batch["first"]):
        centers = np.asarray(centers)
        for si, part in enumerate(train_data.scan_patches(scan.points, centers, voxel_sizes, patch_size)):
            bounds = np.concatenate([[0], np.cumsum(np.bincount(part.patch, minlength=part.count))])
            flat = part.flat
            for k in range(part.count):
                index.append(int(first) + si * part.count + k)
                cells.append(flat[bounds[k]:bounds[k + 1]].astype(np.int16))
                scale.append(si)
    return {"index": np.asarray(index, dtype=np.int64), "cells": _ragged(cells),
            "scale": np.asarray(scale, dtype=np.int64),
            "occupied": np.asarray([len(c) for c in cells], dtype=np.int64)}


def _columns(batches: Iterable[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Batches of one dataset -> its columns, sorted by ``index``."""
    parts = list(batches)
    if not parts:
        return {}
    cols = {k: np.concatenate([np.asarray(b[k]) for b in parts]) for k in parts[0]}
    order = np.argsort(cols["index"], kind="stable")
    return {k: v[order] for k, v in cols.items()}


def crops_dataset(ray_data: Any, items: list[dict[str, Any]], projection: ProjectionConfig) -> Any:
    """The cae2d training set as a Ray Dataset: rows ``index``, ``crop`` (3, 64, 1792), ``mask``."""
    return ray_data.from_items(items).map_batches(
        _crops_batch, fn_kwargs={"projection": projection}, batch_size=4, batch_format="numpy")


def patches_dataset(ray_data: Any, items: list[dict[str, Any]], cae2d: Any, patches_per_scan: int, seed: int,
                    detection: DetectionConfig, description: DescriptionConfig,
                    projection: ProjectionConfig) -> tuple[Any, int]:
    """The cae3d training set as a Ray Dataset (rows of :func:`_patches_batch`) and its number of
    keypoints; the same patches, in the same order, as :func:`caelo_graph.train.data.training_patches`."""
    cae2d = cae2d.to("cpu").eval()
    kp = ray_data.from_items(items).map_batches(
        _keypoints_batch, fn_kwargs={"cae2d": cae2d, "detection": detection, "projection": projection},
        batch_size=4, batch_format="numpy")
    found = _columns(kp.iter_batches(batch_size=None, batch_format="numpy"))
    centers = train_data.pick_centers(list(found["xyz"]), patches_per_scan, seed)
    scales = len(description.voxel_sizes_m)
    jobs, first = [], 0
    for item, c in zip(items, centers):
        if len(c):
            jobs.append({**item, "centers": c, "first": first})
            first += scales * len(c)
    n_kp = sum(len(c) for c in centers)
    if n_kp == 0:
        raise DatasetError(f"no training patches: the 2D CAE found no interest points in {len(items)} scans")
    ds = ray_data.from_items(jobs).map_batches(
        _patches_batch, fn_kwargs={"voxel_sizes": tuple(description.voxel_sizes_m),
                                   "patch_size": description.patch_size},
        batch_size=4, batch_format="numpy")
    return ds, n_kp


class _QueueHooks:
    """Rank 0's progress, sent to the driver through a Ray queue (the driver calls the real hooks)."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue

    def on_step(self, step: int, total: int, loss: float) -> None:
        self.queue.put(("step", step, total, loss))

    def on_epoch(self, epoch: int, loss: float) -> None:
        self.queue.put(("epoch", epoch, loss))


def _worker_loop(config: dict[str, Any]) -> None:
    """One Ray Train worker: its part of the training set, then the single-process loop under DDP."""
    import ray.train
    import torch
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    torch.set_num_threads(config["threads"])
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    device = "cpu"
    if config["use_gpu"]:
        import ray.train.torch

        device = str(ray.train.torch.get_device())
    cols = _columns(ray.train.get_dataset_shard(SHARD.format(rank=rank)).iter_batches(
        batch_size=None, batch_format="numpy"))

    def wrap(model: torch.nn.Module) -> torch.nn.Module:
        ids = [torch.device(device).index] if device != "cpu" else None
        return DistributedDataParallel(model, device_ids=ids)

    def mean(value: torch.Tensor) -> float:
        if world == 1:
            return float(value.item())
        total = value.detach().clone()
        dist.all_reduce(total)
        return float(total.item()) / world

    replica = Replica(rank, world, config["samples"], wrap, mean, config["checkpoint"])
    cfg = dataclasses.replace(config["train"], device=device)
    if config["kind"] == "cae2d":
        task = cae2d_task(cols["crop"], cols["mask"] if cfg.cae2d.masked else None, cfg, config["meta"])
    else:
        patches = train_data.PatchSet.from_rows(list(cols["cells"]), cols["scale"], config["patch_size"])
        task = cae3d_task(patches, cfg, config["meta"])
    hooks = _QueueHooks(config["queue"]) if rank == 0 else None
    res = fit(task, Path(config["out_dir"]), cfg, config["resume"], hooks, replica)
    if rank == 0:
        config["queue"].put(("result", {
            "epochs": res.epochs, "steps": res.steps, "final_loss": res.final_loss,
            "step_losses": res.step_losses, "epoch_losses": res.epoch_losses,
            "seconds_per_step": res.seconds_per_step, "meta": res.meta,
            "curve": None if res.curve is None else str(res.curve),
        }))


def _relay(queue: Any, hooks: Any, done: threading.Event, result: dict[str, Any]) -> None:
    """Driver side of :class:`_QueueHooks`: calls ``hooks`` until ``done`` and the queue is empty."""
    from ray.util.queue import Empty

    while True:
        try:
            event = queue.get(timeout=0.5)
        except Empty:
            if done.is_set():
                return
            continue
        except Exception:  # noqa: BLE001 - the queue went away with the cluster: stop relaying
            return
        if event[0] == "step" and hooks is not None:
            hooks.on_step(*event[1:])
        elif event[0] == "epoch" and hooks is not None:
            hooks.on_epoch(*event[1:])
        elif event[0] == "result":
            result.update(event[1])


def _failure(err: BaseException) -> CaeloError:
    """A Ray Train failure as one line; a caelo-graph error raised in a worker keeps its class."""
    seen: list[BaseException] = []
    stack: list[Any] = [err]
    while stack:
        e = stack.pop()
        if not isinstance(e, BaseException) or e in seen:
            continue
        seen.append(e)
        if isinstance(e, CaeloError):
            return type(e)(str(e))
        stack += [e.__cause__, e.__context__, *getattr(e, "worker_failures", {}).values()]
    text = next((ln.strip() for ln in str(err).splitlines() if ln.strip()), "")
    return CaeloError(f"training on Ray failed: {type(err).__name__}: {text}")


def _check_request(kind: str, cluster: RayWorkers, device: str, cae2d: Any) -> None:
    if cluster.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {cluster.workers}")
    if cluster.cpus_per_worker < 1:
        raise ConfigError(f"--cpus-per-worker must be >= 1, got {cluster.cpus_per_worker}")
    if kind == "cae3d" and cae2d is None:
        raise ConfigError("train cae3d --ray: the trained 2D CAE is needed for the interest points")
    if device not in ("cpu", "cuda", "auto"):
        raise ConfigError(f"--device {device}: with --ray, cpu, cuda or auto (one GPU per worker)")


def train_on_ray(
    kind: Literal["cae2d", "cae3d"],
    sequences: Iterable[Any],
    out_dir: Path,
    cfg: TrainConfig = TrainConfig(),
    cluster: RayWorkers = RayWorkers(),
    *,
    resume: bool = False,
    hooks: TrainHooks | None = None,
    cae2d: Any = None,
    detection: DetectionConfig = train_data.DETECTION,
    description: DescriptionConfig = train_data.DESCRIPTION,
    projection: ProjectionConfig = train_data.PROJECTION,
    data: str = "",
    command: str = "",
) -> TrainResult:
    """Train ``kind`` on the scans of ``sequences`` (KITTI sequences) on ``cluster.workers`` Ray
    Train workers; the options and the files written are those of
    :func:`caelo_graph.train.local.train_cae2d` / ``train_cae3d`` (the batch size is per worker).
    ``cae2d``: the trained 2D CAE (cae3d only). ``cfg.device``: ``cpu``, ``cuda`` (one GPU per
    worker) or ``auto`` (cuda where the cluster has a GPU for every worker). A local Ray started
    here is shut down at the end, however it ends (:func:`caelo_graph.runs.ray_session.ray_session`)."""
    _check_request(kind, cluster, cfg.device, cae2d)
    out_dir = Path(out_dir).expanduser().resolve()  # a worker runs in another folder
    items = scan_items(sequences)
    if not items:
        raise DatasetError("training set is empty: no scans given")
    ckpt = read_checkpoint(out_dir / CHECKPOINT_NAME) if resume else None

    from caelo_graph.runs.ray_session import ray_session

    with ray_session(cluster.address) as ray:
        ray_data = _ray_data(cluster.progress)
        use_gpu = _use_gpu(ray, cfg.device, cluster.workers, cluster.cpus_per_worker)
        ds, samples, extra, cfg = _training_set(ray_data, kind, items, cae2d, cfg, detection, description,
                                                projection)
        _check_split(kind, samples, cfg, cluster.workers, ckpt, out_dir)
        workers, batch_size = cluster.workers, cfg.net(kind).batch_size
        meta = {"data": data or f"{len(items)} scans", "command": command, **extra,
                "ray": {"address": cluster.address, "workers": workers, "cpus_per_worker": cluster.cpus_per_worker,
                        "samples_per_worker": samples // workers, "global_batch": workers * batch_size}}
        config = {
            "kind": kind, "out_dir": str(out_dir), "train": cfg, "resume": resume,
            "patch_size": description.patch_size, "samples": samples, "checkpoint": ckpt, "meta": meta,
            "threads": cluster.cpus_per_worker, "use_gpu": use_gpu,
        }
        result = _run_trainer(ray, kind, config, ds.split(workers, equal=True), workers, cluster.cpus_per_worker,
                              use_gpu, hooks)
    return TrainResult(
        weights=out_dir / f"{kind}.pt",
        checkpoint=out_dir / CHECKPOINT_NAME,
        curve=None if result["curve"] is None else Path(result["curve"]),
        epochs=result["epochs"],
        steps=result["steps"],
        final_loss=result["final_loss"],
        step_losses=list(result["step_losses"]),
        epoch_losses=list(result["epoch_losses"]),
        samples=samples,
        seconds_per_step=result["seconds_per_step"],
        meta=result["meta"],
    )


def _check_split(kind: str, samples: int, cfg: TrainConfig, workers: int, ckpt: dict[str, Any] | None,
                 out_dir: Path) -> None:
    """Enough samples for the workers, and a checkpoint to resume of this very run."""
    if samples < workers:
        raise DatasetError(f"{samples} training samples for {workers} workers")
    if samples % workers:
        log.info("%d of the %d samples left out: %d for each of the %d workers", samples % workers, samples,
                 samples // workers, workers)
    identity = checkpoint_identity(kind, samples, cfg.net(kind).batch_size, cfg.seed, workers, cfg.lr_schedule)
    if ckpt is not None and ckpt.get("identity") != identity:
        raise ConfigError(f"{out_dir / CHECKPOINT_NAME}: checkpoint of a different run "
                          f"{ckpt.get('identity')}, this is {identity}")


def _ray_data(progress: bool) -> Any:
    """``ray.data``, set up to keep the order and to show progress bars only when asked."""
    try:
        import ray.data as ray_data
        import ray.train  # noqa: F401 - checked here, used by _run_trainer
        import ray.train.torch  # noqa: F401
        from ray.util.queue import Queue  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"train --ray needs Ray Train and Ray Data ({err.name} is missing): "
                          "pip install 'caelo-graph[ray]'") from None
    ray_data.DataContext.get_current().execution_options.preserve_order = True
    ray_data.DataContext.get_current().enable_progress_bars = progress
    if not progress:
        logging.getLogger("ray.data").setLevel(logging.ERROR)
    return ray_data


def _use_gpu(ray: Any, device: str, workers: int, cpus_per_worker: int) -> bool:
    """Whether the workers train on GPUs; a one-line error when the cluster lacks what they need."""
    have = ray.cluster_resources()
    use_gpu = device == "cuda" or (device == "auto" and have.get("GPU", 0) >= workers)
    need = {"CPU": workers * cpus_per_worker, **({"GPU": workers} if use_gpu else {})}
    for res, n in need.items():
        if have.get(res, 0) < n:
            raise ConfigError(f"--workers {workers}: needs {n} {res}(s), the Ray cluster has {have.get(res, 0):g}")
    return use_gpu


def _training_set(ray_data: Any, kind: str, items: list[dict[str, Any]], cae2d: Any, cfg: TrainConfig,
                  detection: DetectionConfig, description: DescriptionConfig,
                  projection: ProjectionConfig) -> tuple[Any, int, dict[str, Any], TrainConfig]:
    """The materialised training set, its size, the meta it adds, and ``cfg`` with the 3D CAE's
    ``auto`` pos_weight counted over all the patches."""
    t0 = time.perf_counter()
    if kind == "cae2d":
        ds, extra = crops_dataset(ray_data, items, projection).materialize(), {}
    else:
        per_scan = cfg.cae3d.patches_per_scan
        ds, n_kp = patches_dataset(ray_data, items, cae2d, per_scan, cfg.seed, detection, description, projection)
        log.info("train_cae3d: %d keypoints", n_kp)
        ds, extra = ds.materialize(), {"patches_per_scan": per_scan,
                                       "voxel_sizes_m": list(description.voxel_sizes_m)}
    samples = ds.count()
    if kind == "cae3d":
        occupied, size = int(ds.sum("occupied")), description.patch_size
        if cfg.cae3d.pos_weight == "auto":
            cfg = cfg.with_options("cae3d", pos_weight=pos_weight_from_counts(samples, occupied, size))
        extra["occupied_fraction"] = occupied / max(1, samples * size**3)
    log.info("train_%s: %d samples on Ray in %.1f s", kind, samples, time.perf_counter() - t0)
    return ds, samples, extra, cfg


def _run_trainer(ray: Any, kind: str, config: dict[str, Any], parts: list[Any], workers: int,
                 cpus_per_worker: int, use_gpu: bool, hooks: Any) -> dict[str, Any]:
    """Ray Train's ``TorchTrainer`` over ``parts``; rank 0's result, relayed with its progress."""
    from ray.util.queue import Queue

    queue = Queue(actor_options={"num_cpus": 0})
    config = {**config, "queue": queue}
    storage = tempfile.mkdtemp(prefix="caelo-ray-train-")
    result: dict[str, Any] = {}
    done = threading.Event()
    relay = threading.Thread(target=_relay, args=(queue, hooks, done, result), daemon=True)
    relay.start()
    try:
        trainer = ray.train.torch.TorchTrainer(
            _worker_loop,
            train_loop_config=config,
            scaling_config=ray.train.ScalingConfig(num_workers=workers, use_gpu=use_gpu,
                                                   resources_per_worker={"CPU": cpus_per_worker}),
            run_config=ray.train.RunConfig(storage_path=storage, name=f"caelo-{kind}"),
            datasets={SHARD.format(rank=r): p for r, p in enumerate(parts)},
            dataset_config=ray.train.DataConfig(datasets_to_split=[]),
        )
        try:
            fitted = trainer.fit()
        except CaeloError:
            raise
        except Exception as err:  # noqa: BLE001 - Ray's wrapper of a worker's failure: one line
            raise _failure(err) from None
        if getattr(fitted, "error", None) is not None:  # Ray Train 1 reports it here
            raise _failure(fitted.error)
    finally:
        done.set()
        relay.join(timeout=30)
        shutil.rmtree(storage, ignore_errors=True)
        try:
            queue.shutdown()
        except Exception:  # noqa: BLE001 - the cluster may be gone already
            pass
    if not result:
        raise CaeloError("training on Ray ended without a result from rank 0")
    return result
