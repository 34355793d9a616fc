"""``caelo-graph``: the command line, a registry of the commands in :mod:`caelo_graph.commands`.

Each command's module owns its parser (``add_parser``) and its ``run``; the options several share
are defined once in :mod:`caelo_graph.commands.options`. This module lists the commands, builds the
parser of the one named (the others are only listed, so ``caelo-graph --help`` imports none), and is
the only one that touches argv, progress bars and exit codes. Heavy imports (torch, open3d, gtsam,
matplotlib) happen inside the commands' ``run``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from caelo_graph import __version__
from caelo_graph.commands.options import add_data_args  # noqa: F401  (scripts/ take it from here)
from caelo_graph.errors import CaeloError
from caelo_graph.runs import memory

log = logging.getLogger("caelo_graph")

EXAMPLES = """\
examples:
  caelo-graph odom                                  # the bundled KITTI sample (00, frames 16-35)
  caelo-graph odom --kitti-root ~/kitti --seq 07    # a full KITTI sequence
  caelo-graph odom drive.bag --sensor VLP-16        # a ROS 1 bag (ROS 2: the bag folder, .db3, .mcap)
  caelo-graph odom ~/scans/ --map-voxel 0.1         # a folder of .bin/.pcd/.ply/.npy scans
  caelo-graph dump-config --set matching.seed=3     # the resolved config as YAML
  caelo-graph odom --seq synthetic --set synthetic.frames=500 --backend backward
  caelo-graph match --kitti-root ~/kitti --seq 00 --max-gap 9 --json match.json
  caelo-graph match --kitti-root ~/kitti --seqs 01 02 03 --weights authors
  caelo-graph compare --kitti-root ~/kitti --seqs 01 02 03 --json compare.json
  caelo-graph eval poses/00.txt results/latest/poses.txt --json
  caelo-graph train cae2d --kitti-root ~/kitti --epochs 10 --out runs/cae2d

The KITTI root comes from --kitti-root, else $CAELO_KITTI_ROOT, else data.kitti_root of the
config; with none of them the bundled sample is used.
"""


#: The commands, in the order ``--help`` lists them: name -> (its module in :mod:`caelo_graph.commands`,
#: the one-line help). Each module has ``add_parser(sub, name, summary)`` and ``run(args, bar_cls)``.
COMMANDS: dict[str, tuple[str, str]] = {
    "odom": ("odom", "run the odometry on a sequence and write poses, metrics and plots"),
    "dump-config": ("dump_config", "print the resolved config (defaults, --config, --sensor, --set) as YAML"),
    "eval": ("evaluate", "KITTI devkit drift, ATE, RTE/RRE of estimated poses against ground truth"),
    "match": ("match", "the paper's Table 3 protocol: frame pairs (i, i+k), k = 1..K, one or several sequences"),
    "compare": ("compare", "every back end and KISS-ICP on the same scans: ATE and drift, per sequence and pooled"),
    "synth": ("synth", "write the simulated HDL-64E drive as a KITTI odometry tree (scans, calib, times, poses)"),
    "train": ("train", "train the 2D or 3D CAE without labels"),
    "merge": ("merge", "join two sessions saved with odom --save-map into one (one graph, inter-session loops)"),
}


def command_module(name: str) -> Any:
    """The module of command ``name`` (imported now: the commands' imports wait until one is named)."""
    from importlib import import_module

    return import_module(f"caelo_graph.commands.{COMMANDS[name][0]}")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``caelo-graph`` parser. ``command``: build only that command's options and list the
    others by name and help (what :func:`main` does, so that ``--help`` imports no command);
    None: every command's."""
    ap = argparse.ArgumentParser(
        prog="caelo-graph",
        description="CAE-LO LiDAR odometry (Yin et al., 2020) with a GTSAM factor-graph back end.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"caelo-graph {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, summary) in COMMANDS.items():
        if command is None or command == name:
            command_module(name).add_parser(sub, name, summary)
        else:
            sub.add_parser(name, help=summary)  # listed: its options are read when it is named
    return ap


class _Bar:
    """tqdm wrapped so the library only sees plain callbacks."""

    def __init__(self, total: int | None, desc: str, unit: str, enabled: bool = True) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True, file=sys.stderr)

    def update(self, n: int = 1, **postfix: object) -> None:
        if postfix:
            self.bar.set_postfix(postfix, refresh=False)
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the command; its exit code, 2 after a
    :class:`CaeloError` (printed as one line), 130 after Ctrl-C outside a command's own handling."""
    argv = sys.argv[1:] if argv is None else list(argv)
    memory.limit_if_asked()  # CAELO_GRAPH_LOW_MEMORY=1: freed big blocks back to the OS
    named = next((a for a in argv if not a.startswith("-")), "")  # the command; "": none
    parser = build_parser(named if named in COMMANDS else "")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(command_module(args.command).run(args, _Bar))
    except CaeloError as err:
        print(f"caelo-graph {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"caelo-graph {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The console script (and ``python -m caelo_graph.cli``): :func:`main`, then the process ends
    without the interpreter's teardown. With torch loaded that teardown (freeing ~200k objects
    module by module, then torch's C++ registries) takes ~0.5 s of a one-frame run.
    The atexit handlers still run and the streams are flushed; main() itself, as called by
    tests and scripts, returns as before."""
    import atexit
    import os

    code = main()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
