"""``caelo-graph match``: the paper's Table 3 protocol on one sequence (``--seq``) or several
(``--seqs``, pooled per gap; one after another, or one Ray task each with ``--ray``), printed and
optionally as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.commands.common import command_line, config_from_args, json_target, kitti_data
from caelo_graph.config import PipelineConfig
from caelo_graph.commands.options import add_data_args, add_ray_arg, command_parser, positive_int
from caelo_graph.errors import ConfigError, WeightsError
from caelo_graph.io.datasets import Sequence, open_sequence, parse_frames
from caelo_graph.io.kitti import resolve_root
from caelo_graph.runs.pairs import keypoint_repeatability, pool_summaries

# ``--weights authors``: the authors' Keras weights as scripts/import_keras_weights.py ports them
# (into anchors_ported/ of the working folder), with the patch layout their 3D CAE was trained on.
AUTHORS_DIR = Path("anchors_ported")
AUTHORS_SETTINGS = ("description.patch_layout=wrapped", "description.max_voxels=496")

DESCRIPTION = """\
Match frame pairs (i, i+k) for k = 1..K with descriptors + RANSAC and report RTE,
RRE, success rate, inlier ratio and RANSAC iterations per gap and overall. With --seqs: per
sequence and pooled (RTE/RRE: means over the successful pairs of all the sequences), the clean
sequences apart from those with known ground-truth artifacts (00 frames 0-15, 08 frames 0-9).
A sequence that fails is reported and the others complete (exit code 1)."""
EXAMPLES = """\
caelo-graph match --kitti-root ~/kitti --seq 00 --max-gap 9 --json match.json
caelo-graph match --kitti-root ~/kitti --seqs 00 01 02 03 05 08 09 --max-gap 9 --repeatability
caelo-graph match --kitti-root ~/kitti --seqs all --weights authors   # from the repository root
caelo-graph match --kitti-root /data/kitti --seqs all --max-gap 9 --ray auto   # a Ray cluster"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph match``'s options: the data, the gaps, the weights, Ray, the outputs."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    add_data_args(p, seqs=", each and pooled")
    p.add_argument("--max-gap", type=positive_int, default=1, metavar="K", help="largest frame gap (default 1)")
    p.add_argument(
        "--weights", metavar="ours|table2|authors|PATH2D,PATH3D",
        help="the CAE weights: ours (shipped: the distilled 3D encoder), table2 (shipped: the Table 2 3D "
        "encoder, the distilled one's teacher), authors (the ported Keras weights in ./anchors_ported, "
        "from scripts/import_keras_weights.py, with their patch layout) or two files (default: the config's)",
    )
    p.add_argument("--repeatability", action="store_true",
                   help="also the keypoint repeatability (share of frame i's keypoints within 0.5 m of frame i+1's)")
    add_ray_arg(p, "with --seqs: each sequence one Ray task, a local Ray sized to the machine, or the cluster at "
                "ADDRESS ('auto', 'ray://host:10001'); the same figures; needs pip install '.[ray]' in the checkout")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON (a new file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file (never an input)")
    p.add_argument("--no-progress", action="store_true")


def weights_overrides(spec: str | None) -> list[str]:
    """``--weights``: ``ours`` (the shipped defaults), ``table2`` (the shipped Table 2 3D encoder),
    ``authors`` (the ported Keras weights and their patch layout) or ``PATH2D,PATH3D``, as config
    overrides (``--set`` given after them still wins)."""
    if spec is None:
        return []
    if spec == "ours":
        return ["model.cae2d=cae2d.pt", "model.cae3d=cae3d_distilled.pt"]
    if spec == "table2":
        return ["model.cae2d=cae2d.pt", "model.cae3d=cae3d.pt"]
    if spec == "authors":
        return [f"model.cae2d={AUTHORS_DIR / 'cae2d_authors.pt'}",
                f"model.cae3d={AUTHORS_DIR / 'cae3d_authors.pt'}", *AUTHORS_SETTINGS]
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--weights: expected ours, table2, authors or PATH2D,PATH3D, got '{spec}'")
    return [f"model.cae2d={parts[0]}", f"model.cae3d={parts[1]}"]


def checked_weights(cfg: PipelineConfig, spec: str | None) -> dict[str, Any]:
    """The weights files the run loads (path, size, SHA-256), each checked to exist before any scan."""
    from caelo_graph.runs.outputs import resolved_weights

    resolved, record = resolved_weights(cfg)
    for net in ("cae2d", "cae3d"):
        path = Path(getattr(resolved.model, net))
        if not path.is_file():
            hint = ("; port them first: python scripts/import_keras_weights.py (writes anchors_ported/ "
                    "at the repository root; run match from there)") if spec == "authors" else ""
            raise WeightsError(f"{net} weights {path}: file not found{hint}")
    return {"spec": spec or "config", **record}


def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def gap_table(res: dict[str, Any]) -> str:
    """Per gap and overall: pairs, success %, RTE, RRE (geodesic), inlier %, iterations."""
    rows = [f"{'gap':>5} {'pairs':>6} {'success%':>9} {'RTE m':>8} {'RRE deg':>8} {'geo deg':>8} "
            f"{'inlier%':>8} {'iters':>7}"]
    for k, s in [*res["per_gap"].items(), ("all", res)]:
        rows.append(
            f"{k:>5} {s['pairs']:>6} {_fmt(s['success_pct'], '.1f'):>9} {_fmt(s['rte_mean_m'], '.3f'):>8} "
            f"{_fmt(s['rre_mean_deg'], '.3f'):>8} {_fmt(s['rre_geodesic_mean_deg'], '.3f'):>8} "
            f"{_fmt(s['inlier_ratio_pct'], '.1f'):>8} {_fmt(s['iterations_mean'], '.1f'):>7}"
        )
    return "\n".join(rows)


def _sequence_names(args: argparse.Namespace, cfg: PipelineConfig) -> list[str]:
    """``--seqs``: the names given, ``all`` expanded to every sequence under the KITTI root."""
    from caelo_graph.io.kitti import available_sequences, resolve_root

    names: list[str] = []
    for name in args.seqs:
        if name == "all":
            names += available_sequences(resolve_root(args.kitti_root, cfg.data.kitti_root))
        else:
            names.append(name)
    if not names:
        raise ConfigError("--seqs all: no sequences under the KITTI root")
    return list(dict.fromkeys(names))


def _match_one(seq: Sequence, cfg: PipelineConfig, max_gap: int, bar_cls: Any, progress: bool) -> dict[str, Any]:
    from caelo_graph.runs.pairs import match_pairs

    bar = bar_cls(len(seq), f"{seq.name} features", "frame", progress)
    try:
        return match_pairs(seq, cfg, max_gap, on_frame=lambda i: bar.update(1))
    finally:
        bar.close()


def run(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.io.files import write_text_atomic

    if getattr(args, "ray", None) and not getattr(args, "seqs", None):
        raise ConfigError("--ray runs the sequences of --seqs as Ray tasks: give --seqs SS ...")
    spec = getattr(args, "weights", None)
    cfg = config_from_args(args, before=weights_overrides(spec))
    names = list(getattr(args, "seqs", None) or [args.seq])  # 'all': the root's every sequence
    json_path = json_target(args, cfg, kitti_data(resolve_root(args.kitti_root, cfg.data.kitti_root), names))
    weights = checked_weights(cfg, spec)
    frames = parse_frames(args.frames)
    if getattr(args, "seqs", None):
        return _run_many(args, cfg, frames, weights, json_path, bar_cls)
    seq = open_sequence(args.seq, cfg, args.kitti_root, frames)
    res = _match_one(seq, cfg, args.max_gap, bar_cls, not args.no_progress)
    if getattr(args, "repeatability", False):
        res["repeatability_pct"] = _pct(keypoint_repeatability(seq, cfg))
    res["weights"] = weights
    print(f"sequence {seq.name}: {res['pairs']} pairs, gaps 1..{args.max_gap}")
    print(gap_table(res))
    if res["failed_pairs"]:
        print("failed pairs: " + ", ".join(f"({p['i']},{p['j']})" for p in res["failed_pairs"]))
    if "repeatability_pct" in res:
        print(f"keypoint repeatability {_fmt(res['repeatability_pct'], '.1f')} %")
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(res, indent=2) + "\n", replace=args.overwrite)
        print(f"wrote {json_path}")
    return 0


def _pct(share: float | None) -> float | None:
    return None if share is None else 100.0 * share


def _run_many(args: argparse.Namespace, cfg: PipelineConfig, frames: slice | None,
              weights: dict[str, Any], json_path: Path | None, bar_cls: Any) -> int:
    """``--seqs``: each sequence one task (one after another, or one Ray task each with ``--ray``),
    the same figures either way (the runs are deterministic); a sequence that fails is reported
    and the others complete. Exit code 1 when any failed."""
    from caelo_graph.runs import batch
    from caelo_graph.io.files import write_text_atomic
    from caelo_graph.runs.outputs import resolved_weights
    from caelo_graph.runs.pairs import MatchResult, MatchTask, match_sequence_task

    names = _sequence_names(args, cfg)
    ray_address = getattr(args, "ray", None)
    # A Ray worker runs in another folder: the root and the weights go to it as absolute paths.
    root = str(Path(resolve_root(args.kitti_root, cfg.data.kitti_root)).resolve())
    task_cfg = resolved_weights(cfg)[0]
    tasks = [MatchTask(name, task_cfg, root, frames, args.max_gap, args.repeatability) for name in names]
    progress = not args.no_progress

    def report(r: MatchResult) -> None:
        if not r.ok:
            print(f"caelo-graph match: sequence {r.seq} failed: {r.error}", file=sys.stderr, flush=True)
            return
        res = r.summary
        g1 = res["per_gap"]["1"]
        rep = (f", repeatability {_fmt(res['repeatability_pct'], '.1f')} %"
               if "repeatability_pct" in res else "")
        print(f"sequence {r.seq}: {res['pairs']} pairs, success {_fmt(res['success_pct'], '.1f')} %, "
              f"RTE {_fmt(res['rte_mean_m'], '.3f')} m, RRE {_fmt(res['rre_mean_deg'], '.3f')} deg, "
              f"inliers {_fmt(res['inlier_ratio_pct'], '.1f')} %, iterations {_fmt(res['iterations_mean'], '.1f')}, "
              f"gap-1 success {_fmt(g1['success_pct'], '.1f')} %{rep}", flush=True)

    if ray_address is None:
        results = []
        for t in tasks:
            bars: list[Any] = []
            try:
                r = match_sequence_task(
                    t, on_open=lambda seq: bars.append(bar_cls(len(seq), f"{seq.name} features", "frame", progress)),
                    on_frame=lambda i: bars[0].update(1))
            finally:
                for b in bars:
                    b.close()
            report(r)
            results.append(r)
    else:
        print(f"caelo-graph match: {len(tasks)} sequence(s), Ray ({ray_address})", file=sys.stderr)
        bar = bar_cls(len(tasks), "sequences", "seq", progress)

        def on_done(r: MatchResult) -> None:
            bar.update(1, last=f"{r.seq} {'ok' if r.ok else 'failed'}")
            report(r)

        try:
            results = batch.ray_map(match_sequence_task, tasks, ray_address,
                                    lambda t, err: MatchResult(t.seq, False, error=err), on_done=on_done)
        finally:
            bar.close()
    out = pooled_matches(results, args.max_gap, args.repeatability)
    out = {"command": command_line(), "weights": weights, "max_gap": args.max_gap, **out}
    labels = {"clean": "clean sequences", "gt_artifact": "sequences with ground-truth artifacts"}
    for group, pooled in out["pooled"].items():
        print(f"\npooled, {labels[group]} ({' '.join(pooled['sequences'])}): {pooled['note']}")
        print(gap_table(pooled))
    if args.repeatability:
        n = sum(r.get("repeatability_pct") is not None for r in out["sequences"].values())
        print(f"\nkeypoint repeatability, mean over the {n} sequences: "
              f"{_fmt(out['repeatability_mean_pct'], '.1f')} %")
    print("paper (Table 3, CAE+CAE, KITTI 00-10, gap 1): success 99.80 %, RTE 0.054 m, RRE 0.178 deg, "
          "inliers 65.7 %, 100.8 iterations")
    if out["failed"]:
        print(f"{len(out['failed'])} sequence(s) failed: "
              + ", ".join(f"{f['sequence']} ({f['error']})" for f in out["failed"]))
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(out, indent=2) + "\n", replace=args.overwrite)
        print(f"wrote {json_path}")
    return 1 if out["failed"] else 0


