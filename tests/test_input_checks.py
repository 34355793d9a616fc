"""Input checks of the readers: non-rotation poses, BOMs and bad bytes, natural scan order,
unreadable scans, ``--frames`` steps and empty selections, the "sequence not found" hint.

Real data: the bundled sample (KITTI 00 frames 16-35, ``.xz`` scans, its ground truth), the
official KITTI ground-truth files in ``../shared`` (skipped when absent), and files written here.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.cli import main as cli_main
from caelo_graph.config import PipelineConfig, SyntheticConfig
from caelo_graph.errors import ConfigError, DatasetError, GeometryError, PoseFileError
from caelo_graph.evaluation import evaluate_files
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.io.kitti import (
    ENV_ROOT,
    SAMPLE_ROOT,
    KittiSequence,
    available_sequences,
    natural_key,
    read_velodyne,
)
from caelo_graph.io.poses import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    read_kitti_poses,
    read_poses,
    read_tum_poses,
)

GT_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_gt_poses"
SAMPLE_GT = SAMPLE_ROOT / "poses" / "00.txt"
SAMPLE_VELO = SAMPLE_ROOT / "sequences" / "00" / "velodyne"


def _one_line(err: BaseException) -> str:
    msg = str(err)
    assert msg and "\n" not in msg and "Traceback" not in msg
    return msg


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64)[:3].ravel())


def _sample_lines() -> list[str]:
    return SAMPLE_GT.read_text().splitlines()


def _with_rotation(line: str, R: np.ndarray) -> str:
    T = np.eye(4)
    T[:3, :] = np.array([float(v) for v in line.split()]).reshape(3, 4)
    T[:3, :3] = R
    return _kitti_line(T)


# ----------------------------------------------------------------------------------------------
# 1. Poses whose rotation block is not a rotation
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("R", "words"),
    [
        (2.0 * np.eye(3), "rotation block is not orthonormal (max |R^T R - I| = 3,"),
        (np.zeros((3, 3)), "rotation block is not orthonormal (max |R^T R - I| = 1,"),
        (np.diag([1.0, 1.0, -1.0]), "rotation block has determinant != +1 (max |R^T R - I| = 0, det = -1"),
    ],
)
def test_eval_refuses_non_rotations(tmp_path: Path, R: np.ndarray, words: str) -> None:
    # The real sample GT against an estimate equal to it except for line 3's rotation block.
    lines = _sample_lines()
    lines[2] = _with_rotation(lines[2], R)
    est = tmp_path / "est.txt"
    est.write_text("\n".join(lines) + "\n")
    with pytest.raises(PoseFileError) as exc:
        evaluate_files(SAMPLE_GT, est)
    assert _one_line(exc.value).startswith(f"{est}, line 3: {words}")


def test_eval_cli_on_all_zero_and_scaled_matrices_is_an_error_not_ate_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Before the fix: rc 0 and "ATE 0.000 m" (identical garbage on both sides).
    gt, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    scaled = np.tile(np.diag([2.0, 2.0, 2.0, 1.0]), (5, 1, 1))
    scaled[:, :3, 3] = np.arange(15).reshape(5, 3)
    gt.write_text("".join(_kitti_line(T) + "\n" for T in scaled))
    est.write_text("".join(_kitti_line(T) + "\n" for T in scaled))
    assert cli_main(["eval", str(gt), str(est)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{gt}, line 1: rotation block is not orthonormal" in err[0]
    zeros = tmp_path / "zeros.txt"
    zeros.write_text(("0 " * 12).strip() + "\n")
    assert cli_main(["eval", str(zeros), str(zeros)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{zeros}, line 1: rotation block is not orthonormal" in err[0]
    # And a valid pair still evaluates (rc 0).
    assert cli_main(["eval", str(SAMPLE_GT), str(SAMPLE_GT)]) == 0
    assert "ATE" in capsys.readouterr().out


def test_reader_tolerance_is_check_se3s(tmp_path: Path) -> None:
    """The reader keeps as written exactly what ``se3.check_se3`` (the package's SE(3) check)
    accepts, re-orthonormalises up to ``REORTHONORMALISE_MAX`` and refuses the rest."""
    from caelo_graph.io.poses import REORTHONORMALISE_MAX

    rng = np.random.default_rng(0)
    base = np.stack([se3.random_pose(rng) for _ in range(30)])
    for k, eps in enumerate(np.geomspace(1e-8, 1e-3, 30)):
        base[k, 0, 1] += eps  # one off-diagonal entry nudged: |R^T R - I| ~ eps
    for k, T in enumerate(base):
        f = tmp_path / f"p{k}.txt"
        f.write_text(_kitti_line(T) + "\n")
        try:
            se3.check_se3(T)
            ok = True
        except GeometryError:
            ok = False
        off = np.max(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)))
        if ok:
            np.testing.assert_array_equal(read_kitti_poses(f)[0], T)
        elif off <= REORTHONORMALISE_MAX:
            got = read_kitti_poses(f)[0]
            se3.check_se3(got, atol=1e-12)
            np.testing.assert_array_equal(got[:3, 3], T[:3, 3])
        else:
            with pytest.raises(PoseFileError, match=r"line 1: rotation block is not orthonormal"):
                read_kitti_poses(f)
    # Both outcomes occur in the sweep (so the test can fail either way).
    results = []
    for T in base:
        try:
            se3.check_se3(T)
            results.append(True)
        except GeometryError:
            results.append(False)
    assert any(results) and not all(results)


def test_the_samples_ground_truth_loads() -> None:
    """(All 11 real KITTI GT files pass the rotation check too: tests/test_poses_io.py, shared.)"""
    assert read_kitti_poses(SAMPLE_GT).shape == (20, 4, 4)
    assert KittiSequence(SAMPLE_ROOT, "00").gt_poses.shape == (20, 4, 4)


def test_kitti_sequence_refuses_a_non_rotation_gt(kitti_tree, tmp_path: Path) -> None:
    root = kitti_tree(tmp_path / "kitti")
    f = root / "poses" / "00.txt"
    lines = f.read_text().splitlines()
    lines[7] = _with_rotation(lines[7], np.zeros((3, 3)))
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(PoseFileError, match=r"00\.txt, line 8: rotation block is not orthonormal"):
        KittiSequence(root, "00")


def test_tum_zero_quaternion_refused_and_nonunit_normalised(tmp_path: Path) -> None:
    P = read_kitti_poses(SAMPLE_GT)[:4]
    q = quaternion_from_matrix(P[:, :3, :3])
    rows = [[0.1 * k, *P[k, :3, 3], *(q[k] * (k + 1) * 3.7)] for k in range(4)]  # not unit
    f = tmp_path / "est.tum"
    f.write_text("".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows))
    _, Q = read_tum_poses(f)
    np.testing.assert_allclose(Q[:, :3, :3], matrix_from_quaternion(q), atol=1e-14, rtol=0)
    np.testing.assert_allclose(Q, P, atol=1e-6, rtol=0)  # the GT itself is rounded to ~1e-7
    rows[2][4:8] = [0.0, 0.0, 0.0, 0.0]
    f.write_text("# t tx ty tz qx qy qz qw\n" + "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows))
    with pytest.raises(PoseFileError) as exc:
        read_poses(f)
    assert _one_line(exc.value) == f"{f}, line 4: quaternion has zero norm"


# ----------------------------------------------------------------------------------------------
# 2. Byte-order marks and bytes that are not UTF-8
# ----------------------------------------------------------------------------------------------
def test_utf8_bom_is_accepted_by_both_readers(tmp_path: Path) -> None:
    kitti = tmp_path / "bom.txt"
    kitti.write_bytes(b"\xef\xbb\xbf" + SAMPLE_GT.read_bytes())
    np.testing.assert_array_equal(read_kitti_poses(kitti), read_kitti_poses(SAMPLE_GT))
    np.testing.assert_array_equal(read_poses(kitti), read_kitti_poses(SAMPLE_GT))
    tum = tmp_path / "bom.tum"
    tum.write_bytes(b"\xef\xbb\xbf" + b"0.5 1 2 3 0 0 0 1\n0.6 1 2 4 0 0 0 1\n")
    t, P = read_tum_poses(tum)
    np.testing.assert_array_equal(t, [0.5, 0.6])
    np.testing.assert_array_equal(P[1, :3, 3], [1, 2, 4])
    assert read_poses(tum).shape == (2, 4, 4)
    # A BOM before a comment line, and evaluate_files on a BOM'd file.
    commented = tmp_path / "c.txt"
    commented.write_bytes("\ufeff# written on Windows\n".encode() + SAMPLE_GT.read_bytes())
    assert evaluate_files(SAMPLE_GT, commented).ate_m < 1e-9


@pytest.mark.parametrize(
    ("blob", "line", "words"),
    [
        (b"# caf\xe9 (latin-1)\n", 1, "not a text pose file (invalid UTF-8)"),
        (b"\xef\xbb\xbf1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 \xff 0 1 0 0 0 0 1 0\n", 2, "invalid UTF-8"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n".encode("utf-16"), 1, "UTF-16"),
    ],
)
def test_non_utf8_bytes_are_one_line_errors(tmp_path: Path, blob: bytes, line: int, words: str) -> None:
    f = tmp_path / "bad.txt"
    f.write_bytes(blob + SAMPLE_GT.read_bytes())
    for reader in (read_kitti_poses, read_tum_poses, read_poses):
        with pytest.raises(PoseFileError) as exc:
            reader(f)
        msg = _one_line(exc.value)
        assert msg.startswith(f"{f}, line {line}: ") and words in msg


# ----------------------------------------------------------------------------------------------
# 3. Natural scan order
# ----------------------------------------------------------------------------------------------
def test_natural_key() -> None:
    names = ["scan_10", "scan_2", "scan_1", "scan_0", "scan_100", "scan_20"]
    assert sorted(names, key=natural_key) == ["scan_0", "scan_1", "scan_2", "scan_10", "scan_20", "scan_100"]
    assert sorted(["10.bin", "9.bin", "0.bin", "1.xz"], key=natural_key) == ["0.bin", "1.xz", "9.bin", "10.bin"]
    padded = [f"{i:06d}.bin" for i in range(0, 2000, 7)]
    assert sorted(padded, key=natural_key) == sorted(padded)  # zero-padded: same as text order
    assert sorted(["b2", "a10", "a2", "b1"], key=natural_key) == ["a2", "a10", "b1", "b2"]
    # Ties and odd names are still totally ordered (no TypeError between int and str parts).
    assert sorted(["1", "01", "x", "", "1a", "a1"], key=natural_key) == ["", "01", "1", "1a", "a1", "x"]


def _counting_tree(kitti_tree, root: Path, n: int, padded: bool = False) -> Path:
    """Scan k has k + 1 points all at x = k; GT pose k is a pure translation of k metres."""
    scans = [np.zeros((k + 1, 4), np.float32) for k in range(n)]
    poses = [np.eye(4) for _ in range(n)]
    for k in range(n):
        scans[k][:, 0] = k
        poses[k][0, 3] = k
    return kitti_tree(root, seq="04", scans=scans, poses=poses, padded=padded)


def test_unpadded_scan_names_come_in_numeric_order_with_one_warning(
    kitti_tree, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = _counting_tree(kitti_tree, tmp_path, 28)
    with caplog.at_level(logging.WARNING, logger="caelo_graph.io.kitti"):
        seq = KittiSequence(root, "04", vertical_correction_deg=0.0)
    assert [p.name for p in seq.files] == [f"{k}.bin" for k in range(28)]
    for k in (0, 1, 2, 9, 10, 11, 27):
        scan = seq[k]
        assert len(scan.points) == k + 1 and np.all(scan.points[:, 0] == k)
        assert seq.gt_poses_camera[k][0, 3] == k  # pose line k belongs to scan k
        assert scan.stamp == pytest.approx(0.1 * k)
    warnings = [r for r in caplog.records if "not zero-padded" in r.getMessage()]
    assert len(warnings) == 1 and "0.bin, 1.bin, 2.bin" in warnings[0].getMessage()
    # Zero-padded names: same order as before, and no warning.
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="caelo_graph.io.kitti"):
        padded = KittiSequence(_counting_tree(kitti_tree, tmp_path / "p", 28, padded=True), "04")
    assert [p.name for p in padded.files] == [f"{k:06d}.bin" for k in range(28)]
    assert not [r for r in caplog.records if "not zero-padded" in r.getMessage()]


def test_match_and_train_paths_take_the_same_numeric_order(kitti_tree, tmp_path: Path) -> None:
    from caelo_graph.commands.train import training_scans  # the `train` command's scan list

    root = _counting_tree(kitti_tree, tmp_path, 12)
    cfg = PipelineConfig()
    # `odom` and `match` open their sequence with open_sequence; --frames selects in that order.
    seq = open_sequence("04", cfg, root)
    assert [len(s.points) for s in seq] == list(range(1, 13))
    part = open_sequence("04", cfg, root, frames=parse_frames("9:12"))
    assert [len(s.points) for s in part] == [10, 11, 12]
    scans, _ = training_scans(str(root), ["04"], cfg)
    assert [len(scans[k].points) for k in range(len(scans))] == list(range(1, 13))


def test_available_sequences_in_natural_order(tmp_path: Path) -> None:
    for name in ("10", "2", "00", "seq_10", "seq_9", "01"):
        (tmp_path / "sequences" / name / "velodyne").mkdir(parents=True)
    (tmp_path / "sequences" / "no_velodyne").mkdir()
    assert available_sequences(tmp_path) == ["00", "01", "2", "10", "seq_9", "seq_10"]


# ----------------------------------------------------------------------------------------------
# 4. Unreadable or malformed scan files: a flagged empty scan, not a dead run
# ----------------------------------------------------------------------------------------------
def test_truncated_xz_in_the_real_sample_gives_a_flagged_empty_scan(
    kitti_tree, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = kitti_tree(tmp_path / "kitti")
    velo = root / "sequences" / "00" / "velodyne"
    bad = velo / "000021.xz"  # position 5
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    with pytest.raises(DatasetError, match=r"000021\.xz: not a packed scan"):
        read_velodyne(bad)  # the reader itself still raises
    seq = KittiSequence(root, "00")
    ref = KittiSequence(SAMPLE_ROOT, "00")
    assert len(seq) == 20
    with caplog.at_level(logging.WARNING, logger="caelo_graph.io.kitti"):
        s5 = seq[5]
    assert s5.is_empty and s5.points.shape == (0, 3) and s5.intensity.shape == (0,)
    assert s5.flags == ("unreadable",) and s5.index == 5 and s5.stamp == ref[5].stamp
    assert "000021.xz" in caplog.text and "unreadable" in caplog.text
    for k in (4, 6):
        a, b = seq[k], ref[k]
        assert a.flags == () and len(a.points) > 100_000
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.intensity, b.intensity)


def test_one_corrupt_bin_among_many(kitti_tree, tmp_path: Path) -> None:
    root = _counting_tree(kitti_tree, tmp_path, 8, padded=True)
    velo = root / "sequences" / "04" / "velodyne"
    f3 = velo / "000003.bin"
    f3.write_bytes(f3.read_bytes()[:-4])  # 60 bytes: not a multiple of 16
    scans = list(KittiSequence(root, "04", vertical_correction_deg=0.0))
    assert len(scans) == 8
    assert [s.flags for s in scans] == [()] * 3 + [("unreadable",)] + [()] * 4
    assert [len(s.points) for s in scans] == [1, 2, 3, 0, 5, 6, 7, 8]
    assert [s.index for s in scans] == list(range(8))
    with pytest.raises(DatasetError, match=r"000003\.bin: size 60 bytes is not a multiple of 16"):
        read_velodyne(f3)


def test_unreadable_scan_file(kitti_tree, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = _counting_tree(kitti_tree, tmp_path, 4, padded=True)
    velo = root / "sequences" / "04" / "velodyne"
    # A "scan" that is a directory: reading it fails with an OSError on any user.
    (velo / "000002.bin").unlink()
    (velo / "000002.bin").mkdir()
    seq = KittiSequence(root, "04")
    assert seq[2].flags == ("unreadable",) and seq[2].is_empty
    assert seq[1].flags == () and len(seq[1].points) == 2
    # No read permission (root reads anyway, so the failure is simulated there).
    f1 = velo / "000001.bin"
    if os.geteuid() != 0:
        f1.chmod(0)
    else:
        real = Path.read_bytes

        def denied(self: Path) -> bytes:
            if self.name == "000001.bin":
                raise PermissionError(13, "Permission denied", str(self))
            return real(self)

        monkeypatch.setattr(Path, "read_bytes", denied)
    with pytest.raises(DatasetError, match=r"000001\.bin: cannot read scan \(Permission denied\)"):
        read_velodyne(f1)
    assert seq[1].flags == ("unreadable",) and seq[1].is_empty
    assert seq[3].flags == () and len(seq[3].points) == 4
    f1.chmod(0o644)


def test_empty_file_is_still_flagged_empty_not_unreadable(kitti_tree, tmp_path: Path) -> None:
    root = _counting_tree(kitti_tree, tmp_path, 3, padded=True)
    (root / "sequences" / "04" / "velodyne" / "000001.bin").write_bytes(b"")
    assert KittiSequence(root, "04")[1].flags == ("empty",)


# ----------------------------------------------------------------------------------------------
# 5. --frames
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text", ["1:5:0", "::0", " 2 : 9 : 0 ", "-3::0"])
def test_frames_step_zero_is_a_config_error(text: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_frames(text)
    assert _one_line(exc.value) == "--frames: step must not be 0"


def test_frames_step_zero_slice_given_directly() -> None:
    with pytest.raises(ConfigError, match="^--frames: step must not be 0$"):
        KittiSequence(SAMPLE_ROOT, "00", frames=slice(1, 5, 0))


def test_frames_step_zero_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["odom", "--frames", "1:5:0", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("--frames: step must not be 0")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("-5:", slice(-5, None)),
        (":-15", slice(None, -15)),
        ("::-1", slice(None, None, -1)),
        ("18:2:-4", slice(18, 2, -4)),
        (" 3 : 9 : 2 ", slice(3, 9, 2)),
        ("::", slice(None, None, None)),
        ("1:5:", slice(1, 5, None)),
        ("", None),
        (None, None),
    ],
)
def test_frames_are_python_slices(text: str | None, expected: slice | None) -> None:
    sel = parse_frames(text)
    assert sel == expected
    seq = open_sequence(None, PipelineConfig(), SAMPLE_ROOT, frames=sel)
    want = list(range(20)) if sel is None else list(range(20))[sel]
    assert [p.name for p in seq.files] == [f"{16 + k:06d}.xz" for k in want]
    np.testing.assert_array_equal(seq.gt_poses_camera, read_kitti_poses(SAMPLE_GT)[want])


@pytest.mark.parametrize("text", ["30:40", "5:5", "::-1:", "1:2:3:4", "a:b", "7"])
def test_bad_or_empty_frames(text: str) -> None:
    try:
        sel = parse_frames(text)
    except ConfigError as err:
        assert "--frames expects" in _one_line(err)
        return
    with pytest.raises(DatasetError) as exc:
        open_sequence(None, PipelineConfig(), SAMPLE_ROOT, frames=sel)
    assert _one_line(exc.value).endswith(f"--frames {text} selects no scans of 20")


def test_empty_selection_same_error_for_synthetic_and_kitti() -> None:
    cfg = PipelineConfig(synthetic=SyntheticConfig(frames=6))
    with pytest.raises(DatasetError) as syn:
        open_sequence("synthetic", cfg, frames=parse_frames("30:40"))
    with pytest.raises(DatasetError) as kit:
        open_sequence(None, cfg, SAMPLE_ROOT, frames=parse_frames("30:40"))
    assert _one_line(syn.value) == "synthetic: --frames 30:40 selects no scans of 6"
    assert _one_line(kit.value).endswith(": --frames 30:40 selects no scans of 20")
    with pytest.raises(ConfigError, match="^--frames: step must not be 0$"):
        open_sequence("synthetic", cfg, frames=slice(None, None, 0))
    assert len(open_sequence("synthetic", cfg, frames=parse_frames("-2:"))) == 2


# ----------------------------------------------------------------------------------------------
# 6. A sequence missing from the bundled sample
# ----------------------------------------------------------------------------------------------
def test_missing_sequence_in_the_sample_says_only_the_sample_was_searched(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV_ROOT, raising=False)
    with pytest.raises(DatasetError) as exc:
        open_sequence("07", PipelineConfig())
    msg = _one_line(exc.value)
    assert "sequence '07' not found (available: 00)" in msg
    assert "no KITTI root was given, so only the bundled sample was searched" in msg
    assert msg.endswith(f"pass --kitti-root PATH or set {ENV_ROOT}") and ENV_ROOT == "CAELO_KITTI_ROOT"


def test_missing_sequence_in_a_real_root_has_no_sample_hint(kitti_tree, tmp_path: Path) -> None:
    root = _counting_tree(kitti_tree, tmp_path, 2, padded=True)
    with pytest.raises(DatasetError) as exc:
        KittiSequence(root, "07")
    msg = _one_line(exc.value)
    assert msg.endswith("sequence '07' not found (available: 04)") and "bundled sample" not in msg
