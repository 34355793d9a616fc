"""``caelo-graph``: the command line. The only module that touches argv, progress bars and exit codes.

Heavy imports (torch, open3d, gtsam, matplotlib) happen inside the commands, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Callable

from caelo_graph import __version__
from caelo_graph.errors import CaeloError

log = logging.getLogger("caelo_graph")

EXAMPLES = """\
examples:
  caelo-graph odom                                  # the bundled KITTI sample (00, frames 16-35)
  caelo-graph odom --kitti-root ~/kitti --seq 07    # a full KITTI sequence
  caelo-graph odom --seq synthetic --set synthetic.frames=500 --backend backward
  caelo-graph match --kitti-root ~/kitti --seq 00 --max-gap 9 --json match.json
  caelo-graph eval poses/00.txt results/latest/poses.txt --json
  caelo-graph train cae2d --kitti-root ~/kitti --epochs 10 --out runs/cae2d

The KITTI root comes from --kitti-root, else $CAELO_KITTI_ROOT, else data.kitti_root of the
config; with none of them the bundled sample is used.
"""


def _add_data_args(p: argparse.ArgumentParser, seq_default: str | None = None) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--kitti-root", metavar="PATH", help="KITTI odometry root (sequences/, poses/)")
    g.add_argument(
        "--seq", default=seq_default, metavar="SS",
        help="sequence: 00-21, or 'synthetic' for the simulated HDL-64E drive (default: the bundled sample)",
    )
    g.add_argument("--frames", metavar="A:B", help="scans by position, as a Python slice (e.g. 0:100)")
    g.add_argument("--config", metavar="FILE", help="YAML config overriding configs/default.yaml's values")
    g.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override one config value, e.g. --set matching.seed=3 (repeatable)",
    )


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _positive_float(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got '{text}'")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="caelo-graph",
        description="CAE-LO LiDAR odometry (Yin et al., 2020) with a GTSAM factor-graph back end.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"caelo-graph {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "odom", help="run the odometry on a sequence and write poses, metrics and plots",
        description="Run CAE-LO odometry: detect, describe, match + RANSAC, keyframes by matching-pair "
        "transfer, EIP ICP between keyframes, then a back end. Writes poses.txt (KITTI, camera frame), "
        "poses_f2f.txt, keyframes.txt, config.yaml, metrics.json and trajectory.png into --out.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_data_args(p)
    p.add_argument("--backend", choices=["backward", "graph", "none"], help="back end (default: config's backend.kind)")
    p.add_argument(
        "--out", type=Path, metavar="DIR",
        help="output folder: a new or empty one, or an earlier caelo-graph result with --overwrite; never "
        "the data or a folder above it (default results/<seq>_<timestamp>, with a 'results/latest' link)",
    )
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace the earlier caelo-graph result in --out (only the files that run wrote; others stay)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_odom)

    p = sub.add_parser(
        "eval", help="KITTI devkit drift, ATE, RTE/RRE of estimated poses against ground truth",
        description="Evaluate estimated poses against ground truth. GT and EST may be repeated in pairs "
        "(--pair GT EST) to pool the devkit metric over several sequences. Files are KITTI (12 numbers "
        "a line) or TUM (8 columns).",
    )
    p.add_argument("gt", type=Path, help="ground-truth pose file")
    p.add_argument("est", type=Path, help="estimated pose file")
    p.add_argument("--pair", nargs=2, action="append", default=[], type=Path, metavar=("GT", "EST"), help="another sequence to pool")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "match", help="the paper's Table 3 protocol: frame pairs (i, i+k), k = 1..K",
        description="Match frame pairs (i, i+k) for k = 1..K with descriptors + RANSAC and report RTE, "
        "RRE, success rate, inlier ratio and RANSAC iterations per gap and overall.",
    )
    _add_data_args(p)
    p.add_argument("--max-gap", type=_positive_int, default=1, metavar="K", help="largest frame gap (default 1)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_match)

    p = sub.add_parser(
        "train", help="train the 2D or 3D CAE without labels",
        description="Unsupervised training. cae2d: MSE reconstruction of spherical-ring crops. cae3d: BCE "
        "reconstruction of voxel patches around interest points detected by the trained cae2d.",
    )
    p.add_argument("net", choices=["cae2d", "cae3d"])
    p.add_argument("--kitti-root", metavar="PATH")
    p.add_argument("--seqs", nargs="+", metavar="SS", help="sequences (default: all under the root)")
    p.add_argument("--config", metavar="FILE", help="YAML config (projection, detection, description sections)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    p.add_argument("--epochs", type=_positive_int, default=10)
    p.add_argument("--batch-size", type=_positive_int, help="patches or crops per step (default: the net's)")
    p.add_argument("--lr", type=_positive_float, default=1e-3, help="Adam learning rate (> 0, default 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    p.add_argument("--cae2d", default="cae2d.pt",
                   help="cae2d weights for cae3d's interest points: the shipped 'cae2d.pt' or a path")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="run folder (default runs/<net>); one holding a checkpoint needs --resume")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train)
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


def cmd_eval(args: argparse.Namespace) -> int:
    from caelo_graph.commands import evaluate

    return evaluate.run(args)


def cmd_odom(args: argparse.Namespace) -> int:
    from caelo_graph.commands import odom

    return odom.run(args, _Bar)


def cmd_match(args: argparse.Namespace) -> int:
    from caelo_graph.commands import match

    return match.run(args, _Bar)


def cmd_train(args: argparse.Namespace) -> int:
    from caelo_graph.commands import train

    return train.run(args, _Bar)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not args.command:
        parser.print_help()
        return 2
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except CaeloError as err:
        print(f"caelo-graph {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"caelo-graph {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
