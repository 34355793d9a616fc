#!/usr/bin/env python
"""Sensors benchmark: caelo-graph and KISS-ICP on rings of 64, 32 and 16 beams and a real XT32.

    python scripts/bench_sensors.py                      # KITTI 00 frames 0:40 at 64/32/16 beams + hilti
    python scripts/bench_sensors.py --beams 16 --hilti '' --set detection.border=2
    python scripts/bench_sensors.py --json /tmp/sensors.json

Datasets (developer data under ``../shared/data``, never shipped):

- **KITTI 00, beam-decimated**: the developer snippets are unpacked (``unpack_kitti.py``) into
  ``--work``; a KITTI scan is stored laser by laser, one turn of azimuth each, so each point's laser
  id is the number of whole turns of the unwrapped azimuth (:func:`kitti_laser_ids`); keeping the ids
  ``id % (64 / beams) == 0`` gives a 32- or 16-beam ring over the same field of view. Each ring is
  written as its own KITTI tree (same ``calib.txt``, ``times.txt``, ``poses/00.txt``).
- **hilti2023_xt32**: 30 real indoor scans of a handheld Hesai XT32 with reference poses
  (``poses/N.txt``, 4x4, taken as the sensor's poses).

caelo-graph runs as a user runs it, ``caelo-graph odom`` in a subprocess with its default config
(64 beams: the KITTI tree's HDL-64E ring; 32/16 beams: ``--sensor auto``; the folder: auto by
default), plus any ``--set``. KISS-ICP runs in this process on the same scans
(:func:`caelo_graph.runs.baselines.kiss_icp_odometry`, its default config; KITTI scans with the same
0.22 deg vertical correction as ours). ATE for both: position RMSE after the same rigid (SE(3),
Umeyama) alignment of the estimate to the reference, in the LiDAR frame (:func:`evaluation.ate`).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.evaluation import ate
from caelo_graph.io.datasets import open_path
from caelo_graph.io.kitti import KittiSequence, camera_to_lidar_poses, read_velodyne
from caelo_graph.io.poses import read_kitti_poses
from caelo_graph.io.ring_geometry import kitti_laser_ids
from caelo_graph.runs.baselines import kiss_icp_odometry

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data"

KITTI_LASERS = 64
TREE_FILES = ("calib.txt", "times.txt", "frames.txt")


def unpacked_kitti(work: Path) -> Path:
    """The developer KITTI tree under ``work/kitti64`` (unpacked once)."""
    root = work / "kitti64"
    if not (root / "sequences" / "00" / "velodyne").is_dir():
        subprocess.run([sys.executable, str(SHARED / "unpack_kitti.py"), str(root)], check=True)
    return root


def decimated_tree(full: Path, work: Path, seq: str, beams: int) -> Path:
    """A KITTI tree of ``seq`` keeping every ``64 / beams``-th laser of each scan (see the docstring)."""
    if beams == KITTI_LASERS:
        return full
    if KITTI_LASERS % beams:
        raise SystemExit(f"--beams: {beams} does not divide {KITTI_LASERS}")
    every = KITTI_LASERS // beams
    root = work / f"kitti{beams}"
    src, dst = full / "sequences" / seq, root / "sequences" / seq
    (dst / "velodyne").mkdir(parents=True, exist_ok=True)
    (root / "poses").mkdir(parents=True, exist_ok=True)
    for name in TREE_FILES:
        if (src / name).is_file():
            shutil.copyfile(src / name, dst / name)
    shutil.copyfile(full / "poses" / f"{seq}.txt", root / "poses" / f"{seq}.txt")
    for path in sorted((src / "velodyne").glob("*.bin")):
        xyzr = read_velodyne(path)
        keep = kitti_laser_ids(xyzr[:, :3]) % every == 0
        np.ascontiguousarray(xyzr[keep], dtype=np.float32).tofile(dst / "velodyne" / path.name)
    return root


def run_ours(data: list[str], out: Path, sets: list[str]) -> tuple[np.ndarray, dict[str, Any], float]:
    """``caelo-graph odom DATA --out OUT`` (a new folder); its poses.txt, metrics.json, wall seconds."""
    if out.exists():
        shutil.rmtree(out)
    cmd = [str(ROOT / ".venv" / "bin" / "caelo-graph"), "odom", *data, "--out", str(out), "--no-progress"]
    for item in sets:
        cmd += ["--set", item]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{shlex.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    return read_kitti_poses(out / "poses.txt"), metrics, wall


def hilti_reference(folder: Path) -> np.ndarray:
    """The reference poses ``poses/N.txt`` (4x4 each), relative to the first."""
    files = sorted((folder / "poses").glob("*.txt"), key=lambda p: int(p.stem))
    poses = np.stack([np.loadtxt(p).reshape(4, 4) for p in files])
    return np.linalg.inv(poses[0]) @ poses


def bench_row(name: str, data: list[str], seq: Any, gt: np.ndarray | None, ours_to_lidar: Any,
              out: Path, sets: list[str], clean_from: int = 0) -> dict[str, Any]:
    """One dataset: both methods, their ATE against ``gt`` (LiDAR frame) and how they ran; with
    ``clean_from`` also the ATE of frames ``clean_from:`` alone (each re-aligned)."""
    ours, metrics, wall = run_ours(data, out, sets)
    ours = ours_to_lidar(ours)
    t0 = time.perf_counter()
    kiss = kiss_icp_odometry(seq)
    kiss_wall = time.perf_counter() - t0
    ring = metrics.get("ring_geometry") or {}
    kp = metrics.get("keypoints_per_frame") or {}
    row = {
        "data": name, "frames": len(ours), "beams": ring.get("beams", "preset"),
        "keypoints_median": kp.get("median"), "ours_s": round(wall, 1), "kiss_s": round(kiss_wall, 1),
        "ours_failed": len(metrics.get("frame_to_frame", {}).get("failed_frames", []) or []),
        "ours_ate_m": None, "kiss_ate_m": None, "ours_ate_clean_m": None, "kiss_ate_clean_m": None,
    }
    if gt is not None:
        row["ours_ate_m"] = ate(gt[: len(ours)], ours)
        row["kiss_ate_m"] = ate(gt[: len(kiss.poses)], kiss.poses)
    if gt is not None and clean_from and len(ours) > clean_from + 2:
        row["ours_ate_clean_m"] = ate(gt[clean_from: len(ours)], ours[clean_from:])
        row["kiss_ate_clean_m"] = ate(gt[clean_from: len(kiss.poses)], kiss.poses[clean_from:])
    return row


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the rows."""
    def m(v: Any) -> str:
        return "-" if v is None else f"{v:.3f}"

    lines = ["| data | frames | beams (inferred) | keypoints / frame (median) | caelo-graph ATE (m) | "
             "KISS-ICP ATE (m) | ours / KISS | ATE from frame 16, ours / KISS (m) | caelo-graph s | KISS-ICP s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = "-" if not r["kiss_ate_m"] else f"{r['ours_ate_m'] / r['kiss_ate_m']:.2f}"
        clean = "-" if r["ours_ate_clean_m"] is None else f"{m(r['ours_ate_clean_m'])} / {m(r['kiss_ate_clean_m'])}"
        lines.append(f"| {r['data']} | {r['frames']} | {r['beams']} | {r['keypoints_median']} | {m(r['ours_ate_m'])} | "
                     f"{m(r['kiss_ate_m'])} | {ratio} | {clean} | {r['ours_s']} | {r['kiss_s']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/caelo_bench_sensors"),
                    help="scratch folder for the unpacked and decimated trees and the runs")
    ap.add_argument("--seq", default="00")
    ap.add_argument("--frames", default="0:40")
    ap.add_argument("--beams", type=int, nargs="*", default=[64, 32, 16])
    ap.add_argument("--hilti", default=str(SHARED / "real_sensors" / "hilti2023_xt32"),
                    help="the hilti2023_xt32 folder ('' to skip)")
    ap.add_argument("--set", action="append", default=[], help="a --set item for caelo-graph odom (repeatable)")
    ap.add_argument("--clean-from", type=int, default=16,
                    help="KITTI rows: also the ATE from this frame on (00's GT is 0.86 m/frame flat before 16)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    if args.beams:
        full = unpacked_kitti(args.work)
        start, stop = (int(x) for x in args.frames.split(":"))
        for beams in args.beams:
            root = decimated_tree(full, args.work, args.seq, beams)
            seq = KittiSequence(root, args.seq, frames=slice(start, stop))
            sensor = [] if beams == KITTI_LASERS else ["--sensor", "auto"]
            data = ["--kitti-root", str(root), "--seq", args.seq, "--frames", args.frames, *sensor]
            rows.append(bench_row(f"KITTI {args.seq} {args.frames}, {beams} lasers", data, seq, seq.gt_poses,
                                  lambda p, tr=seq.Tr: camera_to_lidar_poses(p, tr),
                                  args.work / f"ours{beams}", args.set, args.clean_from))
            print(table(rows[-1:]), flush=True)
    if args.hilti:
        folder = Path(args.hilti)
        clouds = str(folder / "clouds")
        seq = open_path(clouds, _default_config())
        rows.append(bench_row("hilti2023_xt32 (XT32, indoor)", [clouds], seq, hilti_reference(folder),
                              lambda p: p, args.work / "ours_hilti", args.set))
    print(f"\n{shlex.join(['python', 'scripts/bench_sensors.py', *(argv if argv is not None else sys.argv[1:])])}")
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def _default_config() -> Any:
    from caelo_graph.config import PipelineConfig

    return PipelineConfig()


if __name__ == "__main__":
    raise SystemExit(main())
