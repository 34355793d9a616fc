"""Pose file readers/writers: round trips, real KITTI GT, every bad input, fuzzing."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from caelo_graph import se3
from caelo_graph.errors import GeometryError, OutputError, PoseFileError
from caelo_graph.io import poses as pio
from caelo_graph.io.poses import (
    detect_pose_format,
    read_kitti_poses,
    read_poses,
    read_tum_poses,
    write_kitti_poses,
    write_tum_poses,
)

SHARED = Path(__file__).resolve().parents[2] / "shared"
GT_DIR = SHARED / "data" / "kitti_gt_poses"


def _random_poses(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([se3.random_pose(rng, trans_scale=100.0) for _ in range(n)])


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------------- round trips
def test_kitti_round_trip_is_bit_exact(tmp_path: Path) -> None:
    P = _random_poses(0, 50)
    P[3, :3, 3] = [1e-300, -0.0, 123456789.123456789]
    f = tmp_path / "p.txt"
    write_kitti_poses(f, P)
    Q = read_kitti_poses(f)
    assert Q.dtype == np.float64 and Q.shape == (50, 4, 4)
    np.testing.assert_array_equal(Q, P)
    assert detect_pose_format(f) == "kitti"
    np.testing.assert_array_equal(read_poses(f), P)
    assert len(f.read_text().splitlines()) == 50


def test_tum_round_trip(tmp_path: Path) -> None:
    P = _random_poses(1, 50)
    stamps = np.cumsum(np.random.default_rng(1).uniform(0.05, 0.15, 50)) + 1.3e9
    f = tmp_path / "p.tum"
    write_tum_poses(f, stamps, P)
    t, Q = read_tum_poses(f)
    np.testing.assert_array_equal(t, stamps)
    np.testing.assert_allclose(Q, P, atol=1e-12, rtol=0)
    assert detect_pose_format(f) == "tum"
    np.testing.assert_allclose(read_poses(f), P, atol=1e-12, rtol=0)


def test_quaternion_conversion_near_half_turn() -> None:
    # Rotations by ~pi about each axis exercise every branch of Shepperd's method.
    rng = np.random.default_rng(2)
    Rs = [se3.so3_exp(np.pi * np.eye(3)[k]) for k in range(3)]
    Rs += [se3.so3_exp(a / np.linalg.norm(a) * (np.pi - 1e-9)) for a in rng.normal(size=(20, 3))]
    Rs += [np.eye(3)]
    R = np.stack(Rs)
    q = pio.quaternion_from_matrix(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(pio.matrix_from_quaternion(q), R, atol=1e-12)


def test_tum_reader_known_quaternion(tmp_path: Path) -> None:
    # 90 deg about z, written unnormalised (x2): the reader normalises.
    s = "1.4142135623730951"
    f = _write(tmp_path / "q.txt", f"# t tx ty tz qx qy qz qw\n0.5 1 2 3 0 0 {s} {s}\n")
    t, P = read_tum_poses(f)
    np.testing.assert_allclose(t, [0.5])
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(P[0, :3, :3], Rz, atol=1e-15)
    np.testing.assert_allclose(P[0, :3, 3], [1, 2, 3])


@pytest.mark.shared
def test_real_kitti_ground_truth(tmp_path: Path) -> None:
    f = GT_DIR / "00.txt"
    if not f.exists():
        pytest.skip(f"real KITTI GT not found at {f}")
    P = read_kitti_poses(f)
    assert P.shape == (4541, 4, 4)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-6)
    np.testing.assert_array_equal(P[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (4541, 1)))
    # The stored numbers are read as written: line 2's first value.
    first_line2 = float(f.read_text().splitlines()[1].split()[0])
    assert P[1, 0, 0] == first_line2
    out = tmp_path / "00.txt"
    write_kitti_poses(out, P)
    np.testing.assert_array_equal(read_poses(out), P)
    # Every GT file of 00-10 passes the readers' rotation check, 00 and 08 (GT artifacts) too.
    files = sorted(GT_DIR.glob("*.txt"))
    assert {f.stem for f in files} >= {f"{k:02d}" for k in range(11)}
    for g in files:
        assert read_kitti_poses(g).shape[0] > 200


# ---------------------------------------------------------------------------------- bad inputs
_GOOD = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        (f"{_GOOD}\n{_GOOD}\n1 2 3 4 5 6 7 8 9 10 11\n", 3, "expected 12 columns"),
        (f"{_GOOD}\n1 2 3 4 5 6 7 8 9 10 11 12 13\n", 2, "expected 12 columns"),
        (f"{_GOOD}\n1 0 0 0 0 1 0 0 0 0 1 abc\n", 2, "non-numeric value 'abc' in column 12"),
        (f"{_GOOD}\n\n1 0 0 nan 0 1 0 0 0 0 1 0\n", 3, "NaN or infinite value 'nan' in column 4"),
        ("1 0 0 0 0 1 0 0 0 0 1 -inf\n", 1, "NaN or infinite value '-inf' in column 12"),
        ("1 0 0 0 0 1 0 0 0 0 1 1e999\n", 1, "NaN or infinite value '1e999'"),
    ],
)
def test_kitti_bad_lines(tmp_path: Path, text: str, line: int, words: str) -> None:
    f = _write(tmp_path / "bad.txt", text)
    with pytest.raises(PoseFileError) as exc:
        read_kitti_poses(f)
    msg = str(exc.value)
    assert msg.startswith(f"{f}, line {line}: ") and words in msg and "\n" not in msg


def test_tum_bad_lines(tmp_path: Path) -> None:
    f = _write(tmp_path / "bad.tum", "0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0\n")
    with pytest.raises(PoseFileError, match=r"bad\.tum, line 2: expected 8 columns \(TUM"):
        read_tum_poses(f)
    f = _write(tmp_path / "zero.tum", "0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 0\n")
    with pytest.raises(PoseFileError, match=r"zero\.tum, line 2: quaternion has zero norm"):
        read_tum_poses(f)
    # Huge but finite components: no overflow, a valid rotation.
    f = _write(tmp_path / "huge.tum", "0 1 2 3 1e308 1e308 0 1e308\n")
    _, P = read_tum_poses(f)
    se3.check_se3(P)


@pytest.mark.parametrize("text", ["", "\n\n  \n", "# only a comment\n"])
def test_empty_file(tmp_path: Path, text: str) -> None:
    f = _write(tmp_path / "empty.txt", text)
    for reader in (read_kitti_poses, read_tum_poses, read_poses):
        with pytest.raises(PoseFileError, match=r"empty\.txt: empty pose file \(no pose lines\)$"):
            reader(f)


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(PoseFileError, match=r"nope\.txt: pose file not found$"):
        read_poses(tmp_path / "nope.txt")
    with pytest.raises(PoseFileError, match="is a directory"):
        read_kitti_poses(tmp_path)


def test_format_detection_errors(tmp_path: Path) -> None:
    f = _write(tmp_path / "seven.txt", "1 2 3 4 5 6 7\n")
    with pytest.raises(PoseFileError, match=r"seven\.txt, line 1: expected 12 columns \(KITTI\)"):
        read_poses(f)
    # A TUM file read as KITTI, and a KITTI file read as TUM, name the line.
    f = _write(tmp_path / "t.txt", "\n0 1 2 3 0 0 0 1\n")
    with pytest.raises(PoseFileError, match=r"t\.txt, line 2: expected 12 columns"):
        read_kitti_poses(f)
    f = _write(tmp_path / "k.txt", f"{_GOOD}\n")
    with pytest.raises(PoseFileError, match=r"k\.txt, line 1: expected 8 columns"):
        read_tum_poses(f)
    # Mixed: KITTI then a TUM line.
    f = _write(tmp_path / "mix.txt", f"{_GOOD}\n0 1 2 3 0 0 0 1\n")
    with pytest.raises(PoseFileError, match=r"mix\.txt, line 2: expected 12 columns"):
        read_poses(f)


def test_not_utf8(tmp_path: Path) -> None:
    f = tmp_path / "bin.txt"
    f.write_bytes(f"{_GOOD}\n".encode() + b"\xff\xfe\x00")
    with pytest.raises(PoseFileError, match=r"bin\.txt, line 2: not a text pose file"):
        read_poses(f)


# ---------------------------------------------------------------------------------- writers
def test_writer_rejects_bad_poses_and_writes_nothing(tmp_path: Path) -> None:
    P = _random_poses(3, 4)
    f = tmp_path / "out.txt"
    bad = P.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        write_kitti_poses(f, bad)
    with pytest.raises(GeometryError, match="expected shape"):
        write_kitti_poses(f, P[:, :2])
    with pytest.raises(GeometryError, match="no poses"):
        write_kitti_poses(f, np.zeros((0, 4, 4)))
    with pytest.raises(GeometryError, match="3 stamps for 4 poses"):
        write_tum_poses(f, np.arange(3.0), P)
    skew = P.copy()
    skew[0, 0, 0] += 0.1
    with pytest.raises(GeometryError, match="not rotations"):
        write_tum_poses(f, np.arange(4.0), skew)
    assert list(tmp_path.iterdir()) == []


def test_writer_missing_folder(tmp_path: Path) -> None:
    f = tmp_path / "no" / "such" / "dir" / "p.txt"
    with pytest.raises(OutputError, match=r"p\.txt: cannot write pose file"):
        write_kitti_poses(f, _random_poses(4, 2))
    assert list(tmp_path.iterdir()) == []


def test_writer_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "p.txt"
    old = _random_poses(5, 3)
    write_kitti_poses(f, old)
    before = f.read_bytes()

    def boom(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pio.os, "replace", boom)
    with pytest.raises(OutputError, match=r"p\.txt: cannot write pose file \(No space left"):
        write_kitti_poses(f, _random_poses(6, 1000))
    monkeypatch.undo()
    assert f.read_bytes() == before  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.txt"]  # no temp file left
    # And a successful overwrite replaces it completely.
    new = _random_poses(7, 2)
    write_kitti_poses(f, new)
    np.testing.assert_array_equal(read_kitti_poses(f), new)


# ---------------------------------------------------------------------------------- fuzzing
_FUZZ_DIR = tempfile.mkdtemp(prefix="caelo_pose_fuzz_")


def _read_all(data: bytes) -> None:
    f = Path(_FUZZ_DIR) / "fuzz.txt"
    f.write_bytes(data)
    for reader in (read_poses, read_kitti_poses, read_tum_poses):
        try:
            out = reader(f)
        except PoseFileError as err:
            assert "\n" not in str(err)
            continue
        arr = out[1] if isinstance(out, tuple) else out
        assert arr.dtype == np.float64 and arr.ndim == 3 and arr.shape[1:] == (4, 4)
        assert np.all(np.isfinite(arr))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_fuzz_random_bytes(data: bytes) -> None:
    _read_all(data)


_token = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**30), 10**30).map(str),
    st.sampled_from(["0", "1", "-0", "nan", "inf", "1e999", "x", "#", ",", "1_0", "\t", "\r"]),
    st.text(max_size=4),
)
_line = st.one_of(
    st.lists(_token, min_size=12, max_size=12),
    st.lists(_token, min_size=8, max_size=8),
    st.lists(_token, max_size=14),
).map(" ".join)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_line, min_size=0, max_size=6))
def test_fuzz_token_soup(lines: list[str]) -> None:
    _read_all("\n".join(lines).encode("utf-8", errors="surrogatepass"))


def teardown_module() -> None:
    for p in Path(_FUZZ_DIR).iterdir():
        os.unlink(p)
    os.rmdir(_FUZZ_DIR)


# ----------------------------------------------------------------------------------------------
# Real files written with few digits; files that are not pose files at all
# ----------------------------------------------------------------------------------------------
SAMPLE_GT = Path(pio.__file__).resolve().parents[1] / "data" / "kitti_sample" / "poses" / "00.txt"


def _rounded_copy(path: Path, digits: int) -> Path:
    """The sample's ground truth in a turned world (rotations far from the identity, as most of a
    drive's are), written with ``digits`` significant digits as trajectories from other tools
    are: rotations then drift off orthonormal by ~10^-digits (6 digits: 1.1e-6)."""
    world = se3.make_pose(se3.so3_exp(np.array([0.3, -0.5, 0.7])), np.zeros(3))
    P = world @ read_kitti_poses(SAMPLE_GT)
    path.write_text("".join(" ".join(f"{v:.{digits - 1}e}" for v in T[:3].ravel()) + "\n" for T in P))
    return path


def test_few_digits_rotations_are_reorthonormalised_with_one_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    f = _rounded_copy(tmp_path / "six_digits.txt", 6)
    raw = np.loadtxt(f).reshape(-1, 3, 4)
    off = np.abs(np.swapaxes(raw[:, :, :3], 1, 2) @ raw[:, :, :3] - np.eye(3)).max()
    assert 1e-6 < off < pio.REORTHONORMALISE_MAX  # the case: within the bound ...
    refused = []
    for k, T in enumerate(raw):
        try:
            se3.check_se3(np.vstack([T, [0.0, 0.0, 0.0, 1.0]]))
        except GeometryError:
            refused.append(k)
    assert refused  # ... and past check_se3's tolerance, which refused the file before
    with caplog.at_level("WARNING", logger="caelo_graph.io.poses"):
        P = read_kitti_poses(f)
    warnings = [r for r in caplog.records if "re-orthonormalised" in r.getMessage()]
    assert len(warnings) == 1 and str(f) in warnings[0].getMessage()
    se3.check_se3(P[refused], atol=1e-12)  # those: the nearest rotations
    kept = [k for k in range(len(raw)) if k not in refused]
    np.testing.assert_array_equal(P[kept, :3, :], raw[kept])  # the others as written
    np.testing.assert_array_equal(P[:, :3, 3], raw[:, :, 3])  # translations as written
    np.testing.assert_allclose(P[:, :3, :3], raw[:, :, :3], atol=1e-5)  # the nearest rotations
    world = se3.make_pose(se3.so3_exp(np.array([0.3, -0.5, 0.7])), np.zeros(3))
    np.testing.assert_allclose(P, world @ read_kitti_poses(SAMPLE_GT), atol=1e-4)


def test_rotations_beyond_the_bound_are_refused(tmp_path: Path) -> None:
    f = _rounded_copy(tmp_path / "three_digits.txt", 3)  # off by ~1e-3
    with pytest.raises(PoseFileError, match=r"line \d+: rotation block is not orthonormal .*up to 0.0001"):
        read_kitti_poses(f)
    P = read_kitti_poses(SAMPLE_GT)
    P[4, :3, :3] = P[4, :3, :3] @ np.diag([1.0, 1.0, -1.0])  # a reflection: never "repaired"
    g = tmp_path / "reflection.txt"
    write_kitti_poses_unchecked(g, P)
    with pytest.raises(PoseFileError, match=r"line 5: rotation block has determinant != \+1"):
        read_kitti_poses(g)


def write_kitti_poses_unchecked(path: Path, P: np.ndarray) -> None:
    path.write_text("".join(" ".join(repr(float(v)) for v in T[:3].ravel()) + "\n" for T in P))


def test_a_device_is_refused_before_it_is_read() -> None:
    with pytest.raises(PoseFileError, match=r"/dev/zero: not a regular file"):
        read_poses("/dev/zero")
    with pytest.raises(PoseFileError, match=r"is a directory"):
        read_poses(SAMPLE_GT.parent)


def test_a_file_past_the_size_bound_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "big.txt"
    f.write_text(SAMPLE_GT.read_text())
    size = f.stat().st_size
    monkeypatch.setattr(pio, "MAX_POSE_FILE_BYTES", size)
    assert read_kitti_poses(f).shape == (20, 4, 4)  # at the bound: read
    monkeypatch.setattr(pio, "MAX_POSE_FILE_BYTES", size - 1)
    with pytest.raises(PoseFileError, match=r"big.txt: larger than"):
        read_kitti_poses(f)
