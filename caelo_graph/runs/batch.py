"""Several sequences in one run, one after another or as Ray tasks, and their pooled summary.

Each sequence is one task (:func:`run_sequence_task`): open it, run the odometry, write its usual
results folder ``OUT/SS/`` (:mod:`caelo_graph.io.results`). The tasks are independent and
deterministic, so a sequence's poses are those of its own single run, whichever way it ran. A
failing sequence is recorded with its one-line error; the others complete.

``OUT/summary.json`` (:func:`pooled_summary`):

- ``sequences``: per sequence, the figures of its ``metrics.json``;
- ``pooled``: the KITTI devkit drift pooled over all segments of all sequences (as the leaderboard
  does), ATE and RTE per sequence and their means;
- ``failed``: every sequence that failed, with its one-line error.

Ray (``pip install caelo-graph[ray]``) is imported only when ``ray_address`` is not None: a local
Ray sized to the machine (``"local"``) or a cluster (``"auto"`` or ``"ray://host:port"``). Each task
asks for ``cpus_per_task`` CPUs, so on a 2-core machine the tasks run one at a time, as serially.
:func:`start_ray` and :func:`ray_map` are shared with ``match --seqs --ray``
(:mod:`caelo_graph.commands.match`) and ``train --ray`` (:mod:`caelo_graph.train.ray`).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from caelo_graph.errors import CaeloError, ConfigError
from caelo_graph.io.files import write_text_atomic
from caelo_graph.io.results import read_marker

log = logging.getLogger(__name__)

SUMMARY = "summary.json"
NOT_RUN = "not run: the batch was stopped"
R = TypeVar("R")


@dataclass(frozen=True)
class SequenceTask:
    """One sequence of a batch; everything a worker needs to rebuild the run (picklable)."""

    seq: str
    out: str  # the sequence's results folder, OUT/SS
    kitti_root: str | None = None
    frames: str | None = None
    config: str | None = None
    sets: tuple[str, ...] = ()
    overwrite: bool = False


@dataclass
class TaskResult:
    seq: str
    ok: bool
    out: str
    metrics: dict[str, Any] = field(default_factory=dict)
    error: str = ""


def is_complete(folder: Path) -> bool:
    """Whether ``folder`` holds a complete caelo-graph result (for ``--resume``)."""
    marker = read_marker(folder)
    return bool(marker) and marker.get("state") == "complete" and (folder / "metrics.json").is_file()


def run_sequence_task(
    task: SequenceTask,
    on_frame: Callable[[int, dict[str, Any]], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> TaskResult:
    """Run one sequence into ``task.out``; a :class:`CaeloError` becomes a failed result, a stop
    request an interrupted one (its frames so far are written, as a single run does)."""
    from caelo_graph.config import load_config
    from caelo_graph.io.datasets import open_sequence, parse_frames
    from caelo_graph.runs.outputs import run_to_folder

    try:
        cfg = load_config(task.config, list(task.sets))
        seq = open_sequence(task.seq, cfg, task.kitti_root, parse_frames(task.frames))
        run = run_to_folder(seq, cfg, Path(task.out), overwrite=task.overwrite, config_file=task.config,
                            on_frame=on_frame, should_stop=should_stop)
    except CaeloError as err:
        return TaskResult(task.seq, False, task.out, error=str(err))
    if run.interrupted:
        return TaskResult(task.seq, False, task.out, run.metrics, error="interrupted: the frames done so far are written")
    return TaskResult(task.seq, True, task.out, run.metrics)


def start_ray(address: str) -> Any:
    """The ``ray`` module, connected: a local Ray sized to the machine (``"local"``) or the cluster
    at ``address`` (``"auto"``, ``"ray://host:10001"``); an already connected session is reused.
    A one-line :class:`ConfigError` when Ray is not installed."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'caelo-graph[ray]' (or pip install 'ray[data,train]>=2.9')") from None
    if not ray.is_initialized():
        kw: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address == "local":
            ray.init(num_cpus=os.cpu_count() or 1, **kw)
        else:
            ray.init(address=address, **kw)
    return ray


_ray_module = start_ray  # the earlier name


