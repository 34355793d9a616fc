"""``caelo-graph odom``: open the data, then :func:`caelo_graph.runs.outputs.run_to_folder` (one
sequence) or :mod:`caelo_graph.runs.batch` (several); report.

The data is a KITTI sequence (``--kitti-root``/``--seq``), the synthetic drive, or a PATH (a KITTI
tree, a ROS 1/2 bag, a folder of scans) whose dataloader :func:`caelo_graph.io.datasets.guess_dataloader`
picks. Outputs: ``poses.txt``/``poses_f2f.txt`` (KITTI format) and ``poses_tum.txt`` (TUM, with the
scans' stamps) in the camera frame when a KITTI calibration is known, else the sensor's frame
(``metrics.json`` -> ``pose_frame``); ``map.ply`` (the scans fused with the final poses in a streamed
voxel map, :mod:`caelo_graph.io.maps`); ``keyframes.txt``, ``config.yaml``, ``metrics.json``,
``trajectory.png``.
"""

from __future__ import annotations

import argparse
import gc
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from caelo_graph.commands.common import (
    StopSignals, command_line, config_from_args, config_sets, format_metrics,
)
from caelo_graph.commands.options import (
    add_data_args, command_parser, add_ray_arg, add_source_args, non_negative_float, non_negative_int, positive_int, resolve_dataloader,
)

if TYPE_CHECKING:
    from caelo_graph.config import PipelineConfig

log = logging.getLogger(__name__)


