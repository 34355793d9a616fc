"""Several sequences in one run, one after another or as Ray tasks, and their pooled summary.

Each sequence is one task (:func:`run_sequence_task`): open it, run the odometry, write its usual
results folder ``OUT/SS/`` (:mod:`caelo_graph.io.results`) with, in its ``metrics.json``, the
task's identity (:func:`task_identity`: the resolved config, the weights' SHA-256, the frames and
the data). The tasks are independent and deterministic, so a sequence's poses are those of its own
single run, whichever way it ran. A failing sequence is recorded with its one-line error; the
others complete. ``OUT`` is marked as caelo-graph's when it is opened (:func:`open_batch_root`),
so a batch killed outright is finished by ``--resume``, which skips a sequence only when its
folder is complete for the same identity (:func:`resume_plan`).

``OUT/summary.json`` (:func:`pooled_summary`): ``sequences`` (each ``metrics.json``), ``pooled``
(the KITTI devkit drift pooled over all segments of all sequences, ATE and RTE per sequence and
their means) and ``failed`` (each sequence that failed, with its one-line error).

Ray (``pip install caelo-graph[ray]``) is imported only when ``ray_address`` is not None
(:mod:`caelo_graph.runs.ray_session`: a local Ray on the loopback interface, or a cluster). Each
task asks for ``cpus_per_task`` CPUs, so on a 2-core machine the tasks run one at a time. A stop
reaches the running tasks, which write their frames done as a serial run does.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.errors import CaeloError
from caelo_graph.io.files import write_text_atomic
from caelo_graph.io.results import LOCK, MARKER, ResultsFolder, read_marker
from caelo_graph.runs.ray_session import NOT_RUN, TaskLink, ray_map, start_ray  # noqa: F401 - shared names

log = logging.getLogger(__name__)

SUMMARY = "summary.json"
IDENTITY_KEY = "batch_task"  # metrics.json: what the sequence was run with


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


def task_identity(task: SequenceTask) -> dict[str, Any]:
    """What a sequence's result depends on: the data (root, sequence, frames as a slice), the
    resolved config (weights as absolute paths) and the weights' SHA-256; JSON types only."""
    from caelo_graph.config import config_to_dict, load_config
    from caelo_graph.io.datasets import parse_frames
    from caelo_graph.io.kitti import resolve_root
    from caelo_graph.runs.outputs import resolved_weights

    cfg = load_config(task.config, list(task.sets))
    out_cfg, weights = resolved_weights(cfg)
    frames = parse_frames(task.frames)
    identity = {
        "sequence": task.seq,
        "kitti_root": str(resolve_root(task.kitti_root, cfg.data.kitti_root).resolve()),
        "frames": None if frames is None else [frames.start, frames.stop, frames.step],
        "config": config_to_dict(out_cfg),
        "weights": {k: v.get("sha256") for k, v in weights.items()},
    }
    return json.loads(json.dumps(identity))


def _differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The dotted keys where two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b), key=str):
            out += _differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def resume_state(folder: Path, identity: dict[str, Any] | None = None) -> tuple[str, str]:
    """``(state, reason)`` of a sequence folder for ``--resume``: ``complete`` (a complete result,
    of ``identity`` when given), ``other`` (complete, but for other settings: reason names them),
    ``unfinished`` (interrupted, killed, or no result yet)."""
    marker = read_marker(folder)
    if not marker or marker.get("state") != "complete":
        why = "interrupted" if marker else "no complete result"
        return "unfinished", why
    try:
        metrics = json.loads((Path(folder) / "metrics.json").read_text())
    except (OSError, ValueError):
        return "unfinished", "no readable metrics.json"
    if identity is None:
        return "complete", ""
    diff = _differences(metrics.get(IDENTITY_KEY), identity)
    if diff:
        shown = ", ".join(diff[:3]) + (f" and {len(diff) - 3} more" if len(diff) > 3 else "")
        return "other", f"it ran with other settings ({shown})"
    return "complete", ""


def is_complete(folder: Path, identity: dict[str, Any] | None = None) -> bool:
    """Whether ``folder`` holds a complete caelo-graph result (of ``identity`` when given)."""
    return resume_state(folder, identity)[0] == "complete"


def resume_plan(tasks: list[SequenceTask], resume: bool,
                note: Callable[[str], None] = lambda m: None) -> tuple[list[SequenceTask], list[SequenceTask]]:
    """``(to_run, skipped)``: with ``resume``, a task whose folder is complete for its identity is
    skipped; one complete for other settings is run again, and ``note`` says why."""
    if not resume:
        return list(tasks), []
    run, skipped = [], []
    for t in tasks:
        state, why = resume_state(Path(t.out), task_identity(t))
        if state == "complete":
            skipped.append(t)
            continue
        if state == "other":
            note(f"--resume: sequence {t.seq} runs again: {why}")
        run.append(t)
    return run, skipped


