"""``caelo-graph synth``: write a simulated drive as a KITTI odometry tree.

Config (``--config``, then ``--set synthetic.*``, then ``--frames``, at most :data:`MAX_FRAMES`)
-> the target checked (:func:`caelo_graph.io.kitti_export.check_target`, before any work) -> the drive
(:class:`caelo_graph.sim.synthetic.SyntheticSequence`) -> :func:`caelo_graph.io.kitti_export.write_kitti_sequence` (the free space checked first).
The tree is then read like any KITTI one, e.g. ``caelo-graph odom --kitti-root ROOT --seq 91``
or ``caelo-graph odom ROOT/sequences/91``, and by KISS-ICP / KISS-SLAM.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import FrameType
from typing import Any

from caelo_graph.commands.common import StopSignals, command_line, config_from_args
from caelo_graph.commands.options import add_config_args, command_parser
from caelo_graph.errors import ConfigError

#: The most frames synth writes: 100,000 scans are 2.8 hours of a 10 Hz drive and about 200 GB
#: (2 MB a scan), 22 times KITTI's longest odometry sequence (00: 4,541 scans); beyond it the drive
#: is a mistake (99999999999 would be 200 PB, and its poses alone 13 TB of memory).
MAX_FRAMES = 100_000


DESCRIPTION = """\
Simulate a drive (synthetic.route: open, loop or reverse; see caelo_graph.sim.synthetic) and
write it in the KITTI odometry layout: ROOT/sequences/SS/velodyne/NNNNNN.bin (float32 x, y, z,
reflectance; about 2 MB a scan), calib.txt (KITTI 00's P0-P3 and Tr), times.txt, a marker
caelo-synthetic.json (the settings; it makes our reader skip KITTI's vertical correction), and
ROOT/poses/SS.txt (ground truth in the camera frame, as KITTI's). Every tool (ours, KISS-ICP,
KISS-SLAM) then reads the same scans. The sequence is staged and moved in when complete, so a
failure or Ctrl-C writes nothing."""
EXAMPLES = """\
caelo-graph synth --out ~/synth --set synthetic.route=loop --frames 900   # -> sequences/91
caelo-graph synth --out ~/synth --set synthetic.route=reverse --set synthetic.seed=3 --name 95
caelo-graph odom --kitti-root ~/synth --seq 91"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph synth``'s options: where, what to call it, how long, the synthetic config."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    p.add_argument("--out", type=Path, required=True, metavar="ROOT",
                   help="KITTI root to write into (made if missing; other sequences in it are left alone)")
    p.add_argument("--name", metavar="SS",
                   help="sequence name (default by route: open 90, loop 91, reverse 92, outside KITTI's 00-21)")
    p.add_argument("--frames", metavar="N", help="number of scans, 10 Hz (default: the config's synthetic.frames, 100)")
    add_config_args(p, "YAML config (a file or a bundled name); only its synthetic section is used",
                    "override a synthetic.* value: route (open|loop|reverse), seed, frames, range_noise_m "
                    "(repeatable)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace sequences/SS and poses/SS.txt when synth wrote them earlier (never other data)")
    p.add_argument("--format", choices=("bin", "pcd"), default="bin",
                   help="scan files: bin (KITTI's float32 x y z reflectance) or pcd (x y z intensity t: each "
                   "point's time, for synthetic.sweep_s > 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


class _Stop(StopSignals):
    """StopSignals with synth's words: a stop writes nothing (the staging folder is removed)."""

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        import signal

        first = self.received is None
        if first:
            self.received = signum
        print(f"\ncaelo-graph synth: {signal.Signals(signum).name}: "
              + ("stopping; nothing will be written" if first else "already stopping"), file=sys.stderr)


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph import __version__
    from caelo_graph.config import check_positive_int
    from caelo_graph.io.kitti_export import DEFAULT_NAMES, check_target, write_kitti_sequence
    from caelo_graph.sim.synthetic import from_config

    for item in args.set or []:
        key = item.split("=", 1)[0].strip()
        if not key.startswith("synthetic."):
            raise ConfigError(f"--set {key}: synth takes synthetic.* keys only")
    extra = [f"synthetic.frames={check_positive_int(args.frames, '--frames')}"] if args.frames else []
    syn = config_from_args(args, extra).synthetic
    if syn.frames > MAX_FRAMES:
        raise ConfigError(f"--frames {syn.frames}: synth writes at most {MAX_FRAMES} frames "
                          f"(2.8 h at 10 Hz, about {MAX_FRAMES * 2 // 1000} GB); write several sequences instead")
    name = args.name or DEFAULT_NAMES[syn.route]
    seq_dir, poses_file = check_target(args.out, name, args.overwrite)  # before the work
    seq = from_config(syn)
    info = {"route": syn.route, "seed": syn.seed, "range_noise_m": syn.range_noise_m,
            "sweep_s": syn.sweep_s, "speed_mps": syn.speed_mps, "format": getattr(args, "format", "bin"),
            "start_m": syn.start_m, "direction": syn.direction, "drive_seed": seq.drive_seed,
            "lap_length_m": seq.lap_length_m, "path_length_m": seq.path_length_m,
            "version": __version__, "command": command_line()}
    bars: list[Any] = []

    def on_start() -> None:  # the target and the free space are checked: the writing starts
        lap = f", lap {seq.lap_length_m:.0f} m" if seq.lap_length_m is not None else ""
        print(f"caelo-graph synth: route {syn.route}, seed {syn.seed}, {syn.frames} frames, "
              f"{seq.path_length_m:.0f} m{lap} -> {seq_dir}", file=sys.stderr)
        bars.append(bar_cls(len(seq), "synth", "frame", not args.no_progress))

    try:
        with _Stop() as stop:
            res = write_kitti_sequence(seq, args.out, name, overwrite=args.overwrite, info=info,
                                       on_start=on_start, on_frame=lambda i: bars[0].update(1),
                                       should_stop=lambda: stop.requested, fmt=getattr(args, "format", "bin"))
    finally:
        for bar in bars:
            bar.close()
    if res.interrupted:
        print(f"caelo-graph synth: {stop.name() or 'stopped'} after {res.frames} of {len(seq)} frames; "
              "nothing written", file=sys.stderr)
        return stop.exit_code
    print(f"wrote {res.frames} scans ({res.scan_bytes / 1e6:.0f} MB) to {seq_dir}, ground truth to {poses_file} "
          f"in {res.seconds:.1f} s")
    print(f"read it with: caelo-graph odom --kitti-root {args.out} --seq {name}")
    return 0
