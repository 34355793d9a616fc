"""``caelo-graph eval``: KITTI devkit drift, ATE, RTE/RRE of pose files against ground truth."""

from __future__ import annotations

import argparse
import json

from caelo_graph.commands.common import format_metrics


def run(args: argparse.Namespace) -> int:
    from caelo_graph.evaluation import evaluate_files

    gts = [args.gt] + [p[0] for p in args.pair]
    ests = [args.est] + [p[1] for p in args.pair]
    d = evaluate_files(gts, ests).to_dict()
    print(json.dumps(d, indent=2) if args.json else format_metrics(d))
    return 0