def ray_map(
    fn: Callable[[Any], R],
    tasks: list[Any],
    ray_address: str,
    failed: Callable[[Any, str], R],
    cpus_per_task: int = 2,
    on_done: Callable[[R], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> list[R]:
    """``fn(task)`` for every task as one Ray task each; the results in task order.

    A task whose worker raised (a crash, not a result that says it failed) gives ``failed(task,
    one-line error)``; ``on_done`` is called as each ends, in completion order. Once
    ``should_stop()`` is true the tasks still running are cancelled and give ``failed(task, "not
    run: the batch was stopped")``. Each task asks for ``cpus_per_task`` CPUs (at most the machine's).
    """
    ray = start_ray(ray_address)
    remote = ray.remote(num_cpus=min(cpus_per_task, os.cpu_count() or 1))(fn)
    refs = {remote.remote(t): k for k, t in enumerate(tasks)}
    out: list[Any] = [None] * len(tasks)
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        if should_stop():
            for ref in pending:
                ray.cancel(ref)
                k = refs[ref]
                out[k] = failed(tasks[k], NOT_RUN)
            pending = []
        for ref in done:
            k = refs[ref]
            try:
                r = ray.get(ref)
            except Exception as err:  # noqa: BLE001 - a worker crash fails that task only
                r = failed(tasks[k], f"{type(err).__name__}: {(str(err).splitlines() or [''])[0]}")
            out[k] = r
            if on_done:
                on_done(r)
    return [r for r in out if r is not None]


def run_batch(
    tasks: list[SequenceTask],
    ray_address: str | None = None,
    cpus_per_task: int = 2,
    on_frame: Callable[[str, int, dict[str, Any]], None] | None = None,
    on_done: Callable[[TaskResult], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> list[TaskResult]:
    """Run ``tasks`` serially (``ray_address`` None) or as Ray tasks; results in task order.

    ``on_frame(seq, index, info)`` is called per frame in the serial path; ``on_done`` when a
    sequence ends, in completion order. Once ``should_stop()`` is true, the running sequence
    writes its frames so far (serial) and the sequences not started are reported as not run.
    """
    if ray_address is None:
        results = []
        for t in tasks:
            if should_stop():
                results.append(TaskResult(t.seq, False, t.out, error=NOT_RUN))
                continue
            hook = (lambda i, info, s=t.seq: on_frame(s, i, info)) if on_frame else None
            r = run_sequence_task(t, hook, should_stop)
            results.append(r)
            if on_done:
                on_done(r)
        return results
    return ray_map(run_sequence_task, tasks, ray_address, lambda t, err: TaskResult(t.seq, False, t.out, error=err),
                   cpus_per_task, on_done, should_stop)


def pooled_summary(results: list[TaskResult], sequences: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
    """The batch's summary.

    sequences: for each successful sequence with ground truth, ``(gt, est)`` (N, 4, 4) in the
        evaluation frame (KITTI: camera), as written to its folder.
    """
    from caelo_graph.evaluation import evaluate

    per = {r.seq: r.metrics for r in results if r.ok}
    pooled: dict[str, Any] = {"sequences": sorted(sequences)}
    if sequences:
        names = sorted(sequences)
        m = evaluate([sequences[n][0] for n in names], [sequences[n][1] for n in names]).to_dict()
        pooled.update({k: m[k] for k in ("t_err_pct", "r_err_deg_per_100m", "segments", "frames", "path_length_m")})
        pooled["ate_m"] = {n: per[n].get("ate_m") for n in names}
        pooled["rte_mean_m"] = {n: per[n].get("rte_mean_m") for n in names}
        ates = [v for v in pooled["ate_m"].values() if v is not None]
        rtes = [v for v in pooled["rte_mean_m"].values() if v is not None]
        pooled["ate_mean_m"] = float(np.mean(ates)) if ates else None
        pooled["rte_mean_of_means_m"] = float(np.mean(rtes)) if rtes else None
        if m.get("note"):
            pooled["note"] = m["note"]
    return {
        "sequences": per,
        "pooled": pooled,
        "failed": [{"sequence": r.seq, "error": r.error} for r in results if not r.ok],
    }


def written_trajectories(tasks: list[SequenceTask], results: list[TaskResult]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``(gt, est)`` of every successful sequence with ground truth: the sequence's ground truth in
    the frame its ``poses.txt`` is written in, and that file (read back, as an evaluator would)."""
    from caelo_graph.config import load_config
    from caelo_graph.io.datasets import open_sequence, parse_frames
    from caelo_graph.io.poses import read_kitti_poses
    from caelo_graph.runs.outputs import gt_output_frame

    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for t, r in zip(tasks, results, strict=True):
        if not r.ok:
            continue
        seq = open_sequence(t.seq, load_config(t.config, list(t.sets)), t.kitti_root, parse_frames(t.frames))
        gt = gt_output_frame(seq)
        if gt is not None:
            est = read_kitti_poses(Path(r.out) / "poses.txt")
            out[t.seq] = (gt[: len(est)], est)
    return out


def write_summary(out: Path, summary: dict[str, Any]) -> Path:
    return write_text_atomic(Path(out) / SUMMARY, json.dumps(summary, indent=2) + "\n")

