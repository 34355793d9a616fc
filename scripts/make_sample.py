#!/usr/bin/env python3
"""Build the bundled KITTI sample (caelo_graph/data/kitti_sample) from a KITTI odometry tree.

    python scripts/make_sample.py --kitti-root /tmp/kitti --seq 00 --frames 16:36

Scans are stored millimetre-quantised and lzma-packed (``io.kitti.pack_scan``); calib, times and
ground truth are cut to the kept frames. Frames 16-35 of 00 are used because 00's ground truth is
clean from frame 16 on (frames 0-15 carry a known GPS/IMU artifact; see the sample's README).

The new files are built in a temporary folder inside ``--out`` first, so a failure leaves the
sample as it was. Then they replace what this script writes, and nothing else:
``sequences/SEQ/velodyne/*.xz``, ``sequences/SEQ/calib.txt``, ``sequences/SEQ/times.txt`` and
``poses/SEQ.txt``. Every other file in ``--out`` (the README, ``LICENSE-KITTI.md``, anything of
yours) stays; a folder without the KITTI licence gets the shipped sample's copy.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from caelo_graph.io.kitti import SAMPLE_ROOT, pack_scan, read_velodyne

LICENCE = "LICENSE-KITTI.md"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti-root", required=True, type=Path)
    ap.add_argument("--seq", default="00")
    ap.add_argument("--frames", default="16:36")
    ap.add_argument("--out", type=Path, default=SAMPLE_ROOT)
    a = ap.parse_args()
    start, stop = (int(v) for v in a.frames.split(":"))
    src = a.kitti_root / "sequences" / a.seq
    scans = sorted((src / "velodyne").glob("*.bin"))[start:stop]
    a.out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=a.out, prefix=".sample."))
    try:
        (tmp / "velodyne").mkdir()
        for p in scans:
            (tmp / "velodyne" / (p.stem + ".xz")).write_bytes(pack_scan(read_velodyne(p)))
        shutil.copy(src / "calib.txt", tmp / "calib.txt")
        times = (src / "times.txt").read_text().split()[start:stop]
        (tmp / "times.txt").write_text("\n".join(times) + "\n")
        poses = (a.kitti_root / "poses" / f"{a.seq}.txt").read_text().splitlines()[start:stop]
        (tmp / "poses.txt").write_text("\n".join(poses) + "\n")

        seq = a.out / "sequences" / a.seq
        velo = seq / "velodyne"
        velo.mkdir(parents=True, exist_ok=True)
        (a.out / "poses").mkdir(exist_ok=True)
        for old in velo.glob("*.xz"):  # the scans of an earlier build
            old.unlink()
        for new in sorted((tmp / "velodyne").iterdir()):
            os.replace(new, velo / new.name)
        os.replace(tmp / "calib.txt", seq / "calib.txt")
        os.replace(tmp / "times.txt", seq / "times.txt")
        os.replace(tmp / "poses.txt", a.out / "poses" / f"{a.seq}.txt")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    shipped = SAMPLE_ROOT / LICENCE
    if not (a.out / LICENCE).exists() and shipped.is_file():
        shutil.copy(shipped, a.out / LICENCE)
    size = sum(f.stat().st_size for f in a.out.rglob("*") if f.is_file())
    print(f"wrote {len(scans)} scans into {a.out} ({size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
