"""``caelo-graph dump-config``: the resolved config (defaults, ``--config``, ``--sensor``, ``--set``) as YAML.

The shipped ``caelo_graph/configs/default.yaml`` is :func:`default_yaml`: a header line, then what
``caelo-graph dump-config`` prints with no options. Regenerate it with
``python -m caelo_graph.commands.dump_config > caelo_graph/configs/default.yaml``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from caelo_graph.commands.common import config_from_args
from caelo_graph.commands.options import add_config_args, add_source_args, command_parser, resolve_dataloader

DEFAULT_YAML_HEADER = (
    "# caelo-graph defaults: what `caelo-graph dump-config` prints; do not edit (a test checks it).\n"
    "# Regenerate: python -m caelo_graph.commands.dump_config > caelo_graph/configs/default.yaml\n"
)


DESCRIPTION = """\
Print the config a run would use, validated: the defaults, then --config, then
the --sensor preset (or the ring inferred from PATH), then each --set."""
EXAMPLES = """\
caelo-graph dump-config --config fast --set matching.seed=3
caelo-graph dump-config drive.bag --sensor auto   # the ring inferred from the bag's first scans"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph dump-config``'s options: the config's and odom's input options."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    add_config_args(p)
    add_source_args(p, "the data odom would read: its ring is inferred and printed", "input")


def resolved_yaml(args: argparse.Namespace) -> str:
    """The YAML text of the config ``odom`` would run with these options (validated); with a PATH
    whose ring is inferred (:func:`caelo_graph.sensors.infer_ring`), what was inferred first, as
    YAML comments."""
    from caelo_graph.config import config_yaml

    head = ""
    if getattr(args, "path", None):
        from caelo_graph.io.datasets import open_path
        from caelo_graph.sensors import infer_ring

        seq = open_path(args.path, config_from_args(args), getattr(args, "dataloader", None),
                        topic=getattr(args, "topic", None))
        ring = infer_ring(seq, args)
        if ring is not None:
            head = f"# ring inferred from {args.path}:\n" + "".join(f"#   {k}: {v}\n" for k, v in ring.items())
    return head + config_yaml(config_from_args(args))


def default_yaml() -> str:
    """The text of ``configs/default.yaml``: the header, then ``dump-config`` with no options."""
    return DEFAULT_YAML_HEADER + resolved_yaml(argparse.Namespace(config=None, set=[], sensor=None))


def run(args: argparse.Namespace, bar_cls: Any = None) -> int:
    """Print :func:`resolved_yaml` (``bar_cls``: unused, no progress to show)."""
    resolve_dataloader(args)
    sys.stdout.write(resolved_yaml(args))
    return 0


if __name__ == "__main__":
    sys.stdout.write(default_yaml())
