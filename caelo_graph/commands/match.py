"""``caelo-graph match``: the paper's Table 3 protocol on a sequence, printed and optionally as JSON."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from caelo_graph.commands.common import config_from_args
from caelo_graph.errors import OutputError
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.io.files import write_text_atomic


def check_output_file(path: Path, option: str) -> Path:
    """A file the command will write: not a folder, in a folder that exists and is writable."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise OutputError(f"{option} {path}: is a folder; give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"{option} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise OutputError(f"{option} {path}: not writable")
    return path


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.pairs import match_pairs

    cfg = config_from_args(args)
    json_path = check_output_file(args.json, "--json") if args.json else None
    seq = open_sequence(args.seq, cfg, args.kitti_root, parse_frames(args.frames))
    bar = bar_cls(len(seq), "features", "frame", not args.no_progress)
    try:
        res = match_pairs(seq, cfg, args.max_gap, on_frame=lambda i: bar.update(1))
    finally:
        bar.close()
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    print(f"sequence {seq.name}: {res['pairs']} pairs, gaps 1..{args.max_gap}")
    print(f"{'gap':>5} {'pairs':>6} {'success%':>9} {'RTE m':>8} {'RRE deg':>8} {'inlier%':>8} {'iters':>7}")
    for k, s in [*res["per_gap"].items(), ("all", res)]:
        print(f"{k:>5} {s['pairs']:>6} {fmt(s['success_pct'], '.1f'):>9} {fmt(s['rte_mean_m'], '.3f'):>8} "
              f"{fmt(s['rre_mean_deg'], '.3f'):>8} {fmt(s['inlier_ratio_pct'], '.1f'):>8} {fmt(s['iterations_mean'], '.1f'):>7}")
    if res["failed_pairs"]:
        print("failed pairs: " + ", ".join(f"({p['i']},{p['j']})" for p in res["failed_pairs"]))
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(res, indent=2) + "\n")
        print(f"wrote {json_path}")
    return 0
