"""The options several commands share, each defined once: the config (``--config``, ``--set``), the
KITTI data (``--kitti-root``, ``--seq``/``--seqs``, ``--frames``), a PATH and how to read it
(``--dataloader``, ``--topic``, ``--sensor``), and the argument types. Light to import: the command
modules' parsers are built from these for ``--help``."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

#: The configs that ship inside the package; ``--config NAME`` finds ``NAME.yaml`` here.
CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
CONFIG_HELP = "YAML config overriding the defaults: a file, or a bundled one by name (default, fast)"
#: ``--dataloader``: ours, then KISS-ICP's names for the same readers (see :data:`DATALOADER_ALIASES`).
DATALOADER_CHOICES = ("kitti", "folder", "rosbag", "generic", "mcap")
#: KISS-ICP's ``--dataloader`` names and the dataloaders that read the same inputs here.
DATALOADER_ALIASES = {"generic": "folder", "mcap": "rosbag"}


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


def command_parser(sub: Any, name: str, summary: str, description: str, examples: str) -> Any:
    """The parser of command ``name`` under ``sub``: ``summary`` its one-line help, ``description``
    printed with its own line breaks, and ``examples`` (command lines, one a line, each with an
    optional ``# comment``) listed after the options under 'examples:'."""
    return sub.add_parser(
        name, help=summary, description=description,
        epilog="examples:\n" + "\n".join(f"  {line}" for line in examples.splitlines()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def add_config_args(p: Any, config_help: str = CONFIG_HELP, set_help: str = "override one config value") -> None:
    """``--config FILE|NAME`` (:func:`config_argument`) and ``--set KEY=VALUE`` (repeatable), on a
    parser or an argument group; read by :func:`caelo_graph.commands.common.config_from_args`."""
    p.add_argument("--config", type=config_argument, metavar="FILE|NAME", help=config_help)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)


def add_ray_arg(p: Any, help: str) -> None:
    """``--ray [ADDRESS]``: a local Ray sized to the machine (no ADDRESS: ``local``), or the cluster at
    ADDRESS; None without the flag."""
    p.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS", help=help)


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
    add_config_args(g, set_help="override one config value, e.g. --set matching.seed=3 (repeatable)")


def add_source_args(p: argparse.ArgumentParser, path_help: str, title: str) -> Any:
    """PATH (optional) and how to read it: ``--dataloader`` (:data:`DATALOADER_CHOICES`),
    ``--topic``, ``--sensor``; the three in a group called ``title``, returned for the command's
    own options."""
    p.add_argument("path", nargs="?", metavar="PATH", help=path_help)
    g = p.add_argument_group(title)
    g.add_argument("--dataloader", choices=DATALOADER_CHOICES,
                   help="how to read PATH (default: guessed); KISS-ICP's names: generic = folder, mcap = rosbag")
    g.add_argument("--topic", metavar="TOPIC",
                   help="the bag's sensor_msgs/PointCloud2 topic (default: the only one)")
    g.add_argument("--sensor", metavar="NAME",
                   help="ring: auto (inferred from the first scans; the default for bags and folders), or a preset: "
                   "HDL-64E (the default for KITTI trees), HDL-32E, VLP-16, OS1-64, OS1-128; --set projection.* overrides it")
    return g


def resolve_dataloader(args: argparse.Namespace) -> None:
    """``--dataloader generic``/``mcap`` (KISS-ICP's names) -> ``folder``/``rosbag``, in place."""
    dl = getattr(args, "dataloader", None)
    if dl in DATALOADER_ALIASES:
        args.dataloader = DATALOADER_ALIASES[dl]


def _number(text: str, kind: type) -> Any:
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'a number' if kind is float else 'a whole number'}, got '{text}'") from None


def non_negative_float(text: str) -> float:
    v = _number(text, float)
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got '{text}'")
    return v


def positive_float(text: str) -> float:
    v = _number(text, float)
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got '{text}'")
    return v


def non_negative_int(text: str) -> int:
    v = _number(text, int)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def positive_int(text: str) -> int:
    v = _number(text, int)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v
