"""``caelo-graph odom``: open the data, check the output folder, run the odometry, write the results."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.commands.common import StopSignals, command_line, config_from_args, format_metrics
from caelo_graph.config import PipelineConfig, dump_config
from caelo_graph.errors import CaeloError
from caelo_graph.io.datasets import Sequence, open_sequence, parse_frames
from caelo_graph.io.files import write_text_atomic
from caelo_graph.io.results import ResultsFolder


def to_output_frame(seq: Sequence, poses_lidar: np.ndarray) -> np.ndarray:
    """KITTI sequences are written in the camera frame (the benchmark's); synthetic in its LiDAR frame."""
    to_camera = getattr(seq, "to_camera", None)
    return to_camera(poses_lidar) if to_camera is not None else poses_lidar


def gt_output_frame(seq: Sequence) -> np.ndarray | None:
    cam = getattr(seq, "gt_poses_camera", None)
    return cam if cam is not None else seq.gt_poses


def sequence_inputs(seq: Sequence) -> list[Path]:
    """The files and folders a sequence reads (``--out`` may not be one of them or above one)."""
    root = getattr(seq, "root", None)
    if root is None:
        return []
    root = Path(root)
    return [root / "sequences" / seq.name, root / "poses" / f"{seq.name}.txt"]


def resolved_weights(cfg: PipelineConfig) -> tuple[PipelineConfig, dict[str, Any]]:
    """The config with ``model.cae2d/cae3d`` as the absolute paths that are loaded, and a record
    of them (path, size, SHA-256) for metrics.json."""
    from caelo_graph.models.loading import resolve_weights, weights_record

    p2, p3 = resolve_weights(cfg.model.cae2d), resolve_weights(cfg.model.cae3d)
    model = dataclasses.replace(cfg.model, cae2d=str(p2), cae3d=str(p3))
    return dataclasses.replace(cfg, model=model), {"cae2d": weights_record(p2), "cae3d": weights_record(p3)}


def write_run_outputs(
    folder: Path, seq: Sequence, cfg: PipelineConfig, result: Any, command: str = "",
    weights: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write poses.txt, poses_f2f.txt, keyframes.txt, config.yaml, metrics.json, trajectory.png
    into ``folder`` (a results folder's staging folder). Returns the metrics."""
    from caelo_graph.evaluation import evaluate
    from caelo_graph.io.poses import write_kitti_poses
    from caelo_graph.viz import plot_trajectory

    est = to_output_frame(seq, result.poses)
    est_f2f = to_output_frame(seq, result.poses_f2f)
    write_kitti_poses(folder / "poses.txt", est)
    write_kitti_poses(folder / "poses_f2f.txt", est_f2f)
    write_text_atomic(folder / "keyframes.txt", "\n".join(str(k) for k in result.keyframes) + "\n")
    dump_config(cfg, folder / "config.yaml")
    metrics: dict[str, Any] = {"sequence": seq.name, "frames": len(result.poses), "command": command}
    if weights:
        metrics["weights"] = weights
    gt = gt_output_frame(seq)
    if gt is not None:
        gt = gt[: len(est)]
        metrics.update(evaluate(gt, est).to_dict())
        metrics["f2f_trajectory"] = evaluate(gt, est_f2f).to_dict()
    else:
        metrics["note"] = "no ground truth for this sequence"
    metrics["frame_to_frame"] = result.f2f_stats()
    write_text_atomic(folder / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    # poses.txt starts at the identity (pure odometry); the plot starts it at the GT's first pose.
    anchor = gt[0] @ se3.inverse(est[0]) if gt is not None else np.eye(4)
    plot_trajectory(
        folder / "trajectory.png", anchor @ est, gt, result.keyframes,
        title=f"seq {seq.name}: {result.backend} back end, {len(est)} frames",
        extra={"frame-to-frame": anchor @ est_f2f},
    )
    return metrics


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.pipeline import Odometry
    from caelo_graph.pipeline import run as run_odometry

    cfg = config_from_args(args, [f"backend.kind={args.backend}"] if args.backend else [])
    seq = open_sequence(args.seq, cfg, args.kitti_root, parse_frames(args.frames))
    out_cfg, weights = resolved_weights(cfg)
    inputs = sequence_inputs(seq) + [Path(out_cfg.model.cae2d), Path(out_cfg.model.cae3d)]
    if getattr(args, "config", None):
        inputs.append(Path(args.config))
    folder = ResultsFolder.open(args.out, seq.name, inputs, overwrite=args.overwrite)
    try:
        with StopSignals() as stop:
            odo = Odometry(cfg)
            print(f"caelo-graph odom: sequence {seq.name}, {len(seq)} scans, back end {cfg.backend.kind} "
                  f"-> {folder.path}", file=sys.stderr)
            if stop.requested:
                raise CaeloError(f"{stop.name()} before the first frame: nothing written")
            bar = bar_cls(len(seq), "odom", "frame", not args.no_progress)

            def on_frame(index: int, info: dict[str, Any]) -> None:
                bar.update(1, kf=info["keyframes"], failed=info["failed"])
                if stop.requested:
                    raise KeyboardInterrupt  # pipeline.run stops and finishes with the frames so far

            try:
                result = run_odometry(seq, cfg, on_frame=on_frame, odometry=odo)
            finally:
                bar.close()
            # From here on a signal is only noted: the outputs are written whatever happens.
            interrupted = result.interrupted or stop.requested
            if interrupted and not result.interrupted:
                result = dataclasses.replace(result, interrupted=True)
            stage = folder.staging()
            metrics = write_run_outputs(stage, seq, out_cfg, result, command_line(), weights)
            folder.commit("interrupted" if interrupted else "complete",
                          {"sequence": seq.name, "frames": len(result.poses), "command": command_line()})
    except BaseException:
        folder.abandon()
        raise
    if interrupted:
        why = stop.name() or "interrupted"
        print(f"{why}: wrote the {len(result.poses)} frames done so far to {folder.path}", file=sys.stderr)
    stats = metrics["frame_to_frame"]
    print(f"sequence {seq.name}: {len(result.poses)} frames, {len(result.keyframes)} keyframes, "
          f"{len(result.failed_frames)} failed pairs, {result.frames_per_second:.2f} frames/s")
    if "ate_m" in metrics:
        print(format_metrics(metrics))
    if stats["flags"]:
        print(f"  marked frames: {stats['flags']}")
    print(f"outputs: {folder.path}")
    return stop.exit_code if interrupted else 0
