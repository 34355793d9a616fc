"""``caelo-graph``: the command line. The only module that touches argv, progress bars and exit codes.

Heavy imports (torch, open3d, gtsam, matplotlib) happen inside the commands, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from caelo_graph import __version__
from caelo_graph.commands.options import (  # noqa: F401  (add_data_args: scripts/ use it from here)
    CONFIG_HELP, add_data_args, config_argument, non_negative_float, non_negative_int, positive_float,
    positive_int,
)
from caelo_graph.errors import CaeloError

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
        if command is not None and command != name:
            sub.add_parser(name, help=summary)
        elif name in _IN_CLI:
            _IN_CLI[name](sub)
        else:
            command_module(name).add_parser(sub, name, summary)
    return ap


def _add_train(sub: Any) -> None:
    p = sub.add_parser(
        "train", help="train the 2D or 3D CAE without labels",
        description="Unsupervised training. cae2d: MSE reconstruction of spherical-ring crops. cae3d: BCE "
        "reconstruction of voxel patches around interest points detected by the trained cae2d.",
        epilog="examples:\n"
        "  caelo-graph train cae2d --kitti-root ~/kitti --epochs 10 --out runs/cae2d\n"
        "  caelo-graph train cae3d --kitti-root /data/kitti --ray auto --workers 8 --out /shared/runs/cae3d",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("net", choices=["cae2d", "cae3d"])
    p.add_argument("--kitti-root", metavar="PATH")
    p.add_argument("--seqs", nargs="+", metavar="SS", help="sequences (default: all under the root)")
    p.add_argument("--config", type=config_argument, metavar="FILE|NAME",
                   help="YAML config, a file or a bundled name (train, projection, detection, description sections)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    p.add_argument("--epochs", type=positive_int, help="passes over the training set (train.epochs, default 10)")
    p.add_argument("--batch-size", type=positive_int,
                   help="patches or crops per step (train.<net>.batch_size, default 4 crops, 256 patches)")
    p.add_argument("--lr", type=positive_float, help="Adam learning rate (> 0; train.lr, default 1e-3)")
    p.add_argument("--seed", type=int, help="weights, shuffling and patch draws (train.seed, default 0)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (train.device, default cpu)")
    p.add_argument("--cae2d", default="cae2d.pt",
                   help="cae2d weights for cae3d's interest points: the shipped 'cae2d.pt' or a path")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="run folder (default runs/<net>): a new or empty one, or an earlier run's with --resume or --overwrite")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an earlier training run's folder (only the files training writes are replaced)")
    g = p.add_argument_group("data-parallel on Ray (pip install 'caelo-graph[ray]')")
    g.add_argument(
        "--ray", nargs="?", const="local", metavar="ADDRESS",
        help="extract the samples with Ray Data and train with Ray Train (DDP): a local Ray sized to the "
        "machine, or the cluster at ADDRESS ('auto', 'ray://host:10001'); the same files as without it",
    )
    g.add_argument("--workers", type=positive_int, metavar="N",
                   help="training workers (default 1: the single-process result); --batch-size is per worker")
    g.add_argument("--cpus-per-worker", type=positive_int, metavar="C", help="CPUs (torch threads) per worker (default 1)")
    p.add_argument("--no-progress", action="store_true")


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


#: The parsers not yet in their command's module.
_IN_CLI = {"train": _add_train}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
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
