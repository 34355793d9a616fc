"""``caelo-graph eval``: KITTI devkit drift, ATE, RTE/RRE of pose files against ground truth.

Two TUM files are paired by stamp (:func:`caelo_graph.evaluation.read_pose_pair`, as evo does),
any other two line by line; ``--align`` picks the ATE's alignment; ``--plot FILE.png`` draws the
first pair: both trajectories, the estimate aligned, coloured by the position error, and the
error along the trajectory.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from caelo_graph.commands.common import format_metrics
from caelo_graph.commands.options import command_parser, non_negative_float
from caelo_graph.errors import OutputError


DESCRIPTION = """\
Evaluate estimated poses against ground truth. GT and EST may be repeated in pairs
(--pair GT EST) to pool the devkit metric over several sequences. Files are KITTI (12 numbers
a line) or TUM (8 columns). Two TUM files are paired by stamp (within --max-diff, as evo does:
EST may have fewer poses or other stamps); any other two line by line. Rotations off
orthonormal by up to 1e-4 (files written with 6-7 digits) are re-orthonormalised with a warning."""
EXAMPLES = """\
caelo-graph eval poses/00.txt results/latest/poses.txt --json
caelo-graph eval gt_tum.txt est_tum.txt --align sim3 --plot ate.png
caelo-graph eval poses/00.txt run00/poses.txt --pair poses/05.txt run05/poses.txt"""


def add_parser(sub: Any, name: str, summary: str) -> None:
    """``caelo-graph eval``'s options: the pose files, the alignment, the outputs."""
    p = command_parser(sub, name, summary, DESCRIPTION, EXAMPLES)
    p.add_argument("gt", type=Path, help="ground-truth pose file")
    p.add_argument("est", type=Path, help="estimated pose file")
    p.add_argument("--pair", nargs=2, action="append", default=[], type=Path, metavar=("GT", "EST"), help="another sequence to pool")
    p.add_argument("--align", choices=["se3", "sim3", "none"], default="se3",
                   help="the ATE's alignment of EST onto GT: se3 (rigid, default; evo_ape -a), sim3 (with "
                   "scale; evo_ape -as) or none (as written; evo_ape without -a)")
    p.add_argument("--max-diff", type=non_negative_float, default=0.01, metavar="S",
                   help="two TUM files: pair poses whose stamps differ by at most S seconds (default 0.01, "
                   "as evo's --t_max_diff); KITTI files pair line by line")
    p.add_argument("--plot", type=Path, metavar="FILE.png",
                   help="draw both trajectories (EST aligned) and the position error along them (first pair)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def run(args: argparse.Namespace, bar_cls: Any = None) -> int:
    """Evaluate and print (a table, or ``--json``); ``bar_cls``: unused, no progress to show."""
    from caelo_graph.evaluation import evaluate, read_pose_pair

    gts = [args.gt] + [p[0] for p in args.pair]
    ests = [args.est] + [p[1] for p in args.pair]
    plot = getattr(args, "plot", None)
    if plot is not None:
        check_plot_target(Path(plot), [*gts, *ests], getattr(args, "overwrite", False))
    align, max_diff = getattr(args, "align", "se3"), getattr(args, "max_diff", 0.01)
    pairs = [read_pose_pair(g, e, max_diff) for g, e in zip(gts, ests, strict=True)]
    d = evaluate([p.gt for p in pairs], [p.est for p in pairs], align).to_dict()
    d["paired"] = [{"gt": str(g), "est": str(e), "gt_poses": p.gt_poses, "est_poses": p.est_poses,
                    "paired": len(p.gt), "by": "stamp" if p.by_stamp else "line",
                    **({"max_diff_s": max_diff} if p.by_stamp else {})}
                   for g, e, p in zip(gts, ests, pairs, strict=True)]
    if plot is not None:
        plot_errors(Path(plot), pairs[0], align, f"{Path(ests[0]).name} vs {Path(gts[0]).name}")
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(format_metrics(d))
        for q in d["paired"]:
            if q["by"] == "stamp":
                print(f"  paired by stamp (within {max_diff:g} s): {q['paired']} of {q['gt_poses']} "
                      f"ground-truth and {q['est_poses']} estimated poses")
        if plot is not None:
            print(f"  plot: {plot}")
    return 0


def check_plot_target(path: Path, inputs: list[Path], overwrite: bool) -> None:
    """``--plot``: a new file in an existing folder, or an existing one with ``--overwrite``; never
    one of the pose files read."""
    target = path.expanduser().resolve()
    if any(target == Path(p).expanduser().resolve() for p in inputs):
        raise OutputError(f"--plot {path}: is one of the pose files read; give another file name")
    if not target.parent.is_dir():
        raise OutputError(f"--plot {path}: folder {target.parent} does not exist")
    if target.exists() and not overwrite:
        raise OutputError(f"--plot {path}: exists; pass --overwrite to replace it, or give a new name")
    if target.exists() and not target.is_file():
        raise OutputError(f"--plot {path}: exists and is not a file")


def plot_errors(path: Path, pair: Any, align: str, title: str) -> None:
    """Both trajectories in the plane of the ground truth's two largest extents, the estimate
    aligned (``align``) and coloured by its position error, and the error along the trajectory
    (by stamp, or by pose for files paired line by line). Written atomically."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from caelo_graph.evaluation import aligned_positions
    from caelo_graph.io.files import atomic_path

    est, scale = aligned_positions(pair.gt, pair.est, align)
    gt = pair.gt[:, :3, 3]
    err = np.linalg.norm(est - gt, axis=1)
    a, b = np.sort(np.argsort(np.ptp(gt, axis=0))[-2:])
    fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    ax.plot(gt[:, a], gt[:, b], "-", color="0.3", lw=1.5, label="ground truth")
    ax.plot(est[:, a], est[:, b], "-", color="tab:blue", lw=0.8, alpha=0.6)
    pts = ax.scatter(est[:, a], est[:, b], c=err, s=6, cmap="viridis", label=f"estimate ({align})", zorder=3)
    fig.colorbar(pts, ax=ax, label="position error (m)")
    ax.set_xlabel("xyz"[a] + " (m)")
    ax.set_ylabel("xyz"[b] + " (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(title + (f", scale {scale:.4g}" if align == "sim3" else ""))
    x = pair.stamps - pair.stamps[0] if pair.by_stamp else np.arange(len(err))
    ax_err.plot(x, err, "-", color="tab:red", lw=1)
    rmse = float(np.sqrt(np.mean(err * err)))
    ax_err.axhline(rmse, color="0.4", ls="--", lw=1, label=f"ATE (RMSE) {rmse:.3f} m")
    ax_err.set_xlabel("time since the first pose (s)" if pair.by_stamp else "pose")
    ax_err.set_ylabel("position error (m)")
    ax_err.legend(loc="best")
    ax_err.grid(alpha=0.3)
    fig.tight_layout()
    try:
        with atomic_path(path, suffix=path.suffix or ".png") as tmp:
            fig.savefig(tmp, dpi=110, format=(path.suffix.lstrip(".") or "png"))
    except (OSError, ValueError) as err_:
        raise OutputError(f"--plot {path}: cannot write ({getattr(err_, 'strerror', None) or err_})") from None
    finally:
        plt.close(fig)
