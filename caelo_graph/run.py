"""The bodies of the ``odom``, ``match`` and ``train`` commands: load, run the library, write, report.

Kept apart from ``cli.py`` so that ``caelo-graph --help`` imports nothing heavy.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import shutil
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.config import PipelineConfig, dump_config, load_config
from caelo_graph.errors import CaeloError, ConfigError, DatasetError
from caelo_graph.io.datasets import SYNTHETIC, Sequence, open_sequence, parse_frames

log = logging.getLogger(__name__)


def _config(args: argparse.Namespace) -> PipelineConfig:
    return load_config(getattr(args, "config", None), getattr(args, "set", []))


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _to_output_frame(seq: Sequence, poses_lidar: np.ndarray) -> np.ndarray:
    """KITTI sequences are written in the camera frame (the benchmark's); synthetic in its LiDAR frame."""
    to_camera = getattr(seq, "to_camera", None)
    return to_camera(poses_lidar) if to_camera is not None else poses_lidar


def _gt_output_frame(seq: Sequence) -> np.ndarray | None:
    cam = getattr(seq, "gt_poses_camera", None)
    return cam if cam is not None else seq.gt_poses


def default_out_dir(seq_name: str, base: Path = Path("results")) -> Path:
    return base / f"{seq_name}_{datetime.now().strftime('%Y%m%d_%H%M%S')}"


def write_run_outputs(
    out: Path, seq: Sequence, cfg: PipelineConfig, result: Any, command: str = ""
) -> dict[str, Any]:
    """Write poses.txt, poses_f2f.txt, keyframes.txt, config.yaml, metrics.json, trajectory.png.

    Everything goes into a hidden partial folder first, which is renamed to ``out`` at the end,
    so a crash never leaves a half-written run folder.
    """
    from caelo_graph.evaluation import evaluate
    from caelo_graph.io.poses import write_kitti_poses
    from caelo_graph.viz import plot_trajectory

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    part = out.with_name(f".{out.name}.partial")
    if part.exists():
        shutil.rmtree(part)
    part.mkdir()
    est = _to_output_frame(seq, result.poses)
    est_f2f = _to_output_frame(seq, result.poses_f2f)
    write_kitti_poses(part / "poses.txt", est)
    write_kitti_poses(part / "poses_f2f.txt", est_f2f)
    _atomic_text(part / "keyframes.txt", "\n".join(str(k) for k in result.keyframes) + "\n")
    dump_config(cfg, part / "config.yaml")
    metrics: dict[str, Any] = {"sequence": seq.name, "frames": len(result.poses), "command": command}
    gt = _gt_output_frame(seq)
    if gt is not None:
        gt = gt[: len(est)]
        metrics.update(evaluate(gt, est).to_dict())
        metrics["f2f_trajectory"] = evaluate(gt, est_f2f).to_dict()
    else:
        metrics["note"] = "no ground truth for this sequence"
    metrics["frame_to_frame"] = result.f2f_stats()
    _atomic_text(part / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    # poses.txt starts at the identity (pure odometry); the plot starts it at the GT's first pose.
    anchor = gt[0] @ se3.inverse(est[0]) if gt is not None else np.eye(4)
    plot_trajectory(
        part / "trajectory.png", anchor @ est, gt, result.keyframes,
        title=f"seq {seq.name}: {result.backend} back end, {len(est)} frames",
        extra={"frame-to-frame": anchor @ est_f2f},
    )
    if out.exists():
        shutil.rmtree(out)
    part.rename(out)
    latest = out.parent / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(out.name)
    except OSError:
        pass
    return metrics


def run_odometry_command(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph.cli import format_metrics
    from caelo_graph.pipeline import Odometry

    cfg = _config(args)
    if args.backend:
        cfg = load_config(getattr(args, "config", None), [*args.set, f"backend.kind={args.backend}"])
    seq = open_sequence(args.seq, cfg, args.kitti_root, parse_frames(args.frames))
    out = Path(args.out) if args.out else default_out_dir(seq.name)
    odo = Odometry(cfg)
    print(f"caelo-graph odom: sequence {seq.name}, {len(seq)} scans, back end {cfg.backend.kind} -> {out}", file=sys.stderr)
    bar = bar_cls(len(seq), "odom", "frame", not args.no_progress)
    interrupted = False
    try:
        for _ in odo.register_frames(seq):
            bar.update(1, kf=len(odo.keyframes), failed=len(odo.failed))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    if not odo.poses:
        raise CaeloError("interrupted before the first frame: nothing written")
    result = odo.finish(interrupted=interrupted)
    metrics = write_run_outputs(out, seq, cfg, result, " ".join(shlex.quote(a) for a in sys.argv))
    if interrupted:
        print(f"interrupted: wrote the {len(result.poses)} frames so far to {out}", file=sys.stderr)
    stats = metrics["frame_to_frame"]
    print(f"sequence {seq.name}: {len(result.poses)} frames, {len(result.keyframes)} keyframes, "
          f"{len(result.failed_frames)} failed pairs, {result.frames_per_second:.2f} frames/s")
    if "ate_m" in metrics:
        print(format_metrics(metrics))
    if stats["flags"]:
        print(f"  marked frames: {stats['flags']}")
    print(f"outputs: {out}")
    return 130 if interrupted else 0


# ---------------------------------------------------------------------------------------------
def match_pairs(
    seq: Sequence, cfg: PipelineConfig, max_gap: int = 1, on_frame: Any = None
) -> dict[str, Any]:
    """The paper's Table 3 protocol on frame pairs (i, i+k), k = 1..K: RTE, RRE, success, inliers."""
    from caelo_graph.description import Describer
    from caelo_graph.detection import Detector, default_model
    from caelo_graph.evaluation import pair_errors
    from caelo_graph.matching import match_frames
    from caelo_graph.models.loading import load_cae2d, load_cae3d

    if seq.gt_poses is None:
        raise DatasetError(f"sequence {seq.name} has no ground truth: match needs it")
    if max_gap < 1:
        raise ConfigError(f"--max-gap must be >= 1, got {max_gap}")
    dev = cfg.model.device
    m2 = default_model(dev) if cfg.model.cae2d == "cae2d.pt" else load_cae2d(cfg.model.cae2d, dev)
    m3 = None if cfg.model.cae3d == "cae3d.pt" else load_cae3d(cfg.model.cae3d, dev)
    det = Detector(m2, cfg.detection, cfg.projection, device=dev, batch_size=1)
    des = Describer(m3, cfg.description, dev, cfg.description.patch_layout, cfg.description.max_voxels or None)
    feats = []
    for i in range(len(seq)):
        scan = seq[i]
        kp, _ = det.detect(scan)
        feats.append((kp, des.describe(scan, kp)))
        if on_frame:
            on_frame(i)
    gt = seq.gt_poses
    rng = np.random.default_rng(cfg.matching.seed)
    rows = []
    for k in range(1, max_gap + 1):
        for i in range(len(seq) - k):
            j = i + k
            t0 = time.perf_counter()
            e = match_frames(i, j, feats[i][0], feats[i][1], feats[j][0], feats[j][1], cfg.matching, rng)
            ms = (time.perf_counter() - t0) * 1e3
            rte, rre, geo = pair_errors(se3.relative(gt[i], gt[j])[None], e.T_i_j[None])
            rows.append(dict(i=i, j=j, gap=k, rte=float(rte[0]), rre=float(rre[0]), geo=float(geo[0]),
                             inlier_ratio=e.inlier_ratio, iterations=e.iterations, ransac_ok=e.success, ms=ms))
    return summarize_pairs(rows, seq.name, max_gap)


def summarize_pairs(rows: list[dict[str, Any]], name: str, max_gap: int) -> dict[str, Any]:
    from caelo_graph.evaluation import RRE_SUCCESS_DEG, RTE_SUCCESS_M

    def summary(sel: list[dict[str, Any]]) -> dict[str, Any]:
        ok = [r for r in sel if r["ransac_ok"] and r["rte"] < RTE_SUCCESS_M and r["rre"] < RRE_SUCCESS_DEG]
        mean = lambda key, s: float(np.mean([r[key] for r in s])) if s else None  # noqa: E731
        return {
            "pairs": len(sel),
            "success_pct": 100.0 * len(ok) / len(sel) if sel else None,
            "rte_mean_m": mean("rte", ok),
            "rre_mean_deg": mean("rre", ok),
            "rre_geodesic_mean_deg": mean("geo", ok),
            "inlier_ratio_pct": 100.0 * mean("inlier_ratio", sel) if sel else None,
            "iterations_mean": mean("iterations", sel),
            "ransac_ms_mean": mean("ms", sel),
        }

    out = {"sequence": name, "max_gap": max_gap, **summary(rows)}
    out["per_gap"] = {str(k): summary([r for r in rows if r["gap"] == k]) for k in range(1, max_gap + 1)}
    out["failed_pairs"] = [
        {"i": r["i"], "j": r["j"], "rte_m": r["rte"], "rre_deg": r["rre"]}
        for r in rows if not (r["ransac_ok"] and r["rte"] < RTE_SUCCESS_M and r["rre"] < RRE_SUCCESS_DEG)
    ]
    out["note"] = "RTE/RRE are means over successful pairs (RTE < 0.5 m, RRE < 1 deg), as in the paper's Table 3"
    return out


def run_match_command(args: argparse.Namespace, bar_cls: Any) -> int:
    cfg = _config(args)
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
    if args.json:
        _atomic_text(Path(args.json), json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


# ---------------------------------------------------------------------------------------------
class _ConcatScans:
    """Several sequences seen as one list of scans (for training)."""

    def __init__(self, seqs: list[Sequence]) -> None:
        self.seqs = seqs
        self.index = [(s, i) for s in seqs for i in range(len(s))]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int):
        s, i = self.index[k]
        return s[i]

    def __iter__(self):
        for k in range(len(self)):
            yield self[k]


def training_scans(root: str | None, seqs: list[str] | None, cfg: PipelineConfig) -> tuple[_ConcatScans, str]:
    from caelo_graph.io.kitti import available_sequences, resolve_root

    r = resolve_root(root, cfg.data.kitti_root)
    if not r.is_dir():
        raise DatasetError(f"{r}: KITTI root not found")
    names = seqs or available_sequences(r)
    if not names:
        raise DatasetError(f"{r}: no sequences to train on (the training set has no scans)")
    opened = [open_sequence(n, cfg, r) if n != SYNTHETIC else open_sequence(n, cfg) for n in names]
    scans = _ConcatScans(opened)
    if len(scans) == 0:
        raise DatasetError(f"{r}: the training set has no scans")
    return scans, f"{r} sequences {','.join(names)} ({len(scans)} scans)"


class _TrainBar:
    def __init__(self, bar_cls: Any, enabled: bool) -> None:
        self.bar_cls, self.enabled, self.bar = bar_cls, enabled, None

    def on_step(self, step: int, total: int, loss: float) -> None:
        if self.bar is None:
            self.bar = self.bar_cls(total, "train", "step", self.enabled)
            self.bar.bar.n = step - 1
        self.bar.update(1, loss=f"{loss:.4g}")

    def on_epoch(self, epoch: int, loss: float) -> None:
        log.info("epoch %d: mean loss %.5g", epoch, loss)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_train_command(args: argparse.Namespace, bar_cls: Any) -> int:
    from caelo_graph import training
    from caelo_graph.models.loading import load_cae2d

    cfg = load_config(None, [])
    scans, data = training_scans(args.kitti_root, args.seqs, cfg)
    out = args.out or Path("runs") / args.net
    hooks = _TrainBar(bar_cls, not args.no_progress)
    command = "caelo-graph " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    kw: dict[str, Any] = dict(epochs=args.epochs, lr=args.lr, seed=args.seed, device=args.device,
                              resume=args.resume, hooks=hooks, data=data, command=command)
    if args.batch_size:
        kw["batch_size"] = args.batch_size
    try:
        if args.net == "cae2d":
            res = training.train_cae2d(scans, Path(out), projection=cfg.projection, **kw)
        else:
            res = training.train_cae3d(scans, load_cae2d(args.cae2d, args.device), Path(out),
                                       detection=cfg.detection, description=cfg.description,
                                       projection=cfg.projection, **kw)
    finally:
        hooks.close()
    print(f"{args.net}: {res.epochs} epochs, {res.steps} steps, {res.samples} samples, final loss {res.final_loss:.5g}")
    print(f"weights: {res.weights}\ncheckpoint: {res.checkpoint}\nloss curve: {res.curve}")
    return 0