DESCRIPTION = """\
Run CAE-LO odometry: detect, describe, match + RANSAC, keyframes by matching-pair
transfer, EIP ICP between keyframes, then a back end. Writes poses.txt (KITTI format; camera
frame when a KITTI calibration is known, else the sensor's), poses_f2f.txt, poses_tum.txt (TUM,
the scans' stamps), map.ply (voxel map), keyframes.txt, config.yaml, metrics.json and
trajectory.png into --out."""
EXAMPLES = """\
caelo-graph odom                                  # the bundled KITTI sample (00, frames 16-35)
caelo-graph odom --kitti-root ~/kitti --seq 07    # a full KITTI sequence
caelo-graph odom --kitti-root ~/kitti -s 00 05 07 --out runs/kitti   # one folder each
caelo-graph odom drive.bag --sensor VLP-16        # a ROS 1 bag (ROS 2: the bag folder, .db3, .mcap)
caelo-graph odom ~/scans/ --map-voxel 0.1         # a folder of .bin/.pcd/.ply/.npy scans
caelo-graph odom --seq synthetic --loops --save-map session/   # loops, then the session kept
caelo-graph odom --seq synthetic --set synthetic.start_m=40 --prior-map session/   # in its frame"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph odom``'s options: the data (a KITTI sequence or PATH), the outputs, several
    sequences, the back end."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    add_data_args(p, many=True)
    g = add_source_args(
        p, "the data: a KITTI root or sequence folder, a ROS 1 .bag, a ROS 2 bag folder (metadata.yaml) "
        "or .db3/.mcap file, or a folder of .bin/.pcd/.ply/.npy scans (default: --kitti-root/--seq)",
        "input and output",
    )
    g.add_argument("--map-voxel", type=non_negative_float, default=0.2, metavar="M",
                   help="map.ply voxel edge in metres (default 0.2; 0: no map)")
    g.add_argument("--viz", nargs="?", const="spawn", metavar="FILE.rrd",
                   help="live viewer (Rerun: pip install '.[viz]' in the checkout): scan, keypoints, matches, trajectory, "
                   "keyframes; with FILE.rrd, saved as a recording instead (no display needed)")
    g.add_argument("-v", "--visualize", dest="viz", action="store_const", const="spawn",
                   help="the live viewer, as --viz with no FILE (KISS-ICP's flag)")
    g = p.add_argument_group("KISS-ICP's scan selection (instead of --frames)")
    g.add_argument("-n", "--n-scans", type=positive_int, metavar="N",
                   help="run N scans (from --jump on): --frames J:J+N")
    g.add_argument("-j", "--jump", type=non_negative_int, metavar="J",
                   help="start at scan position J: --frames J:")
    g = p.add_argument_group("several sequences")
    add_ray_arg(g, "run the sequences as Ray tasks: a local Ray sized to the machine, or join the cluster at "
                "ADDRESS ('auto', 'ray://host:10001'); needs pip install '.[ray]' in the checkout")
    g.add_argument("--resume", action="store_true",
                   help="skip the sequences whose results under --out are complete; run the rest again")
    p.add_argument("--backend", choices=["backward", "graph", "none"], help="back end (default: config's backend.kind)")
    p.add_argument(
        "--loops", action="store_true",
        help="loop closure: search earlier keyframes for revisits, verify them by matching + RANSAC and EIP "
        "ICP, add them as robust factors to the GTSAM graph (implies --backend graph); writes loops.txt and "
        "graph.g2o too",
    )
    p.add_argument(
        "--out", type=Path, metavar="DIR",
        help="output folder: a new or empty one, or an earlier caelo-graph result with --overwrite; never "
        "the data or a folder above it (default results/<seq>_<timestamp>, with a 'results/latest' link)",
    )
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace the earlier caelo-graph result in --out (only the files that run wrote; others stay), "
        "and an existing --viz FILE.rrd",
    )
    p.add_argument("--save-map", type=Path, metavar="DIR",
                   help="also save the run as a session in DIR (the keyframe database at the final poses, "
                   "what made it, poses.txt, map.ply, graph.g2o); needs --loops")
    p.add_argument("--prior-map", type=Path, metavar="DIR",
                   help="relocalise the drive in a session saved with --save-map (or merge): its keyframes "
                   "searched in the saved database, then one graph with the map held fixed; poses.txt in the "
                   "map's frame (metrics.json -> relocalisation); refused when made with other weights or "
                   "sensor geometry")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def backend_sets(args: argparse.Namespace) -> list[str]:
    """The ``--set`` items that ``--backend`` and ``--loops`` stand for. ``--loops`` turns the loop
    search on and picks the graph back end, the only one that takes loop factors; with
    ``--backend backward`` or ``none`` it is a :class:`ConfigError`."""
    from caelo_graph.errors import ConfigError

    backend = getattr(args, "backend", None)
    if getattr(args, "loops", False):
        if backend not in (None, "graph"):
            raise ConfigError(f"--loops needs the graph back end (loop factors join the GTSAM graph); "
                              f"drop --backend {backend} or pass --backend graph")
        return ["backend.kind=graph", "loops.enabled=true"]
    return [f"backend.kind={backend}"] if backend else []


def resolve_kiss_flags(args: argparse.Namespace) -> None:
    """KISS-ICP's flags in place, as this command's own: ``--dataloader generic``/``mcap`` ->
    ``folder``/``rosbag``; ``-j J`` / ``-n N`` -> ``--frames J:J+N`` (``J:`` without ``-n``, ``:N``
    without ``-j``), refused beside ``--frames``; and a PATH typed after ``-s SS`` (which takes
    several sequences) taken back as the PATH."""
    from caelo_graph.errors import ConfigError

    resolve_dataloader(args)
    jump, count = getattr(args, "jump", None), getattr(args, "n_scans", None)
    if jump is not None or count is not None:
        if args.frames:
            raise ConfigError("give --frames or -j/--jump and -n/--n-scans, not both")
        start = jump or 0
        args.frames = f"{start}:{start + count}" if count is not None else f"{start}:"
    seqs = args.seq if isinstance(args.seq, list) else None
    if seqs and len(seqs) > 1 and getattr(args, "path", None) is None and _looks_like_path(seqs[-1]):
        args.path = seqs.pop()


def _looks_like_path(text: str) -> bool:
    return "/" in text or text.startswith((".", "~")) or (not text.isdigit() and Path(text).exists())


def refuse_ambiguous_root(args: argparse.Namespace, cfg: PipelineConfig) -> None:
    """A KITTI root holding several sequences and no ``--seq``: a :class:`ConfigError` that lists
    them (as KISS-ICP does), instead of running one of them unasked. The bundled sample, a
    sequence folder, or a root of one sequence pass."""
    from caelo_graph.errors import ConfigError
    from caelo_graph.io.datasets import guess_dataloader, kitti_location
    from caelo_graph.io.kitti import SAMPLE_ROOT, available_sequences, resolve_root

    if args.seq:
        return
    path = getattr(args, "path", None)
    if path is not None:
        p = Path(path).expanduser()
        if (args.dataloader or guess_dataloader(p)) != "kitti" or kitti_location(p) is None:
            return
        root, named = kitti_location(p)  # type: ignore[misc]
        if named is not None:
            return
    else:
        root = resolve_root(args.kitti_root, cfg.data.kitti_root)
    if Path(root).resolve() == SAMPLE_ROOT:
        return
    have = available_sequences(Path(root))
    if len(have) > 1:
        shown = " ".join(have[:30]) + (" ..." if len(have) > 30 else "")
        raise ConfigError(f"{root} holds {len(have)} sequences ({shown}): pick one with --seq SS "
                          "(or -s SS), or several with --seq SS SS ...")


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    """``caelo-graph odom``: one sequence into its results folder, or several (:func:`run_batch_command`)."""
    resolve_kiss_flags(args)
    seqs = args.seq if isinstance(args.seq, list) else ([args.seq] if args.seq else [])
    if len(seqs) > 1 or getattr(args, "ray", None) or getattr(args, "resume", False):
        return run_batch_command(args, bar_cls, seqs)
    cfg = config_from_args(args, backend_sets(args))
    if getattr(args, "save_map", None) and not cfg.loops.enabled:
        from caelo_graph.errors import ConfigError

        raise ConfigError("--save-map keeps the loop database: add --loops")
    refuse_ambiguous_root(args, cfg)
    seq, cfg, info = open_input(args, cfg, seqs[0] if seqs else None)
    progress = _Progress(args, bar_cls, seq, cfg)
    prior = [Path(args.prior_map)] if getattr(args, "prior_map", None) else []
    if prior and getattr(args, "save_map", None):  # checked now, not after the drive
        from caelo_graph.io.results import check_outside_data

        check_outside_data(args.save_map, prior, option="--save-map")
    if prior:
        progress.after_run = prior_map_step(args.prior_map, seq, cfg)
        progress.protected = prior  # the results folder may not enter or replace the map
    if getattr(args, "viz", None):  # checked now; the viewer starts once the results folder is open
        from caelo_graph.runs.outputs import sequence_inputs
        from caelo_graph.viz.live import check_viz_target

        check_viz_target(args.viz, args.overwrite, sequence_inputs(seq))
    with StopSignals() as stop:
        run = progress.run(info, stop)
    if getattr(args, "save_map", None) and not run.result.error and not run.interrupted:
        from caelo_graph.loops.session import save_run_session
        from caelo_graph.runs.outputs import sequence_inputs

        saved = save_run_session(args.save_map, progress.last_run, run.result.poses, cfg, run.folder,
                                 args.overwrite, [*sequence_inputs(seq), *prior])
        print(f"session: {len(progress.last_run.loops.database)} keyframes -> {saved}", file=sys.stderr)
    viewer = progress.viewer
    if viewer is not None and viewer.target != "spawn":
        print(f"viewer recording: {viewer.target} (open it with: rerun {viewer.target})", file=sys.stderr)
    return report(seq, run, stop)


def open_input(args: argparse.Namespace, cfg: PipelineConfig, name: str | None) -> tuple[Any, PipelineConfig, dict]:
    """The sequence to run (``name``, or PATH), the config again with the ring inferred from its
    first scans (``--sensor auto``) under the user's ``--set``, and what metrics.json records of
    the input. Warns when the ring and the data disagree."""
    from caelo_graph.config import explicit_vertical_correction
    from caelo_graph.io.datasets import open_sequence, parse_frames
    from caelo_graph.sensors import infer_ring, ring_warning

    path = getattr(args, "path", None)
    seq = open_sequence(
        name, cfg, args.kitti_root, parse_frames(args.frames), path=path,
        dataloader=getattr(args, "dataloader", None), topic=getattr(args, "topic", None),
        vertical_correction_deg=explicit_vertical_correction(cfg, args.set or []),
    )
    ring = infer_ring(seq, args)
    if ring is not None:
        cfg = config_from_args(args, backend_sets(args))
        if "beams" in ring:  # (else the default ring: infer_ring has said so)
            log.info("%s: ring inferred from the data (%s): %d beams, %.2f..%.2f deg, %d columns", seq.name,
                     ring["source"], ring["beams"], ring["fov_up_deg"], ring["fov_down_deg"], ring["cols"])
    warning = ring_warning(cfg.projection)
    if warning:
        log.warning("%s", warning)
    rings = getattr(seq, "ring_count", None)
    if rings and rings != cfg.projection.beams:
        log.warning("%s: the data's ring field has %d rings, the projection %d beams; pass --sensor "
                    "(e.g. VLP-16, HDL-32E, OS1-128) or --set projection.beams=...", seq.name, rings,
                    cfg.projection.beams)
    info: dict[str, Any] = {"vertical_correction_deg": getattr(seq, "vertical_correction_deg", None)}
    if path is not None:
        info["input"] = str(Path(path).expanduser().resolve())
    if getattr(seq, "topic", None):
        info["topic"] = seq.topic
    if getattr(args, "sensor", None):
        info["sensor"] = args.sensor
    if ring is not None:
        info["ring_geometry"] = ring
    return seq, cfg, info


class _Progress:
    """One sequence's run with its progress bar and, with ``--viz``, the live viewer; keeps the
    last frame's odometry (the loop database ``--save-map`` saves, the viewer's last picture)."""

    def __init__(self, args: argparse.Namespace, bar_cls: Any, seq: Any, cfg: PipelineConfig) -> None:
        self.args, self.bar_cls, self.seq, self.cfg = args, bar_cls, seq, cfg
        self.bar: Any = None
        self.viewer: Any = None
        self.last_run: Any = None
        self.last_viewed: Any = None
        self.after_run: Any = None
        self.protected: list[Path] = []  # folders no output may enter (--prior-map)

    def on_start(self, folder: Path) -> None:
        if getattr(self.args, "viz", None):
            from caelo_graph.viz.live import RerunViewer

            self.viewer = RerunViewer(self.args.viz, f"caelo-graph {self.seq.name}", overwrite=self.args.overwrite)
        # Start-up is over (torch, the models, the data): those objects live as long as the run.
        # Out of the collector's sight from here on, then collection resumes (see gc.disable in run).
        gc.freeze()
        gc.enable()
        print(f"caelo-graph odom: sequence {self.seq.name}, {len(self.seq)} scans, back end "
              f"{self.cfg.backend.kind} -> {folder}", file=sys.stderr)
        self.bar = self.bar_cls(len(self.seq), "odom", "frame", not self.args.no_progress)

    def on_frame(self, index: int, state: dict[str, Any]) -> None:
        self.last_run = state["odometry"]
        loops = getattr(state["odometry"], "loops", None)
        extra = {"loops": len(loops.accepted)} if loops is not None else {}
        self.bar.update(1, kf=state["keyframes"], failed=state["failed"], **extra)
        if self.viewer is not None:
            self.viewer.log_frame(index, state["odometry"], state.get("scan"))
            self.last_viewed = state["odometry"]

    def run(self, info: dict[str, Any], stop: StopSignals) -> Any:
        """:func:`caelo_graph.runs.outputs.run_to_folder` with these callbacks; the bar and the
        viewer are closed whatever happens."""
        from caelo_graph.runs.outputs import run_to_folder

        args = self.args
        # No collection during the start-up's imports (~1M long-lived objects: three full
        # collections, ~0.3 s of a one-frame run); on_start freezes them and turns it back on.
        gc.disable()
        try:
            return run_to_folder(
                self.seq, self.cfg, args.out, overwrite=args.overwrite, config_file=getattr(args, "config", None),
                map_voxel=getattr(args, "map_voxel", 0.2), info=info, command=command_line(),
                on_start=self.on_start, on_frame=self.on_frame, should_stop=lambda: stop.requested,
                after_run=self.after_run, protected=self.protected,
            )
        finally:
            gc.enable()
            if self.bar is not None:
                self.bar.close()
            if self.viewer is not None:
                self.viewer.close(self.last_viewed)


def prior_map_step(folder: Path, seq: Any, cfg: PipelineConfig) -> Any:
    """``--prior-map``: the session in ``folder``, loaded now (refused in one line when made with
    other weights, sensor geometry or place context), and the step that places the finished run
    in its frame (:func:`caelo_graph.loops.prior_map.relocalise_run`): poses and poses_f2f moved."""
    import dataclasses

    import numpy as np

    from caelo_graph.loops.prior_map import relocalise_run
    from caelo_graph.loops.session import load_session, session_meta
    from caelo_graph.runs.outputs import resolved_weights

    _, weights = resolved_weights(cfg)
    session = load_session(folder, session_meta(cfg, {n: r.get("sha256") for n, r in weights.items()}))

    def after(odometry: Any, result: Any) -> tuple[Any, dict[str, Any]]:
        placement = relocalise_run(session, odometry, seq, result, cfg)
        block = {**placement.summary, "prior_map": str(Path(folder).expanduser().resolve())}
        if placement.poses is None:
            return result, {"relocalisation": block}
        move = placement.poses[0] @ np.linalg.inv(result.poses[0])
        return dataclasses.replace(result, poses=placement.poses, poses_f2f=move @ result.poses_f2f), \
            {"relocalisation": block}

    return after


def report(seq: Any, run: Any, stop: StopSignals) -> int:
    """Print what the run did (and why it stopped early) and return the exit code: 1 after an
    unexpected error, 128 + the signal after a stop, else 0."""
    result, metrics = run.result, run.metrics
    if result.error:  # an unexpected error ended the run: the frames before it are written
        print(f"caelo-graph odom: error: {result.error}; wrote the {len(result.poses)} frames before it "
              f"to {run.folder}", file=sys.stderr)
    elif run.interrupted:
        why = stop.name() or "interrupted"
        print(f"{why}: wrote the {len(result.poses)} frames done so far to {run.folder}", file=sys.stderr)
    stats = metrics["frame_to_frame"]
    print(f"sequence {seq.name}: {len(result.poses)} frames, {len(result.keyframes)} keyframes, "
          f"{len(result.failed_frames)} failed pairs, {result.frames_per_second:.2f} frames/s")
    print(keypoints_line(metrics.get("keypoints_per_frame")))
    if "ate_m" in metrics:
        print(format_metrics(metrics))
    reloc = metrics.get("relocalisation")
    if reloc is not None:
        where = (f"fixed at frame {reloc['first_fix_frame']}, {reloc['inter_session_loops']} inter-session loops"
                 if reloc["fixed"] else "not fixed: poses in the drive's own frame")
        print(f"  prior map: {where} ({reloc['queries']} keyframes searched, {reloc['ms_per_query']:.0f} ms each)")
    if result.loop_stats is not None:
        ls = result.loop_stats
        print(f"  loops: {ls['accepted']} accepted, {ls['rejected']} rejected of {ls['candidates']} candidates "
              f"({ls['queries']} keyframes searched, {ls['ms_per_frame']:.1f} ms/frame)")
    if stats["flags"]:
        print(f"  marked frames: {stats['flags']}")
    print(f"outputs: {run.folder}")
    if result.error and not stop.requested:
        return 1
    return stop.exit_code if run.interrupted else 0


def keypoints_line(kp: dict[str, Any] | None) -> str:
    """The printed summary's keypoints per frame (min / median / max, and the frames without)."""
    if not kp or kp.get("min") is None:
        return "  keypoints per frame: none recorded"
    line = f"  keypoints per frame: min {kp['min']}, median {kp['median']:g}, max {kp['max']}"
    if kp.get("frames_without"):
        line += f" ({kp['frames_without']} frames without any: nothing to match there)"
    return line


