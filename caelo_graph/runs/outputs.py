"""A run's results folder from a sequence: run the odometry, write every output, mark the folder.

:func:`run_to_folder` is what ``caelo-graph odom`` does for one sequence, and what
:mod:`caelo_graph.runs.batch` does for each of several. Outputs: ``poses.txt``/``poses_f2f.txt`` (KITTI
format) and ``poses_tum.txt`` (TUM, with the scans' stamps) in the camera frame when a KITTI
calibration is known, else the sensor's frame (``metrics.json`` -> ``pose_frame``); ``map.ply``
(the scans fused with the final poses in a streamed voxel map, :mod:`caelo_graph.io.maps`);
``keyframes.txt``, ``config.yaml``, ``metrics.json``, ``trajectory.png``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.config import PipelineConfig, dump_config
from caelo_graph.errors import CaeloError, OutputError
from caelo_graph.frontend.deskew import Deskewer
from caelo_graph.io.datasets import Sequence, dataloader_name, pose_frame, stamp_source
from caelo_graph.io.files import write_text_atomic
from caelo_graph.io.results import ResultsFolder
from caelo_graph.types import Scan

log = logging.getLogger(__name__)

STAMP_NOTES = {
    "times.txt": "stamps from the sequence's times.txt",
    "header": "stamps from the PointCloud2 message headers",
    "synthetic": "stamps of the simulated 10 Hz drive",
    "index": "no stamps in the data: frame index / 10 Hz",
}


def to_output_frame(seq: Sequence, poses_lidar: np.ndarray) -> np.ndarray:
    """KITTI sequences are written in the camera frame (the benchmark's); synthetic in its LiDAR frame."""
    to_camera = getattr(seq, "to_camera", None)
    return to_camera(poses_lidar) if to_camera is not None else poses_lidar


def gt_output_frame(seq: Sequence) -> np.ndarray | None:
    cam = getattr(seq, "gt_poses_camera", None)
    return cam if cam is not None else seq.gt_poses


def map_poses(seq: Sequence, poses_lidar: np.ndarray) -> np.ndarray:
    """The scans' poses for ``map.ply``, in the frame of ``poses.txt``: with a KITTI calibration
    ``T_w0_lidar_i = Tr @ T_lidar0_lidar_i`` (a LiDAR point ``p`` of scan i lands at
    ``Tr T_i p = (Tr T_i Tr^-1)(Tr p)``, camera 0 of the first scan as the world, as the camera
    poses of ``poses.txt``), else the LiDAR poses themselves."""
    Tr = getattr(seq, "Tr", None)
    if pose_frame(seq) == "camera" and Tr is not None:
        return np.asarray(Tr, dtype=np.float64) @ poses_lidar
    return poses_lidar


def map_frame(seq: Sequence) -> str:
    """The words for the frame of ``map.ply`` (metrics.json, the PLY header): that of ``poses.txt``."""
    if pose_frame(seq) == "camera" and getattr(seq, "Tr", None) is not None:
        return "KITTI camera 0 of the first scan run, as poses.txt"
    return "LiDAR frame of the first scan run, as poses.txt"


def write_ground_truth(folder: Path, seq: Sequence, est: np.ndarray, stamps: np.ndarray) -> dict[str, Any] | None:
    """``gt_kitti.txt`` and ``gt_tum.txt``: the ground truth of exactly the frames run, in the frame
    of ``poses.txt`` (``G'_k = E_0 G_0^-1 G_k``: the first GT pose moved onto the first estimate,
    so ``evo_ape`` or ``caelo-graph eval`` compare them as they are), with the stamps of
    ``poses_tum.txt``. None (nothing written) when the sequence has no ground truth."""
    from caelo_graph.io.poses import write_kitti_poses, write_tum_poses

    gt = gt_output_frame(seq)
    if gt is None or len(est) == 0:
        return None
    gt = np.asarray(gt[: len(est)], dtype=np.float64)
    anchored = (est[0] @ np.linalg.inv(gt[0])) @ gt  # the general inverse: G_0 to the last bit
    write_kitti_poses(folder / "gt_kitti.txt", anchored)
    write_tum_poses(folder / "gt_tum.txt", stamps[: len(anchored)], anchored)
    return {"kitti": "gt_kitti.txt", "tum": "gt_tum.txt", "frames": len(anchored),
            "frame": "that of poses.txt: the first ground-truth pose moved onto the first estimate"}


class KeypointCounts:
    """The number of keypoints the front end found in each frame, read from the odometry after
    each frame (its latest front end), summarised for metrics.json."""

    def __init__(self) -> None:
        self.counts: list[int] = []

    def record(self, state: dict[str, Any]) -> None:
        latest = getattr(state.get("odometry"), "prev", None)
        if latest is not None:
            self.counts.append(len(latest.keypoints))

    def summary(self) -> dict[str, Any]:
        """``{"min", "median", "max", "mean", "frames_without"}`` over the frames recorded (None
        values when there are none)."""
        c = np.asarray(self.counts, dtype=np.int64)
        if c.size == 0:
            return {"min": None, "median": None, "max": None, "mean": None, "frames_without": 0}
        return {"min": int(c.min()), "median": float(np.median(c)), "max": int(c.max()),
                "mean": float(c.mean()), "frames_without": int(np.count_nonzero(c == 0))}


#: Every file a results folder of :func:`run_to_folder` may hold: an earlier run's marker may list
#: these only (``--overwrite`` replaces or removes no other file). A new output is named here too.
RUN_FILES = frozenset({
    "poses.txt", "poses_f2f.txt", "poses_tum.txt", "gt_kitti.txt", "gt_tum.txt", "keyframes.txt",
    "loops.txt", "graph.g2o", "config.yaml", "map.ply", "metrics.json", "trajectory.png",
})


def sequence_inputs(seq: Sequence) -> list[Path]:
    """The files and folders a sequence reads: no output lies inside their folders
    (:func:`caelo_graph.io.results.check_outside_data`)."""
    declared = getattr(seq, "inputs", None)
    if declared is not None:
        return [Path(p) for p in declared]
    root = getattr(seq, "root", None)
    if root is None:
        return []
    root = Path(root)
    return [root / "sequences" / seq.name, root / "poses" / f"{seq.name}.txt"]


class StampRecorder:
    """Iterates a sequence and keeps each scan's stamp (bags know theirs only once read), and the
    last few scans (for a viewer: the front ends run a few scans ahead of the registered frame)."""

    KEEP = 8

    def __init__(self, seq: Sequence) -> None:
        self.seq, self.stamps = seq, []  # type: ignore[var-annotated]
        self.recent: dict[int, Scan] = {}

    def __iter__(self) -> Iterator[Scan]:
        for k, scan in enumerate(self.seq):
            self.stamps.append(scan.stamp)
            self.recent[k] = scan
            self.recent.pop(k - self.KEEP, None)
            yield scan


#: Threads reducing scans for :func:`build_map` while the calling thread reads and adds them.
MAP_WORKERS = 2
#: Scans read and reducing ahead of the one :func:`build_map` adds next (memory: a few scans).
MAP_SCANS_AHEAD = 3


def build_map(
    seq: Sequence, poses_lidar: np.ndarray, voxel_m: float, max_range_m: float,
    should_stop: Callable[[], bool] = lambda: False, use_numba: bool | None = None,
    steps: np.ndarray | None = None,
) -> Any:
    """Fuse the first ``len(poses_lidar)`` scans with their poses (T_w_lidar, world = the first
    scan's LiDAR frame) into a :class:`caelo_graph.io.maps.VoxelMap`; reads the scans again, one
    at a time. Returns None when ``should_stop()`` turns true on the way (asked before each scan).

    This thread reads the scans and adds them to the map in scan order
    (:meth:`~caelo_graph.io.maps.VoxelMap.add_reduced`); :data:`MAP_WORKERS` threads reduce them to
    their voxels meanwhile (:meth:`~caelo_graph.io.maps.VoxelMap.reduce_scan`, GIL-free on the
    compiled path), at most :data:`MAP_SCANS_AHEAD` scans ahead: the map does not depend on the
    threads' timing. use_numba: the map's path (:class:`~caelo_graph.io.maps.VoxelMap`); None
    takes the compiled path only where the front end has loaded the kernels already, so that a
    one-frame run does not pay numba's import (~0.3 s) for its map. steps: (N, 4, 4) each scan's
    motion ``T_{k-1,k}`` (LiDAR frame) to deskew the scans with before they are fused
    (:class:`~caelo_graph.frontend.deskew.Deskewer`, the run's final poses); None: as read.
    """
    from collections import deque
    from concurrent.futures import Future, ThreadPoolExecutor

    from caelo_graph.io.maps import ReducedScan, VoxelMap

    if use_numba is None and "caelo_graph.kernels" not in sys.modules:
        use_numba = False
    vmap = VoxelMap(voxel_m, use_numba=use_numba)
    deskewer = None if steps is None else Deskewer("on")
    pending: deque[Future[ReducedScan]] = deque()
    with ThreadPoolExecutor(MAP_WORKERS, thread_name_prefix="map") as pool:
        try:
            for k, scan in enumerate(seq):
                if k >= len(poses_lidar):
                    break
                if should_stop():
                    return None
                if deskewer is not None:
                    scan = deskewer.first_pass(1, scan, steps[k])  # frame 0 too, with frame 1's step
                    deskewer.forget_before(2)
                pending.append(pool.submit(vmap.reduce_scan, scan.points, scan.intensity, poses_lidar[k], max_range_m))
                while pending and (len(pending) > MAP_SCANS_AHEAD or pending[0].done()):
                    vmap.add_reduced(pending.popleft().result())  # a worker's error is raised here
            while pending:
                vmap.add_reduced(pending.popleft().result())
        finally:
            for fut in pending:
                fut.cancel()
    return vmap


def map_steps(result: Any) -> np.ndarray | None:
    """(N, 4, 4) each frame's motion over a scan, centred on it (``Exp(Log(T_{k-1,k+1}) / 2)``; the
    first and last frames: their one step), from the run's poses, to deskew the map's scans with
    where the run deskewed its scans; else None."""
    if not (getattr(result, "deskew", None) or {}).get("deskewed") or len(result.poses) < 2:
        return None
    poses = result.poses
    steps = se3.inverse(poses[:-1]) @ poses[1:]
    centred = [se3.exp(0.5 * se3.log(se3.inverse(poses[k - 1]) @ poses[k + 1])) for k in range(1, len(poses) - 1)]
    return np.stack([steps[0], *centred, steps[-1]])


def resolved_weights(cfg: PipelineConfig) -> tuple[PipelineConfig, dict[str, Any]]:
    """The config with ``model.cae2d/cae3d`` as the absolute paths that are loaded, and a record
    of them (path, size, SHA-256) for metrics.json."""
    from caelo_graph.models.weights_files import resolve_weights, weights_record

    p2, p3 = resolve_weights(cfg.model.cae2d), resolve_weights(cfg.model.cae3d)
    model = dataclasses.replace(cfg.model, cae2d=str(p2), cae3d=str(p3))
    return dataclasses.replace(cfg, model=model), {"cae2d": weights_record(p2), "cae3d": weights_record(p3)}


def loops_text(closures: list[Any]) -> str:
    """``loops.txt``: one accepted loop a line, ``i j inliers overlap rms_m yaw_deg`` with ``i > j``
    (scan indices: ``i`` the later keyframe, ``j`` the earlier one it revisits); ``#`` header lines."""
    lines = [
        "# caelo-graph loop closures (caelo_graph.loops.detector): one accepted loop per line",
        "# i j inliers fitness rms_m yaw_deg",
        "#   i > j: scan indices (i the later keyframe, j the earlier one it revisits)",
        "#   inliers: RANSAC inliers; fitness: ICP overlap (fraction of i's voxelised EIPs within the",
        "#   gate of j's after the fit); rms_m: their RMS distance; yaw_deg: the context's yaw hypothesis",
    ]
    for c in closures:
        if c.accepted:
            lines.append(f"{c.query} {c.match} {c.inliers} {c.overlap:.4f} {c.rms_m:.4f} {c.yaw_deg:.1f}")
    return "\n".join(lines) + "\n"


def write_graph_g2o(path: Path, result: Any, cfg: PipelineConfig) -> None:
    """``graph.g2o``: the graph back end's factors (RANSAC, ICP, predictions, loops) over every frame,
    at the final poses (LiDAR frame), through :meth:`caelo_graph.backend.graph.PoseGraph.write_g2o`."""
    from caelo_graph.backend.graph import PoseGraph
    from caelo_graph.backend.trajectory import graph_edges

    graph = PoseGraph(loop_kernel=cfg.backend.loop_kernel, loop_kernel_k=cfg.backend.loop_kernel_k)
    for k, T in enumerate(result.poses):
        graph.add_pose(k, T)
    graph.add_prior(0, result.poses[0])
    for e in graph_edges(result.edges, result.keyframe_edges, result.loop_edges, cfg):
        graph.add_edge_obj(e)
    graph.write_g2o(path)


def loop_metrics(result: Any, gt_lidar: np.ndarray | None) -> dict[str, Any]:
    """metrics.json's ``loops``: the detector's counts and costs, and with ground truth the largest
    distance between the two scans of an accepted loop (a loop counts as correct within 5 m)."""
    out = dict(result.loop_stats)
    if gt_lidar is not None and result.loops:
        gaps = [float(np.linalg.norm(gt_lidar[c.query, :3, 3] - gt_lidar[c.match, :3, 3]))
                for c in result.loops if c.accepted]
        out["max_gt_distance_m"] = max(gaps) if gaps else None
    return out


def write_run_outputs(
    folder: Path, seq: Sequence, cfg: PipelineConfig, result: Any, command: str = "",
    weights: dict[str, Any] | None = None, stamps: np.ndarray | None = None, vmap: Any = None,
    info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write poses.txt, poses_f2f.txt, poses_tum.txt, keyframes.txt, config.yaml, metrics.json,
    trajectory.png, (with ``vmap``) map.ply and (with loop closure) loops.txt and graph.g2o into ``folder`` (a results folder's staging
    folder). ``stamps``: (N,) s of the scans run (None: ``seq[i].stamp``). Returns the metrics."""
    from caelo_graph.evaluation import evaluate
    from caelo_graph.io.poses import write_kitti_poses, write_tum_poses
    from caelo_graph.viz.plots import plot_trajectory

    est = to_output_frame(seq, result.poses)
    est_f2f = to_output_frame(seq, result.poses_f2f)
    write_kitti_poses(folder / "poses.txt", est)
    write_kitti_poses(folder / "poses_f2f.txt", est_f2f)
    if stamps is None:
        stamps = np.array([seq[i].stamp for i in range(len(est))])
    stamps = np.asarray(stamps, dtype=np.float64)[: len(est)]
    write_tum_poses(folder / "poses_tum.txt", stamps, est)
    gt_files = write_ground_truth(folder, seq, est, stamps)
    write_text_atomic(folder / "keyframes.txt", "\n".join(str(k) for k in result.keyframes) + "\n")
    if result.loop_stats is not None:
        write_text_atomic(folder / "loops.txt", loops_text(result.loops))
        if len(result.poses):
            write_graph_g2o(folder / "graph.g2o", result, cfg)
    dump_config(cfg, folder / "config.yaml")
    source = stamp_source(seq)
    metrics: dict[str, Any] = {
        "sequence": seq.name, "frames": len(result.poses), "command": command,
        "dataloader": dataloader_name(seq),
        "pose_frame": pose_frame(seq),
        "pose_frame_note": "poses.txt, poses_f2f.txt and poses_tum.txt: "
        + ("KITTI camera-0 frame (the calibration's Tr)" if pose_frame(seq) == "camera" else "the sensor (LiDAR) frame"),
        "stamps": {"source": source, "note": STAMP_NOTES[source]},
    }
    metrics.update(info or {})
    if vmap is not None:
        points = vmap.write_ply(folder / "map.ply", frame=map_frame(seq))
        metrics["map"] = {
            "file": "map.ply", "voxel_m": vmap.voxel_m, "points": points, "scans": vmap.scans_added,
            "points_fused": vmap.points_added, "bytes": vmap.nbytes,
            "frame": map_frame(seq),
            "deskewed_scans": bool((getattr(result, "deskew", None) or {}).get("deskewed")),
        }
    if weights:
        metrics["weights"] = weights
    gt = gt_output_frame(seq)
    if gt is not None:
        gt = gt[: len(est)]
        metrics.update(evaluate(gt, est).to_dict())
        metrics["f2f_trajectory"] = evaluate(gt, est_f2f).to_dict()
        metrics["ground_truth"] = gt_files
    else:
        metrics["note"] = "no ground truth for this sequence"
    metrics["frame_to_frame"] = result.f2f_stats()
    if getattr(result, "deskew", None):
        metrics["deskew"] = result.deskew
    if result.loop_stats is not None:
        gt_lidar = seq.gt_poses[: len(result.poses)] if seq.gt_poses is not None else None
        metrics["loops"] = loop_metrics(result, gt_lidar)
    write_text_atomic(folder / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    # poses.txt starts at the identity (pure odometry); the plot starts it at the GT's first pose.
    anchor = gt[0] @ se3.inverse(est[0]) if gt is not None else np.eye(4)
    plot_trajectory(
        folder / "trajectory.png", anchor @ est, gt, result.keyframes,
        title=f"seq {seq.name}: {result.backend} back end, {len(est)} frames",
        extra={"frame-to-frame": anchor @ est_f2f},
        loops=[(c.query, c.match) for c in result.loops if c.accepted],
        plane=(0, 2) if pose_frame(seq) == "camera" else (0, 1),
    )
    return metrics


@dataclass
class FolderRun:
    """What :func:`run_to_folder` produced."""

    folder: Path
    metrics: dict[str, Any]
    result: Any  # pipeline.RunResult
    interrupted: bool


def stage_outputs(folder: ResultsFolder, marker: dict[str, Any], write: Callable[[Path], Any]) -> Any:
    """``write(staging)`` into the folder's staging folder; returns what it returns. When a write
    fails (a full disk, a quota) the files staged before it are kept: committed with the state
    ``partial``, and a one-line :class:`OutputError` names the file, the cause and what was kept."""
    staging = folder.staging()
    try:
        return write(staging)
    except (OSError, OutputError) as err:
        if isinstance(err, OutputError):
            cause = str(err)
        else:
            cause = f"{err.filename or folder.path}: {err.strerror or err}"
        cause = cause.replace(str(staging), str(folder.path))
        if not any(staging.iterdir()):
            raise OutputError(f"{cause}; nothing written") from None
        try:
            kept = folder.commit("partial", marker)
        except OutputError as also:
            raise OutputError(f"{cause}; then {also}") from None
        raise OutputError(f"{cause}; kept {', '.join(kept)} (marked partial)") from None


def run_to_folder(
    seq: Sequence,
    cfg: PipelineConfig,
    out: Path | None,
    overwrite: bool = False,
    config_file: str | None = None,
    map_voxel: float = 0.2,
    info: dict[str, Any] | None = None,
    command: str = "",
    on_start: Callable[[Path], None] | None = None,
    on_frame: Callable[[int, dict[str, Any]], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    after_run: Callable[[Any, Any], tuple[Any, dict[str, Any]]] | None = None,
    protected: Iterable[Path] = (),
) -> FolderRun:
    """Check and reserve the results folder (before the first frame), run the odometry over
    ``seq``, write every output into the folder and mark it complete (or interrupted).

    out: the folder, or None for ``results/<seq>_<timestamp>``. ``should_stop()`` is asked after
    every frame: when true the run stops and the frames done so far are written. A signal arriving
    while the outputs are written does not cut them short (the caller's handler only notes it).
    Raises :class:`CaeloError` (one line) for a bad folder; the folder is then left as it was.
    ``after_run(odometry, result)``: called on a run that was not interrupted, before the map and
    the outputs; returns the result to write (``odom --prior-map``: its poses in the map frame)
    and what metrics.json records of it. ``protected``: more folders the run reads and no output
    may enter or replace (``--prior-map``'s session).
    """
    from caelo_graph.pipeline import Odometry
    from caelo_graph.pipeline import run as run_odometry

    out_cfg, weights = resolved_weights(cfg)
    inputs = [Path(out_cfg.model.cae2d), Path(out_cfg.model.cae3d)] + ([Path(config_file)] if config_file else [])
    folder = ResultsFolder.open(out, seq.name, inputs, overwrite=overwrite, data=[*sequence_inputs(seq), *protected],
                                writes=RUN_FILES)
    info = dict(info or {})
    try:
        odo = Odometry(cfg, motion_compensated=bool(getattr(seq, "motion_compensated", False)))
        odo.gate.adopt(seq)  # no motion gate without stamps in the data
        if on_start is not None:
            on_start(folder.path)
        if should_stop():
            raise CaeloError("stopped before the first frame: nothing written")

        keypoints = KeypointCounts()

        def frame_done(index: int, state: dict[str, Any]) -> None:
            keypoints.record(state)
            if on_frame is not None:
                on_frame(index, {**state, "scan": recorder.recent.get(index)})
            if should_stop():
                raise KeyboardInterrupt  # pipeline.run stops and finishes with the frames so far

        recorder = StampRecorder(seq)
        result = run_odometry(recorder, cfg, on_frame=frame_done, odometry=odo)
        interrupted = result.interrupted or should_stop()
        if interrupted and not result.interrupted:
            result = dataclasses.replace(result, interrupted=True)
        if after_run is not None and len(result.poses) and not interrupted:
            result, extra = after_run(odo, result)
            info.update(extra)
        vmap = None
        if map_voxel and len(result.poses):
            asked = should_stop()
            vmap = build_map(seq, map_poses(seq, result.poses), map_voxel, cfg.projection.max_range_m,
                             should_stop=lambda: should_stop() and not asked, steps=map_steps(result))
            if vmap is None:
                info["map"] = "left out: stopped while fusing the map"
        info["keypoints_per_frame"] = keypoints.summary()
        marker = {"sequence": seq.name, "frames": len(result.poses), "command": command}
        metrics = stage_outputs(folder, marker, lambda staging: write_run_outputs(
            staging, seq, out_cfg, result, command, weights, stamps=np.array(recorder.stamps), vmap=vmap, info=info))
        interrupted = interrupted or should_stop()
        folder.commit("interrupted" if interrupted else "complete", marker)
    except BaseException:
        folder.abandon()
        raise
    return FolderRun(folder.path, metrics, result, interrupted)