def mark_folder(folder: Path, state: str, files: list[str], info: dict[str, Any] | None = None) -> None:
    """Write ``folder``'s marker (:data:`caelo_graph.io.results.MARKER`, the format that
    :meth:`ResultsFolder.commit` writes) before anything else is written there, so a run killed
    outright leaves a folder that caelo-graph knows as its own."""
    marker = {"tool": "caelo-graph", "state": state, "files": sorted(files),
              "written": datetime.now().isoformat(timespec="seconds"), **(info or {})}
    write_text_atomic(Path(folder) / MARKER, json.dumps(marker, indent=2) + "\n")


def open_batch_root(out: Any, overwrite: bool, resume: bool, info: dict[str, Any]) -> ResultsFolder:
    """The batch's ``--out``, opened by :meth:`ResultsFolder.open` (a new or empty folder, or an
    earlier batch with ``--resume`` or ``--overwrite``) and marked at once as an unfinished batch
    (the summary is its only file; the sequence folders carry their own markers)."""
    root = ResultsFolder.open(out, "batch", overwrite=overwrite or resume)
    try:
        files = [f for f in (root.previous or {}).get("files", []) if f == SUMMARY]
        mark_folder(root.path, "interrupted", files, info)
    except BaseException:
        root.abandon()
        raise
    return root


def abandon_marked(folder: ResultsFolder) -> None:
    """The run ended before it wrote anything: a folder it made and left holding only the marker
    of :func:`mark_folder` is removed; anything else stays, marked, for ``--resume``."""
    if folder.created and folder.path.is_dir():
        rest = [e for e in folder.path.iterdir() if e.name not in (MARKER, LOCK)]
        if not rest:
            (folder.path / MARKER).unlink(missing_ok=True)
    folder.abandon()


def run_sequence_task(
    task: SequenceTask,
    on_frame: Callable[[int, dict[str, Any]], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> TaskResult:
    """Run one sequence into ``task.out``; an error (a :class:`CaeloError` or not) becomes a failed
    result with its one-line message, a stop request an interrupted one (its frames so far are
    written, as a single run does)."""
    from caelo_graph.config import load_config
    from caelo_graph.io.datasets import open_sequence, parse_frames
    from caelo_graph.runs.outputs import run_to_folder

    try:
        identity = task_identity(task)
        cfg = load_config(task.config, list(task.sets))
        seq = open_sequence(task.seq, cfg, task.kitti_root, parse_frames(task.frames))
        run = run_to_folder(seq, cfg, Path(task.out), overwrite=task.overwrite, config_file=task.config,
                            info={IDENTITY_KEY: identity}, on_frame=on_frame, should_stop=should_stop)
    except CaeloError as err:
        return TaskResult(task.seq, False, task.out, error=str(err))
    except Exception as err:  # noqa: BLE001 - an unexpected error fails this sequence only
        first = (str(err).splitlines() or [""])[0]
        log.debug("sequence %s", task.seq, exc_info=True)
        return TaskResult(task.seq, False, task.out, error=f"{type(err).__name__}: {first}")
    if run.interrupted:
        return TaskResult(task.seq, False, task.out, run.metrics,
                          error=f"interrupted: the {len(run.result.poses)} frames done are written to {task.out}")
    return TaskResult(task.seq, True, task.out, run.metrics)


def sequence_task_on_ray(task: SequenceTask, link: TaskLink) -> TaskResult:
    """:func:`run_sequence_task` in a Ray worker: its frames go to the driver, its stop comes from it."""
    return run_sequence_task(task, lambda index, state: link.frame(index), link.should_stop)


def run_batch(
    tasks: list[SequenceTask],
    ray_address: str | None = None,
    cpus_per_task: int = 2,
    on_frame: Callable[[str, int, dict[str, Any]], None] | None = None,
    on_done: Callable[[TaskResult], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> list[TaskResult]:
    """Run ``tasks`` serially (``ray_address`` None) or as Ray tasks; one result per task, in order.

    ``on_frame(seq, index, info)`` is called per frame (under Ray with an empty ``info``, as the
    driver learns of it); ``on_done`` when a sequence ends, in completion order. Once
    ``should_stop()`` is true, every running sequence writes its frames so far and those not
    started are reported as not run.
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
    frames = (lambda t, i: on_frame(t.seq, i, {})) if on_frame else None
    return ray_map(sequence_task_on_ray, tasks, ray_address,
                   lambda t, err: TaskResult(t.seq, False, t.out, error=err),
                   cpus_per_task, on_done, should_stop, on_frame=frames, linked=True)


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

