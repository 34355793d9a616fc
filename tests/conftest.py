"""Shared fixtures: the bundled KITTI sample (every clone has it) and the developer set (../shared).

Tests that need only real scans take them from the bundled sample (sequence 00, frames 16-35,
millimetre-quantised): ``sample_seq``, ``sample_scan``, ``sample_scans``. Only tests that check the
developer set itself (full-length ground truth, raw ``.bin`` files, the authors' Keras weights) use
``../shared``; they carry ``@pytest.mark.shared`` (deselect with ``-m "not shared"``) and skip with
a reason where ``../shared`` is absent.

``kitti_tree(...)`` writes a small KITTI odometry tree (the sample cut, or given arrays) for tests
that change files in one; ``one_thread`` runs a module's torch and numba on one thread.
"""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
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


IDENTITY_TR = np.eye(4)


def write_kitti_tree(
    factory: pytest.TempPathFactory, root: Path | None = None, *, seq: str = "00", frames: int | None = None,
    scans: Sequence[np.ndarray] | None = None, tr: np.ndarray = IDENTITY_TR,
    poses: Sequence[np.ndarray] | bool = True, times: bool = True, copies: Sequence[str] = (),
    as_bin: bool = False, padded: bool = True,
) -> Path:
    """A KITTI odometry tree at ``root`` (made; default a new temporary folder) with sequence
    ``seq`` and a copy of it under each name in ``copies``; returns ``root``.

    Without ``scans``: the bundled sample's first ``frames`` scans (all 20 when None) under their own
    names (``000016.xz`` ...; ``as_bin``: read and written as float32 ``.bin``), its calib.txt, and
    its times.txt and ground-truth lines for those scans. With ``scans`` ((N, 4) float32 x, y, z,
    reflectance each): ``000000.bin`` ... (``padded=False``: ``0.bin`` ...), calib.txt with ``Tr``
    (4x4, LiDAR to camera), times 0.1 s apart, and ``poses`` (4x4 each, camera frame; True: the
    identity for each scan). ``times=False``, ``poses=False``: no times.txt, no pose file.
    """
    root = factory.mktemp("kitti") if root is None else root
    seq_dir = root / "sequences" / seq
    (seq_dir / "velodyne").mkdir(parents=True)
    if scans is None:
        n = _sample_scans(seq_dir, frames, as_bin, times)
        pose_lines = _sample_file("poses", "00.txt").read_text().splitlines(True)[:n]
    else:
        for k, pts in enumerate(scans):
            np.asarray(pts, dtype=np.float32).tofile(seq_dir / "velodyne" / (f"{k:06d}.bin" if padded else f"{k}.bin"))
        (seq_dir / "calib.txt").write_text(f"Tr: {_row_major(tr)}\n")
        if times:
            (seq_dir / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(len(scans))))
        pose_lines = [f"{_row_major(p)}\n" for p in ([np.eye(4)] * len(scans) if poses is True else poses or ())]
    for name in (seq, *copies):
        if name != seq:
            shutil.copytree(seq_dir, root / "sequences" / name)
        if poses is not False:
            (root / "poses").mkdir(exist_ok=True)
            (root / "poses" / f"{name}.txt").write_text("".join(pose_lines))
    return root


def _row_major(T: np.ndarray) -> str:
    """The top 3x4 of a 4x4 transform as KITTI writes it: 12 numbers, row by row."""
    return " ".join(f"{v:.12e}" for v in np.asarray(T, dtype=np.float64)[:3].ravel())


def _sample_file(*parts: str) -> Path:
    from caelo_graph.io.kitti import SAMPLE_ROOT

    return SAMPLE_ROOT.joinpath(*parts)


def _sample_scans(seq_dir: Path, frames: int | None, as_bin: bool, times: bool) -> int:
    """The sample's first ``frames`` scans, calib.txt and times.txt into ``seq_dir``; how many."""
    from caelo_graph.io.kitti import read_velodyne

    src = _sample_file("sequences", "00")
    files = sorted((src / "velodyne").iterdir())[:frames]
    for f in files:
        if as_bin:
            read_velodyne(f).astype(np.float32).tofile(seq_dir / "velodyne" / f"{f.stem}.bin")
        else:
            shutil.copy(f, seq_dir / "velodyne" / f.name)
    shutil.copy(src / "calib.txt", seq_dir / "calib.txt")
    if times:
        (seq_dir / "times.txt").write_text("".join((src / "times.txt").read_text().splitlines(True)[:len(files)]))
    return len(files)


@pytest.fixture(scope="session")
def kitti_tree(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """:func:`write_kitti_tree` as a factory: ``kitti_tree(root=None, *, seq, frames, scans, tr,
    poses, times, copies, as_bin, padded)``; for module fixtures and tests alike."""
    return functools.partial(write_kitti_tree, tmp_path_factory)


@pytest.fixture(scope="module")
def one_thread():
    """torch and numba on one thread for the rest of the module (restored after): float sums in a
    fixed order, and a fair share of the shared cores. Ask for it first (``usefixtures``)."""
    import numba
    import torch

    prev = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(prev[0])
    numba.set_num_threads(prev[1])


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
