#!/usr/bin/env python
"""Peak resident memory of an odometry run: what each import, the models and the frames cost.

    python scripts/bench_memory.py --kitti-root /tmp/kitti --seq 00 --frames 0:40
    python scripts/bench_memory.py --frames 0:5 --runs 1 --skip-variants     # the bundled sample

Three tables, each from fresh processes (one per row group), so that no figure carries another's
heap:

- imports: the resident set after each import in turn (numpy, scipy, numba, gtsam, the package's
  pipeline; then torch, which a CPU run does not import: training, the Table 2 encoder and CUDA
  do), and the increment;
- stages of one in-process run (glibc's thresholds as the CLI leaves them by default):
  imports, ``Odometry(cfg)`` built (the 2D and 3D CAE models), the frames (the peak sampled every
  10 ms while ``register_frames`` runs; the window of front ends, the scans and keyframes held),
  the back end's ``finish``;
- whole ``caelo-graph odom`` processes (peak RSS from ``wait4``, wall seconds) with the defaults
  and with each memory lever: the 3D CAE batch (``description.batch_size``), glibc's thresholds
  fixed (``CAELO_GRAPH_LOW_MEMORY=1``, :func:`caelo_graph.runs.memory.limit_heap_retention`), one
  front end (``model.frame_workers=1``). ``--runs`` of each, min-max (RSS is noisy run to run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from caelo_graph.cli import add_data_args
from caelo_graph.runs.memory import SWITCH

IMPORTS = ["numpy", "scipy", "numba", "gtsam", "caelo_graph.pipeline", "torch"]

IMPORT_CODE = """
import importlib, json, sys
from caelo_graph.runs.memory import rss_mib
rows = [("python", rss_mib())]
for name in sys.argv[1:]:
    importlib.import_module(name)
    rows.append((name, rss_mib()))
print(json.dumps(rows))
"""

STAGE_CODE = """
import json, sys, threading, time
from caelo_graph.runs import memory
memory.limit_if_asked()
from caelo_graph.config import load_config
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.pipeline import Odometry
import numba, gtsam  # noqa: F401  (the run loads them; counted with the imports; not torch)
a = json.loads(sys.argv[1])
cfg = load_config(a["config"], a["set"])
seq = open_sequence(a["seq"], cfg, a["kitti_root"], parse_frames(a["frames"]))
rows = [("imports", memory.rss_mib())]
odo = Odometry(cfg)
rows.append(("Odometry built (models)", memory.rss_mib()))
peak, done = [0.0], threading.Event()
def sample():
    while not done.wait(0.01):
        peak[0] = max(peak[0], memory.rss_mib())
threading.Thread(target=sample, daemon=True).start()
n = sum(1 for _ in odo.register_frames(iter(seq)))
done.set()
rows.append((f"frames ({n}), peak", max(peak[0], memory.rss_mib())))
rows.append(("after the frames", memory.rss_mib()))
odo.finish()
rows.append(("after finish (back end)", memory.rss_mib()))
rows.append(("process peak (ru_maxrss)", memory.peak_rss_mib()))
print(json.dumps(rows))
"""



def _child_json(code: str, *args: str) -> list:
    res = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"bench_memory: child failed: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def whole_process(args: argparse.Namespace, sets: list[str], limit: bool, out: Path) -> dict:
    """One ``caelo-graph odom`` process: peak RSS (MiB, wait4) and wall seconds."""
    cmd = [sys.executable, "-m", "caelo_graph.cli", "odom", "--out", str(out), "--overwrite", "--no-progress"]
    for flag, value in (("--kitti-root", args.kitti_root), ("--seq", args.seq), ("--frames", args.frames),
                        ("--config", args.config)):
        cmd += [flag, value] if value else []
    for s in sets:
        cmd += ["--set", s]
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        env = {k: v for k, v in os.environ.items() if k != SWITCH} | ({SWITCH: "1"} if limit else {})
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            raise SystemExit(f"bench_memory: odom failed: {err.read()[-2000:].decode(errors='replace')}")
    return {"peak_rss_mib": usage.ru_maxrss / 1024.0, "wall_s": wall}


VARIANTS = [  # (label, extra --set, glibc thresholds fixed)
    ("defaults (batch 256)", [], False),
    ("batch 1024 (the old default)", ["description.batch_size=1024"], False),
    ("CAELO_GRAPH_LOW_MEMORY=1", [], True),
    ("CAELO_GRAPH_LOW_MEMORY=1, batch 1024", ["description.batch_size=1024"], True),
    ("CAELO_GRAPH_LOW_MEMORY=1, one front end (frame_workers=1)", ["model.frame_workers=1"], True),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_data_args(ap)
    ap.add_argument("--runs", type=int, default=2, help="whole processes per variant (default 2)")
    ap.add_argument("--skip-variants", action="store_true", help="imports and stages only")
    ap.add_argument("--json", type=Path, help="write every figure to this file")
    args = ap.parse_args(argv)
    report: dict = {"frames": args.frames, "seq": args.seq, "sets": args.set}
    rows = _child_json(IMPORT_CODE, *IMPORTS)
    report["imports"] = rows
    print(f"| import | RSS after (MiB) | + (MiB) |\n|---|---|---|\n| (python) | {rows[0][1]:.0f} | |")
    for (name, mib), (_, before) in zip(rows[1:], rows):
        print(f"| {name} | {mib:.0f} | {mib - before:+.0f} |")
    data = {k: getattr(args, k) for k in ("kitti_root", "seq", "frames", "config", "set")}
    rows = _child_json(STAGE_CODE, json.dumps(data))
    report["stages"] = rows
    print("\n| stage (one process) | RSS (MiB) |\n|---|---|")
    for name, mib in rows:
        print(f"| {name} | {mib:.0f} |")
    if not args.skip_variants:
        report["variants"] = {}
        print("\n| whole `caelo-graph odom` process | peak RSS (MiB) | wall (s) |\n|---|---|---|")
        with tempfile.TemporaryDirectory() as tmp:
            for label, sets, limit in VARIANTS:
                runs = [whole_process(args, [*args.set, *sets], limit, Path(tmp) / "run")
                        for _ in range(max(args.runs, 1))]
                report["variants"][label] = runs
                rss = sorted(r["peak_rss_mib"] for r in runs)
                wall = sorted(r["wall_s"] for r in runs)
                print(f"| {label} | {rss[0]:.0f}-{rss[-1]:.0f} | {wall[0]:.1f}-{wall[-1]:.1f} |", flush=True)
    if args.json:
        from caelo_graph.io.files import write_text_atomic

        write_text_atomic(args.json, json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
