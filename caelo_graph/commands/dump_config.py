"""``caelo-graph dump-config``: the resolved config (defaults, ``--config``, ``--sensor``, ``--set``) as YAML."""

from __future__ import annotations

import argparse
import sys

import yaml

from caelo_graph.config import config_to_dict


def resolved_yaml(args: argparse.Namespace) -> str:
    """The YAML text of the config ``odom`` would run with these options (validated)."""
    from caelo_graph.commands.odom import odom_config

    return yaml.safe_dump(config_to_dict(odom_config(args)), sort_keys=False)


def run(args: argparse.Namespace) -> int:
    sys.stdout.write(resolved_yaml(args))
    return 0
