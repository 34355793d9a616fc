"""``caelo-graph``: the command line. The only module that touches argv, progress bars and exit codes.

Heavy imports (torch, open3d, gtsam, matplotlib) happen inside the commands, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any, Callable

from caelo_graph import __version__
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


#: The configs that ship inside the package; ``--config NAME`` finds ``NAME.yaml`` here.
CONFIGS_DIR = Path(__file__).resolve().parent / "configs"
CONFIG_HELP = "YAML config overriding the defaults: a file, or a bundled one by name (default, fast)"


def bundled_configs() -> list[str]:
    """The names of the configs shipped in :data:`CONFIGS_DIR` (``fast`` for ``fast.yaml``)."""
    return sorted(p.stem for p in CONFIGS_DIR.glob("*.yaml"))


def config_argument(text: str) -> str:
    """``--config``: an existing file as given, else a bundled config by name (``fast`` or
    ``fast.yaml``: ``caelo_graph/configs/fast.yaml``). A bare name that is neither is refused with
    the bundled names; anything with a folder in it goes to the config reader unchanged (which
    names a missing file)."""
    if not text or Path(text).expanduser().exists() or "/" in text or "\\" in text:
        return text
    stem = text.removesuffix(".yaml").removesuffix(".yml")
    if (CONFIGS_DIR / f"{stem}.yaml").is_file():
        return str(CONFIGS_DIR / f"{stem}.yaml")
    raise argparse.ArgumentTypeError(
        f"no file '{text}' and no bundled config of that name (bundled: {', '.join(bundled_configs())})")


def add_data_args(
    p: argparse.ArgumentParser, seq_default: str | None = None, seq: bool = True, seqs: str = "",
    many: bool = False,
) -> None:
    """The data options: ``--kitti-root``, ``--seq`` (unless ``seq`` is false), ``--seqs`` (when
    ``seqs`` is given: the end of its help text), ``--frames``, ``--config``, ``--set``. ``--seq``
    and ``--seqs`` exclude each other; ``many``: ``--seq`` (alias ``-s``/``--sequence``, as
    KISS-ICP's) takes one or more sequences. The scripts in ``scripts/`` take the same options."""
    g = p.add_argument_group("data")
    g.add_argument("--kitti-root", metavar="PATH", help="KITTI odometry root (sequences/, poses/)")
    which = g.add_mutually_exclusive_group() if seq and seqs else g
    if seq:
        which.add_argument(
            "--seq", *(("-s", "--sequence") if many else ()), default=seq_default, metavar="SS",
            nargs="+" if many else None,
            help="sequence: 00-21, or 'synthetic' for the simulated HDL-64E drive (default: the bundled sample)"
            + ("; several: one results folder each under --out, and --out/summary.json" if many else ""),
        )
    if seqs:
        which.add_argument(
            "--seqs", nargs="+", metavar="SS",
            help=f"several sequences (00-21, 'synthetic'; 'all': every one under the root){seqs}",
        )
    g.add_argument("--frames", metavar="A:B", help="scans by position, as a Python slice (e.g. 0:100); every sequence")
    g.add_argument("--config", type=config_argument, metavar="FILE|NAME", help=CONFIG_HELP)
    g.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override one config value, e.g. --set matching.seed=3 (repeatable)",
    )


