#!/usr/bin/env python
"""What ``--loops`` costs, and a 128-beam ring's frame rate: whole ``caelo-graph odom`` processes.

    python scripts/bench_loops_and_rings.py loops --rounds 2 -- --kitti-root /tmp/kitti --seq 00 --frames 0:40
    python scripts/bench_loops_and_rings.py loops -- --seq synthetic --set synthetic.route=loop \\
        --set synthetic.frames=150
    python scripts/bench_loops_and_rings.py ring --scan ../shared/data/real_sensors/nebula_single_frames/vls128.pcd \\
        --frames 20 -- --kitti-root /tmp/kitti --seq 00 --frames 0:20

``loops``: the same odom run (the arguments after ``--``) without and with ``--loops``, as whole
processes interleaved A B A B (``--rounds`` pairs); per run the wall time, ``metrics.json``'s frame
rate (``frame_to_frame.frames_per_second``) and ms per frame by stage, the loops accepted; then the
median frame rate with loops over without.

``ring``: a folder of ``--frames`` copies of one scan (``--scan``, any scan file the folder reader
takes), copy k moved by k times a small known motion (``--step-m`` forward, ``--yaw-deg``), read by
``caelo-graph odom FOLDER`` (ring inferred, ``--sensor auto``, or ``--sensor``); the arguments after
``--``, if any, give a reference run (e.g. the 64-beam KITTI frames) in the same session, the two
interleaved ``--rounds`` times. The copies are one static scene, so the figures are rates, not
accuracy. Load from ``uptime`` is printed before each run; ``--json FILE`` keeps every row.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from caelo_graph.io.files import write_text_atomic
from caelo_graph.io.folders import read_scan_file

CLI = Path(sys.executable).with_name("caelo-graph")


def load_average() -> float:
    """The 1-minute load average (``uptime``'s first figure)."""
    return os.getloadavg()[0]


def run_odom(data: list[str], out: Path, label: str) -> dict[str, Any]:
    """One ``caelo-graph odom DATA --out OUT --no-progress`` process: wall time, frame rate, stages."""
    cmd = [str(CLI), "odom", *data, "--out", str(out), "--no-progress"]
    load = load_average()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{shlex.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    f2f = m["frame_to_frame"]
    loops = m.get("loops") or {}
    proj = yaml.safe_load((out / "config.yaml").read_text())["projection"]
    return {"label": label, "command": shlex.join(cmd), "load_1min": load, "wall_s": wall,
            "frames": m["frames"], "fps": f2f["frames_per_second"],
            "stages_ms": f2f["timings_ms_per_frame"], "keyframes": f2f["keyframes"],
            "loops_accepted": loops.get("accepted"), "ate_m": m.get("ate_m"),
            "ring": {k: proj[k] for k in ("beams", "rows", "cols")}}


def interleaved(runs: dict[str, list[str]], rounds: int, work: Path) -> list[dict[str, Any]]:
    """Every labelled run once a round, in order, ``rounds`` times; each printed as it ends."""
    rows = []
    for r in range(rounds):
        for label, data in runs.items():
            row = run_odom(data, work / f"{label}_{r}", label)
            rows.append(row)
            print(row_line(row), flush=True)
    return rows


def row_line(row: dict[str, Any]) -> str:
    """One run as a line: label, load, wall, frames/s, keyframes, loops, the main stages."""
    st = row["stages_ms"]
    top = ", ".join(f"{k} {v:.1f}" for k, v in st.items() if v >= 1.0)
    return (f"{row['label']:>10}: load {row['load_1min']:.2f}  wall {row['wall_s']:.2f} s  "
            f"{row['fps']:.2f} frames/s  {row['frames']} frames  ring {row['ring']}  keyframes {row['keyframes']}  "
            f"loops {row['loops_accepted']}  ms/frame: {top}")


def summary(rows: list[dict[str, Any]], base: str, other: str) -> dict[str, Any]:
    """Median frame rate and wall time of two labels, and the ratio other / base."""
    out: dict[str, Any] = {}
    for label in (base, other):
        sel = [r for r in rows if r["label"] == label]
        out[label] = {"fps_median": statistics.median(r["fps"] for r in sel),
                      "fps_all": [round(r["fps"], 3) for r in sel],
                      "wall_median_s": statistics.median(r["wall_s"] for r in sel),
                      "stages_ms_median": {k: statistics.median(r["stages_ms"][k] for r in sel)
                                           for k in sel[0]["stages_ms"]}}
    out["fps_ratio"] = out[other]["fps_median"] / out[base]["fps_median"]
    return out


def yaw_pose(k: int, step_m: float, yaw_deg: float) -> np.ndarray:
    """The 4x4 pose of copy ``k``: k steps of ``step_m`` along x and ``yaw_deg`` about z."""
    a = np.deg2rad(yaw_deg * k)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    pose[0, 3] = step_m * k
    return pose


def moved_copies(scan: Path, frames: int, step_m: float, yaw_deg: float, folder: Path) -> int:
    """``frames`` .npy copies of ``scan`` in ``folder``: copy k holds the points as seen from pose k
    (the inverse motion applied). Returns the points per copy."""
    pts = np.asarray(read_scan_file(scan), dtype=np.float64)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(frames):
        inv = np.linalg.inv(yaw_pose(k, step_m, yaw_deg))
        moved = pts.copy()
        moved[:, :3] = pts[:, :3] @ inv[:3, :3].T + inv[:3, 3]
        np.save(folder / f"{k:06d}.npy", moved.astype(np.float32))
    return len(pts)


def bench_loops(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """``loops``: the run without and with ``--loops``, interleaved."""
    runs = {"no_loops": list(args.data), "loops": [*args.data, "--loops"]}
    rows = interleaved(runs, args.rounds, work)
    s = summary(rows, "no_loops", "loops")
    print(f"frames/s median: without loops {s['no_loops']['fps_median']:.2f}, with "
          f"{s['loops']['fps_median']:.2f}: loops cost {100 * (1 - s['fps_ratio']):.1f} % of the rate")
    return {"rows": rows, "summary": s}


def bench_ring(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """``ring``: the moved copies of one scan, and the reference run if given, interleaved."""
    folder = work / "copies"
    points = moved_copies(Path(args.scan), args.frames, args.step_m, args.yaw_deg, folder)
    print(f"{args.scan}: {points} points, {args.frames} copies moved {args.step_m} m + {args.yaw_deg} deg each")
    runs = {"ring": [str(folder), "--sensor", args.sensor, *args.ring_set]}
    if args.data:
        runs["reference"] = list(args.data)
    rows = interleaved(runs, args.rounds, work)
    res: dict[str, Any] = {"scan": args.scan, "points": points, "rows": rows}
    if args.data:
        s = summary(rows, "reference", "ring")
        res["summary"] = s
        print(f"frames/s median: ring {s['ring']['fps_median']:.2f}, reference "
              f"{s['reference']['fps_median']:.2f} (ratio {s['fps_ratio']:.2f})")
    return res


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    data = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 usage="%(prog)s {loops,ring} [options] [-- ODOM DATA ARGS]")
    ap.add_argument("mode", choices=["loops", "ring"])
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default 2)")
    ap.add_argument("--scan", help="ring: the one scan to copy")
    ap.add_argument("--frames", type=int, default=20, help="ring: copies (default 20)")
    ap.add_argument("--step-m", type=float, default=0.0,
                    help="ring: forward step a copy, m (default 0: a move blurs the rows)")
    ap.add_argument("--yaw-deg", type=float, default=0.5, help="ring: yaw step a copy, degrees")
    ap.add_argument("--sensor", default="auto", help="ring: --sensor of the folder run (default auto)")
    ap.add_argument("--ring-set", action="append", default=[], metavar="ARG",
                    help="ring: one more odom argument for the folder run only (repeatable)")
    ap.add_argument("--work", type=Path, help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--json", type=Path, help="also write every figure here")
    args = ap.parse_args(own)
    args.data = data
    if args.mode == "loops" and not data:
        ap.error("loops needs the odom data arguments after --")
    if args.mode == "ring" and not args.scan:
        ap.error("ring needs --scan")
    with tempfile.TemporaryDirectory(prefix="bench_lr_") as tmp:
        work = args.work or Path(tmp)
        res = bench_loops(args, work) if args.mode == "loops" else bench_ring(args, work)
    res["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0]}
    if args.json:
        write_text_atomic(args.json, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
