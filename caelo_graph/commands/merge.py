"""``caelo-graph merge``: two saved sessions in one graph, written as one session.

The second session's keyframes are relocalised in the first and placed in its frame by one
graph (:func:`caelo_graph.loops.prior_map.merge_sessions`: the first held fixed, the second's
keyframe chain, the inter-session loops under DCS); the output holds both databases (the
second's frame indices moved past the first's), loadable by ``odom --prior-map``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from caelo_graph.commands.options import add_config_args, command_parser

DESCRIPTION = """\
Join two sessions saved with odom --save-map: the second's keyframes are searched in the
first's database (every yaw; verified by RANSAC and EIP ICP as loops are), then one GTSAM graph
holds the first session fixed, the second's keyframe chain and the inter-session loops (DCS).
Writes one session into --out (session.json, database.npz: every keyframe in the first
session's frame). Both sessions must be made with this run's weights and sensor geometry."""
EXAMPLES = """\
caelo-graph merge monday/ tuesday/ --out week/
caelo-graph odom --seq synthetic --prior-map week/"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph merge``'s options: the two sessions, the output folder, the config."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    p.add_argument("first", type=Path, metavar="DIR_A", help="the session whose frame the output keeps")
    p.add_argument("second", type=Path, metavar="DIR_B", help="the session placed in it")
    p.add_argument("--out", type=Path, required=True, metavar="DIR_C",
                   help="the merged session: a new or empty folder, or an earlier session with --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the earlier session in --out")
    p.add_argument("--json", action="store_true", help="print the merge's summary as one JSON object")
    add_config_args(p)


def run(args: argparse.Namespace, bar_cls: Any = None) -> int:
    """Load both sessions (refused in one line when made otherwise), merge, save; print a summary."""
    from caelo_graph.commands.common import config_from_args
    from caelo_graph.loops.prior_map import merge_sessions
    from caelo_graph.loops.session import load_session, save_session, session_meta
    from caelo_graph.runs.outputs import resolved_weights

    cfg = config_from_args(args, [])
    _, weights = resolved_weights(cfg)
    now = session_meta(cfg, {n: r.get("sha256") for n, r in weights.items()})
    a = load_session(args.first, now, flag="merge")
    b = load_session(args.second, now, flag="merge")
    entries, summary = merge_sessions(a, b, cfg)
    meta = {**now, "merged_from": [str(Path(args.first).expanduser().resolve()),
                                   str(Path(args.second).expanduser().resolve())],
            "merge": summary}
    out = save_session(args.out, entries, meta, overwrite=args.overwrite, data=[args.first, args.second])
    if getattr(args, "json", False):
        print(json.dumps({"out": str(out), "keyframes": len(entries), **summary}))
    else:
        print(f"merge: {len(a.entries)} + {len(b.entries)} keyframes, {summary['inter_session_loops']} "
              f"inter-session loops ({summary['loops_switched_off']} switched off) -> {out}", file=sys.stderr)
    return 0