def pooled_matches(results: list[Any], max_gap: int, repeatability: bool = False) -> dict[str, Any]:
    """``sequences`` (each summary, with ``gt_artifact``), ``pooled`` (:func:`pool_summaries` of the
    clean sequences and, apart, of those with ground-truth artifacts), ``failed`` (sequence, error),
    and with ``repeatability`` its mean over the sequences; from :class:`caelo_graph.runs.pairs.MatchResult`
    in the order given."""
    per_seq: dict[str, dict[str, Any]] = {}
    for r in results:
        if r.ok:
            per_seq[r.seq] = {**r.summary, "gt_artifact": r.gt_artifact}
    out: dict[str, Any] = {"sequences": per_seq, "pooled": {}}
    for group, artifact in (("clean", False), ("gt_artifact", True)):
        sel = [res for res in per_seq.values() if res["gt_artifact"] is artifact]
        if sel:
            out["pooled"][group] = pool_summaries(sel, max_gap)
    if repeatability:
        reps = [r["repeatability_pct"] for r in per_seq.values() if r.get("repeatability_pct") is not None]
        out["repeatability_mean_pct"] = float(np.mean(reps)) if reps else None
    out["failed"] = [{"sequence": r.seq, "error": r.error} for r in results if not r.ok]
    return out
