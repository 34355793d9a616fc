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
from types import FrameType
from typing import Any

from caelo_graph.commands.common import StopSignals, command_line, config_from_args
from caelo_graph.config import check_positive_int
from caelo_graph.errors import ConfigError

#: The most frames synth writes: 100,000 scans are 2.8 hours of a 10 Hz drive and about 200 GB
#: (2 MB a scan), 22 times KITTI's longest odometry sequence (00: 4,541 scans); beyond it the drive
#: is a mistake (99999999999 would be 200 PB, and its poses alone 13 TB of memory).
MAX_FRAMES = 100_000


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