def _add_input_args(p: argparse.ArgumentParser) -> None:
    """odom's PATH and the options of the non-KITTI inputs and outputs."""
    p.add_argument(
        "path", nargs="?", metavar="PATH",
        help="the data: a KITTI root or sequence folder, a ROS 1 .bag, a ROS 2 bag folder (metadata.yaml) "
        "or .db3/.mcap file, or a folder of .bin/.pcd/.ply/.npy scans (default: --kitti-root/--seq)",
    )
    g = p.add_argument_group("input and output")
    g.add_argument("--dataloader", choices=["kitti", "folder", "rosbag", "generic", "mcap"],
                   help="how to read PATH (default: guessed); KISS-ICP's names: generic = folder, mcap = rosbag")
    g.add_argument("--topic", metavar="TOPIC",
                   help="the bag's sensor_msgs/PointCloud2 topic (default: the only one)")
    g.add_argument("--sensor", metavar="NAME",
                   help="ring: auto (inferred from the first scans; the default for bags and folders), or a preset: "
                   "HDL-64E (the default for KITTI trees), HDL-32E, VLP-16, OS1-64, OS1-128; --set projection.* overrides it")
    g.add_argument("--map-voxel", type=_non_negative_float, default=0.2, metavar="M",
                   help="map.ply voxel edge in metres (default 0.2; 0: no map)")
    g.add_argument("--viz", nargs="?", const="spawn", metavar="FILE.rrd",
                   help="live viewer (Rerun, pip install 'caelo-graph[viz]'): scan, keypoints, matches, trajectory, "
                   "keyframes; with FILE.rrd, saved as a recording instead (no display needed)")
    g.add_argument("-v", "--visualize", dest="viz", action="store_const", const="spawn",
                   help="the live viewer, as --viz with no FILE (KISS-ICP's flag)")
    g = p.add_argument_group("KISS-ICP's scan selection (instead of --frames)")
    g.add_argument("-n", "--n-scans", type=_positive_int, metavar="N",
                   help="run N scans (from --jump on): --frames J:J+N")
    g.add_argument("-j", "--jump", type=_non_negative_int, metavar="J",
                   help="start at scan position J: --frames J:")


