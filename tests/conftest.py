"""Shared fixtures: the bundled KITTI sample (every clone has it) and the developer set (../shared).

Tests that need only real scans take them from the bundled sample (sequence 00, frames 16-35,
millimetre-quantised): ``sample_seq``, ``sample_scan``, ``sample_scans``. Only tests that check the
developer set itself (full-length ground truth, raw ``.bin`` files, the authors' Keras weights) use
``../shared``; they carry ``@pytest.mark.shared`` (deselect with ``-m "not shared"``) and skip with
a reason where ``../shared`` is absent.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
UNPACK = SHARED / "data" / "unpack_kitti.py"


@pytest.fixture(scope="session")
def shared_kitti_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A plain KITTI tree of the developer set (00: 40 scans; 01-03, 05, 08, 09: 10 each)."""
    if not UNPACK.is_file():
        pytest.skip(f"the developer KITTI set is not here ({UNPACK} missing)")
    out = tmp_path_factory.mktemp("kitti")
    subprocess.run([sys.executable, str(UNPACK), str(out)], check=True, capture_output=True)
    return out


@pytest.fixture(scope="session")
def sample_root() -> Path:
    from caelo_graph.io.kitti import SAMPLE_ROOT

    return SAMPLE_ROOT


@pytest.fixture(scope="session")
def sample_seq(sample_root: Path):
    """The bundled sample read as KITTI ships its scans (no vertical-angle correction): 20 scans,
    sequence 00 frames 16-35, with ground truth (``gt_poses``, LiDAR frame) and ``Tr``."""
    from caelo_graph.io.kitti import KittiSequence

    seq = KittiSequence(sample_root, "00", vertical_correction_deg=0.0)
    assert len(seq) == 20 and seq.gt_poses is not None
    return seq


@pytest.fixture(scope="session")
def sample_scans(sample_seq) -> list:
    """All 20 scans of ``sample_seq``, loaded once. Read-only: a test that changed one in place
    would change it for every later test."""
    scans = [sample_seq[i] for i in range(len(sample_seq))]
    for s in scans:
        s.points.flags.writeable = False
        s.intensity.flags.writeable = False
    assert all(100_000 < len(s.points) < 140_000 for s in scans)
    return scans


@pytest.fixture(scope="session")
def sample_scan(sample_scans: list):
    """One real scan: the sample's first (KITTI 00 frame 16), about 120k points."""
    return sample_scans[0]


@pytest.fixture(scope="session")
def sample_pair(sample_root: Path, sample_scans: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KITTI 00 frames 20 -> 21 (sample positions 4, 5): target points, source points and the
    ground-truth T_20_21 in the LiDAR frame (float64), computed here from the sample's calib.txt and pose
    file (``inv(Tr) @ inv(P_20) @ P_21 @ Tr``), not by the reader."""
    seq_dir = sample_root / "sequences" / "00"
    tr = next(
        line.split()[1:] for line in (seq_dir / "calib.txt").read_text().splitlines() if line.startswith("Tr:")
    )
    Tr = np.eye(4)
    Tr[:3] = np.array(tr, dtype=np.float64).reshape(3, 4)
    rows = np.loadtxt(sample_root / "poses" / "00.txt").reshape(-1, 3, 4)
    P = np.tile(np.eye(4), (len(rows), 1, 1))
    P[:, :3] = rows
    gt = np.linalg.inv(Tr) @ np.linalg.inv(P[4]) @ P[5] @ Tr
    # writable copies: Open3D's Vector3dVector refuses read-only arrays
    return sample_scans[4].points.copy(), sample_scans[5].points.copy(), gt