def run_batch_command(args: argparse.Namespace, bar_cls: Any, seqs: list[str]) -> int:
    """Several sequences: one results folder each under ``--out``, then ``--out/summary.json``.
    Exit code 1 when any sequence failed (each failure is in the summary with its error)."""
    from caelo_graph.config import load_config
    from caelo_graph.errors import ConfigError
    from caelo_graph.runs import batch

    if getattr(args, "path", None):
        raise ConfigError("several sequences come from --kitti-root/--seq, not PATH")
    if getattr(args, "prior_map", None):
        raise ConfigError("--prior-map places one drive: give one sequence")
    if not seqs:
        raise ConfigError("--ray / --resume need the sequences: --seq 00 01 ...")
    if len(set(seqs)) != len(seqs):
        raise ConfigError(f"--seq names a sequence twice: {' '.join(seqs)}")
    sets = config_sets(args, backend_sets(args))
    load_config(getattr(args, "config", None), sets)  # every value checked before anything runs
    root = batch.open_batch_root(args.out, args.overwrite, args.resume,
                                 {"sequences": seqs, "command": command_line()})
    # A Ray worker runs in another folder: the data and the config go to it as absolute paths.
    kitti_root = str(Path(args.kitti_root).expanduser().resolve()) if args.kitti_root else None
    config = getattr(args, "config", None)
    config = str(Path(config).resolve()) if config and Path(config).is_file() else config
    every = [batch.SequenceTask(s, str(root.path / s), kitti_root, args.frames, config, tuple(sets), overwrite=True)
             for s in seqs]

    def note(message: str) -> None:
        print(f"caelo-graph odom: {message}", file=sys.stderr)

    try:
        tasks, skipped = batch.resume_plan(every, args.resume, note)
    except BaseException:
        batch.abandon_marked(root)
        raise
    if skipped:
        note(f"--resume: skipped {len(skipped)} complete sequence(s): {' '.join(t.seq for t in skipped)}")
    note(f"{len(tasks)} sequence(s), {f'Ray ({args.ray})' if args.ray else 'one after another'} -> {root.path}")
    bar = bar_cls(len(tasks), "sequences", "seq", not args.no_progress)
    frames_bar = bar_cls(None, "frames", "frame", not args.no_progress)

    def on_done(r: batch.TaskResult) -> None:
        bar.update(1, last=f"{r.seq} {'ok' if r.ok else 'failed'}")
        if not r.ok:
            note(f"sequence {r.seq} failed: {r.error}")

    try:
        with StopSignals() as stop:
            results = batch.run_batch(tasks, args.ray, on_frame=lambda s, i, st: frames_bar.update(1, seq=s),
                                      on_done=on_done, should_stop=lambda: stop.requested)
    except BaseException:
        batch.abandon_marked(root)
        raise
    finally:
        bar.close()
        frames_bar.close()
    done = [batch.TaskResult(t.seq, True, t.out, _read_metrics(Path(t.out))) for t in skipped]
    everything = sorted(done + results, key=lambda r: seqs.index(r.seq))
    by_seq = {t.seq: t for t in every}
    summary = batch.pooled_summary(everything, batch.written_trajectories([by_seq[r.seq] for r in everything],
                                                                          everything))
    batch.write_summary(root.staging(), summary)
    root.commit("interrupted" if stop.requested else "complete", {"sequences": seqs, "command": command_line()})
    pooled = summary["pooled"]
    print(f"{len(summary['sequences'])} sequence(s) done, {len(summary['failed'])} failed")
    if pooled.get("segments"):
        print(f"  pooled devkit drift t_err {pooled['t_err_pct']:.3f} %   r_err {pooled['r_err_deg_per_100m']:.4f} deg/100 m")
    if pooled.get("ate_mean_m") is not None:
        print(f"  ATE mean over sequences {pooled['ate_mean_m']:.3f} m")
    print(f"outputs: {root.path} (summary.json)")
    if stop.requested:
        return stop.exit_code
    return 1 if summary["failed"] else 0


def _read_metrics(folder: Path) -> dict[str, Any]:
    import json

    return json.loads((folder / "metrics.json").read_text())
