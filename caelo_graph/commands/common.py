"""What the commands share: the config from the arguments, the data a run reads (no output goes
inside it), stop signals, the metrics table."""

from __future__ import annotations

import argparse
import shlex
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the config (numpy, yaml) loads when a command runs, not for --help
    from caelo_graph.config import PipelineConfig


def config_sets(
    args: argparse.Namespace, extra: Sequence[str] = (), before: Sequence[str] = ()
) -> list[str]:
    """The ``--set`` items the arguments stand for, in the order they apply: the ``--sensor``
    preset, ``before`` (a command's defaults that ``--set`` overrides: ``match --weights``), each
    ``--set``, then ``extra`` (flags that override ``--set``: ``--backend``, ``--loops``)."""
    preset: list[str] = []
    if getattr(args, "sensor", None):
        from caelo_graph.sensors import AUTO, projection_overrides, ring_weights, sensor_model

        auto = args.sensor.lower() == AUTO  # the ring inferred from the data (sensors.infer_ring)
        preset = (list(getattr(args, "ring_sets", [])) if auto
                  else projection_overrides(args.sensor) + ring_weights(sensor_model(args.sensor).beams))
    return [*preset, *before, *(getattr(args, "set", None) or []), *extra]


def config_from_args(
    args: argparse.Namespace, extra: Sequence[str] = (), before: Sequence[str] = ()
) -> PipelineConfig:
    """``--config``, then :func:`config_sets`: the one config of every command, validated before
    anything runs."""
    from caelo_graph.config import load_config

    return load_config(getattr(args, "config", None), config_sets(args, extra, before))


def json_target(args: argparse.Namespace, cfg: PipelineConfig, data: list[Path]) -> Path | None:
    """``--json`` (match, compare): a new file (or any with ``--overwrite``) outside the data, its
    weights and config (:func:`caelo_graph.io.results.check_output_file`), checked before anything
    is read."""
    if not args.json:
        return None
    from caelo_graph.io.results import check_output_file
    from caelo_graph.runs.outputs import resolved_weights

    model = resolved_weights(cfg)[0].model
    others = [model.cae2d, model.cae3d, *([args.config] if getattr(args, "config", None) else [])]
    return check_output_file(args.json, "--json", args.overwrite, data, others)


def kitti_data(root: str | Path, names: list[str | None]) -> list[Path]:
    """What a run over the KITTI sequences ``names`` under ``root`` reads (``sequences/SS``,
    ``poses/SS.txt``), for :func:`caelo_graph.io.results.check_outside_data`; the synthetic drive
    (``synthetic``; None: the bundled sample's) reads no files but the sample's."""
    from caelo_graph.io.kitti import SAMPLE_ROOT

    out: list[Path] = []
    for name in names:
        name = name or "00"
        if name != "synthetic":
            base = Path(root) if root else SAMPLE_ROOT
            out += [base / "sequences" / name, base / "poses" / f"{name}.txt"]
    return out


def command_line() -> str:
    """The command as typed, shell-quoted (for metrics.json and the weights' metadata)."""
    return "caelo-graph " + " ".join(shlex.quote(a) for a in sys.argv[1:])


class StopSignals:
    """SIGINT (Ctrl-C) and SIGTERM during a long run, handled so that finished work is kept.

    The first signal only asks the run to stop: :attr:`requested` becomes true and the command
    checks it between frames, then writes the frames done so far. Every later signal says that the
    outputs are being written and is otherwise ignored, so a second Ctrl-C or a SIGTERM cannot cut
    the writing short. Outside the main thread (where handlers cannot be installed) it does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.received is not None

    @property
    def exit_code(self) -> int:
        """128 + the signal number: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + int(self.received or signal.SIGINT)

    def name(self) -> str:
        return signal.Signals(self.received).name if self.received else ""

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum
            print(f"\ncaelo-graph: {signal.Signals(signum).name}: stopping after the frames in flight, "
                  "then writing the frames done so far", file=sys.stderr)
        else:
            print(f"\ncaelo-graph: {signal.Signals(signum).name}: already stopping, writing the results",
                  file=sys.stderr)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()


#: The ATE's label for each alignment of :func:`caelo_graph.evaluation.evaluate`.
ALIGNED = {"se3": "SE3-aligned", "sim3": "Sim3-aligned", "none": "unaligned"}


def format_metrics(d: dict) -> str:
    """The metrics of :func:`caelo_graph.evaluation.evaluate` as a short table."""

    def f(v: object, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"frames {d.get('frames')}, path {f(d.get('path_length_m'), '.1f')} m, devkit segments {d.get('segments')}",
        f"  devkit drift     t_err {f(d.get('t_err_pct'), '.3f')} %   r_err {f(d.get('r_err_deg_per_100m'), '.4f')} deg/100 m",
        f"  ATE ({ALIGNED.get(d.get('alignment') or 'se3', 'SE3-aligned')}) {f(d.get('ate_m'), '.3f')} m"
        + (f" (scale {d['scale']:.6g})" if d.get("scale") is not None else "")
        + f"    end-point drift {f(d.get('endpoint_drift_pct'), '.3f')} %",
        f"  consecutive pairs RTE {f(d.get('rte_mean_m'), '.3f')} m   RRE {f(d.get('rre_mean_deg'), '.3f')} deg "
        f"(geodesic {f(d.get('rre_geodesic_mean_deg'), '.3f')})   success {f(d.get('success_pct'), '.1f')} %",
    ]
    if d.get("note"):
        lines.append(f"  note: {d['note']}")
    return "\n".join(lines)