def _non_negative_float(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got '{text}'")
    return v


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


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
    _add_odom(sub)
    _add_dump_config(sub)
    _add_eval(sub)
    _add_match(sub)
    _add_compare(sub)
    _add_synth(sub)
    _add_train(sub)
    return ap


def _add_odom(sub: Any) -> None:
    p = sub.add_parser(
        "odom", help="run the odometry on a sequence and write poses, metrics and plots",
        description="Run CAE-LO odometry: detect, describe, match + RANSAC, keyframes by matching-pair "
        "transfer, EIP ICP between keyframes, then a back end. Writes poses.txt (KITTI format; camera frame "
        "when a KITTI calibration is known, else the sensor's), poses_f2f.txt, poses_tum.txt (TUM, the "
        "scans' stamps), map.ply (voxel map), keyframes.txt, config.yaml, metrics.json and trajectory.png "
        "into --out.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_data_args(p, many=True)
    _add_input_args(p)
    g = p.add_argument_group("several sequences")
    g.add_argument(
        "--ray", nargs="?", const="local", metavar="ADDRESS",
        help="run the sequences as Ray tasks: a local Ray sized to the machine, or join the cluster at "
        "ADDRESS ('auto', 'ray://host:10001'); needs pip install 'caelo-graph[ray]'",
    )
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_odom)


def _add_dump_config(sub: Any) -> None:
    p = sub.add_parser(
        "dump-config", help="print the resolved config (defaults, --config, --sensor, --set) as YAML",
        description="Print the config a run would use, validated: the defaults, then --config, then the "
        "--sensor preset (or the ring inferred from PATH), then each --set.",
    )
    p.add_argument("--config", type=config_argument, metavar="FILE|NAME", help=CONFIG_HELP)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    p.add_argument("--sensor", metavar="NAME", help="ring: auto (from PATH's first scans; the default for a bag or "
                   "a folder), or a preset: HDL-64E (default), HDL-32E, VLP-16, OS1-64, OS1-128")
    p.add_argument("path", nargs="?", metavar="PATH", help="the data odom would read: its ring is inferred and printed")
    p.add_argument("--dataloader", choices=["kitti", "folder", "rosbag"], help="how to read PATH (default: guessed)")
    p.add_argument("--topic", metavar="TOPIC", help="the bag's PointCloud2 topic (default: the only one)")
    p.set_defaults(func=cmd_dump_config)


def _add_eval(sub: Any) -> None:
    p = sub.add_parser(
        "eval", help="KITTI devkit drift, ATE, RTE/RRE of estimated poses against ground truth",
        description="Evaluate estimated poses against ground truth. GT and EST may be repeated in pairs "
        "(--pair GT EST) to pool the devkit metric over several sequences. Files are KITTI (12 numbers "
        "a line) or TUM (8 columns). Two TUM files are paired by stamp (within --max-diff, as evo "
        "does: EST may have fewer poses or other stamps); any other two line by line. Rotations off "
        "orthonormal by up to 1e-4 (files written with 6-7 digits) are re-orthonormalised with a warning.",
    )
    p.add_argument("gt", type=Path, help="ground-truth pose file")
    p.add_argument("est", type=Path, help="estimated pose file")
    p.add_argument("--pair", nargs=2, action="append", default=[], type=Path, metavar=("GT", "EST"), help="another sequence to pool")
    p.add_argument("--align", choices=["se3", "sim3", "none"], default="se3",
                   help="the ATE's alignment of EST onto GT: se3 (rigid, default; evo_ape -a), sim3 (with "
                   "scale; evo_ape -as) or none (as written; evo_ape without -a)")
    p.add_argument("--max-diff", type=_non_negative_float, default=0.01, metavar="S",
                   help="two TUM files: pair poses whose stamps differ by at most S seconds (default 0.01, "
                   "as evo's --t_max_diff); KITTI files pair line by line")
    p.add_argument("--plot", type=Path, metavar="FILE.png",
                   help="draw both trajectories (EST aligned) and the position error along them (first pair)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=cmd_eval)


def _add_match(sub: Any) -> None:
    p = sub.add_parser(
        "match", help="the paper's Table 3 protocol: frame pairs (i, i+k), k = 1..K, one or several sequences",
        description="Match frame pairs (i, i+k) for k = 1..K with descriptors + RANSAC and report RTE,\n"
        "RRE, success rate, inlier ratio and RANSAC iterations per gap and overall. With --seqs: per\n"
        "sequence and pooled (RTE/RRE: means over the successful pairs of all the sequences), the clean\n"
        "sequences apart from those with known ground-truth artifacts (00 frames 0-15, 08 frames 0-9).\n"
        "A sequence that fails is reported and the others complete (exit code 1).",
        epilog="examples:\n"
        "  caelo-graph match --kitti-root ~/kitti --seq 00 --max-gap 9 --json match.json\n"
        "  caelo-graph match --kitti-root ~/kitti --seqs 00 01 02 03 05 08 09 --max-gap 9 --repeatability\n"
        "  caelo-graph match --kitti-root ~/kitti --seqs all --weights authors   # from the repository root\n"
        "  caelo-graph match --kitti-root /data/kitti --seqs all --max-gap 9 --ray auto   # a Ray cluster",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_data_args(p, seqs=", each and pooled")
    p.add_argument("--max-gap", type=_positive_int, default=1, metavar="K", help="largest frame gap (default 1)")
    p.add_argument(
        "--weights", metavar="ours|authors|PATH2D,PATH3D",
        help="the CAE weights: ours (shipped), authors (the ported Keras weights in ./anchors_ported, "
        "from scripts/import_keras_weights.py, with their patch layout) or two files (default: the config's)",
    )
    p.add_argument("--repeatability", action="store_true",
                   help="also the keypoint repeatability (share of frame i's keypoints within 0.5 m of frame i+1's)")
    p.add_argument(
        "--ray", nargs="?", const="local", metavar="ADDRESS",
        help="with --seqs: each sequence one Ray task, a local Ray sized to the machine, or the cluster at "
        "ADDRESS ('auto', 'ray://host:10001'); the same figures; needs pip install 'caelo-graph[ray]'",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON (a new file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file (never an input)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_match)


def _add_compare(sub: Any) -> None:
    p = sub.add_parser(
        "compare", help="every back end and KISS-ICP on the same scans: ATE and drift, per sequence and pooled",
        description="For each sequence: the front end once, every back end on its output (f2f: the\n"
        "frame-to-frame chain; none: refined keyframes; backward: eq. 9-14; graph_batch, graph_isam2:\n"
        "the factor graph), and KISS-ICP (default config; pip install caelo-graph[peers]) on the same\n"
        "scans. Prints ATE, end-point drift and KITTI devkit drift per sequence and pooled: the clean\n"
        "KITTI sequences apart from those with known ground-truth artifacts (00 frames 0-15, 08 frames\n"
        "0-9). KITTI figures are in the camera frame, as the devkit's.",
        epilog="examples:\n"
        "  caelo-graph compare                                       # the bundled sample\n"
        "  caelo-graph compare --kitti-root ~/kitti --seqs 01 02 --json compare.json\n"
        "  caelo-graph compare --seqs synthetic --set synthetic.frames=500   # the long drive",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_data_args(p, seq=False, seqs="; default: all (the bundled sample without a root)")
    p.add_argument("--no-kiss", action="store_true", help="without KISS-ICP")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON (a new file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file (never an input)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_compare)


def _add_synth(sub: Any) -> None:
    p = sub.add_parser(
        "synth", help="write the simulated HDL-64E drive as a KITTI odometry tree (scans, calib, times, poses)",
        description="Simulate a drive (synthetic.route: open, loop or reverse; see caelo_graph.sim.synthetic) and\n"
        "write it in the KITTI odometry layout: ROOT/sequences/SS/velodyne/NNNNNN.bin (float32 x, y, z,\n"
        "reflectance; about 2 MB a scan), calib.txt (KITTI 00's P0-P3 and Tr), times.txt, a marker\n"
        "caelo-synthetic.json (the settings; it makes our reader skip KITTI's vertical correction), and\n"
        "ROOT/poses/SS.txt (ground truth in the camera frame, as KITTI's). Every tool (ours, KISS-ICP,\n"
        "KISS-SLAM) then reads the same scans. The sequence is staged and moved in when complete, so a\n"
        "failure or Ctrl-C writes nothing.",
        epilog="examples:\n"
        "  caelo-graph synth --out ~/synth --set synthetic.route=loop --frames 900   # -> sequences/91\n"
        "  caelo-graph synth --out ~/synth --set synthetic.route=reverse --set synthetic.seed=3 --name 95\n"
        "  caelo-graph odom --kitti-root ~/synth --seq 91",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, metavar="ROOT",
                   help="KITTI root to write into (made if missing; other sequences in it are left alone)")
    p.add_argument("--name", metavar="SS",
                   help="sequence name (default by route: open 90, loop 91, reverse 92, outside KITTI's 00-21)")
    p.add_argument("--frames", metavar="N", help="number of scans, 10 Hz (default: the config's synthetic.frames, 100)")
    p.add_argument("--config", type=config_argument, metavar="FILE|NAME",
                   help="YAML config (a file or a bundled name); only its synthetic section is used")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a synthetic.* value: route (open|loop|reverse), seed, frames, range_noise_m "
                   "(repeatable)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace sequences/SS and poses/SS.txt when synth wrote them earlier (never other data)")
    p.add_argument("--format", choices=("bin", "pcd"), default="bin",
                   help="scan files: bin (KITTI's float32 x y z reflectance) or pcd (x y z intensity t: each "
                   "point's time, for synthetic.sweep_s > 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)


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
                   help="YAML config, a file or a bundled name (projection, detection, description sections)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    p.add_argument("--epochs", type=_positive_int, default=10)
    p.add_argument("--batch-size", type=_positive_int, help="patches or crops per step (default: the net's)")
    p.add_argument("--lr", type=_positive_float, default=1e-3, help="Adam learning rate (> 0, default 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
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
    g.add_argument("--workers", type=_positive_int, metavar="N",
                   help="training workers (default 1: the single-process result); --batch-size is per worker")
    g.add_argument("--cpus-per-worker", type=_positive_int, metavar="C", help="CPUs (torch threads) per worker (default 1)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train)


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


def cmd_dump_config(args: argparse.Namespace) -> int:
    from caelo_graph.commands import dump_config

    return dump_config.run(args)


def cmd_odom(args: argparse.Namespace) -> int:
    from caelo_graph.commands import odom

    return odom.run(args, _Bar)


def cmd_match(args: argparse.Namespace) -> int:
    from caelo_graph.commands import match

    return match.run(args, _Bar)


def cmd_compare(args: argparse.Namespace) -> int:
    from caelo_graph.commands import compare

    return compare.run(args, _Bar)


def cmd_synth(args: argparse.Namespace) -> int:
    from caelo_graph.commands import synth

    return synth.run(args, _Bar)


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
