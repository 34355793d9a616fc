"""KITTI devkit metric, frame-pair metrics, ATE, end-point drift, pooling, file evaluation."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.errors import GeometryError, PoseFileError
from caelo_graph.evaluation import (
    Metrics,
    align_umeyama,
    ate,
    devkit_errors,
    evaluate,
    evaluate_files,
    pair_errors,
    trajectory_distances,
)
from caelo_graph.io.poses import read_kitti_poses, write_kitti_poses, write_tum_poses

sys.path.insert(0, str(Path(__file__).resolve().parent))
import devkit_reference  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared"
GT_DIR = SHARED / "data" / "kitti_gt_poses"

REQUIRED_KEYS = {
    "t_err_pct", "r_err_deg_per_100m", "segments", "ate_m", "rte_mean_m", "rre_mean_deg",
    "rre_geodesic_mean_deg", "success_pct", "endpoint_drift_pct", "path_length_m", "frames", "note",
}  # fmt: skip


def _curvy(n: int, seed: int, step: float = 1.0) -> np.ndarray:
    """A smooth synthetic drive: yaw and pitch wander, ``step`` m per frame along the heading."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        w = np.array([rng.normal(scale=0.002), rng.normal(scale=0.02), rng.normal(scale=0.002)])
        poses.append(poses[-1] @ se3.make_pose(se3.so3_exp(w), [0.0, 0.0, step]))
    return np.stack(poses)


def _perturb(G: np.ndarray, seed: int, rot: float = 2e-4, trans: float = 5e-3) -> np.ndarray:
    """Random-walk noise accumulated along the trajectory: P_i = G_i D_i, D_i = D_{i-1} exp(n_i)."""
    rng = np.random.default_rng(seed)
    D = np.eye(4)
    out = np.empty_like(G)
    out[0] = G[0]
    for i in range(1, G.shape[0]):
        xi = np.concatenate([rng.normal(scale=rot, size=3), rng.normal(scale=trans, size=3)])
        D = D @ se3.exp(xi)
        out[i] = G[i] @ D
    return out


def _line(n: int, scale: float = 1.0) -> np.ndarray:
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 0, 3] = scale * np.arange(n, dtype=np.float64)
    return P


# ---------------------------------------------------------------------------------- devkit
def test_ground_truth_against_itself_is_zero() -> None:
    G = _curvy(1500, 0)
    m = evaluate(G, G)
    assert m.segments > 0
    assert m.t_err_pct is not None and m.t_err_pct < 1e-9
    assert m.r_err_deg_per_100m is not None and m.r_err_deg_per_100m < 1e-5
    assert m.ate_m is not None and m.ate_m < 1e-9
    assert m.rte_mean_m is not None and m.rte_mean_m < 1e-12
    assert m.rre_mean_deg is not None and m.rre_mean_deg < 1e-9
    assert m.rre_geodesic_mean_deg is not None and m.rre_geodesic_mean_deg < 1e-9
    assert m.success_pct == 100.0
    assert m.endpoint_drift_pct is not None and m.endpoint_drift_pct < 1e-9
    assert m.frames == 1500 and m.pairs == 1499 and m.note == ""


def test_straight_line_with_one_percent_scale_error() -> None:
    # 201 frames 1 m apart (200 m). A 100 m segment from frame f ends at the first frame whose
    # distance exceeds f + 100, i.e. f + 101: starts 0, 10, ..., 90 fit (10 segments), 200 m fits
    # none. The estimate is 1 % too long: every segment is off by 1.01 m over L = 100 m.
    G, P = _line(201), _line(201, 1.01)
    S = devkit_errors(G, P)
    np.testing.assert_array_equal(S[:, 0], np.arange(0, 100, 10))
    np.testing.assert_array_equal(S[:, 3], 100.0)
    np.testing.assert_allclose(S[:, 2], 1.01 / 100.0, rtol=1e-12)
    np.testing.assert_allclose(S[:, 1], 0.0, atol=1e-12)
    m = evaluate(G, P)
    assert m.segments == 10
    assert m.t_err_pct == pytest.approx(1.01, rel=1e-12)
    assert m.r_err_deg_per_100m == pytest.approx(0.0, abs=1e-10)
    assert m.endpoint_drift_pct == pytest.approx(1.0, rel=1e-12)  # 2 m over 200 m
    assert m.path_length_m == pytest.approx(200.0)
    # Consecutive pairs are off by 1 cm: all succeed, RTE 0.01 m.
    assert m.success_pct == 100.0 and m.rte_mean_m == pytest.approx(0.01, rel=1e-9)


def test_constant_yaw_error_gives_known_rotation_drift() -> None:
    # Estimate rotated by an extra 1e-4 rad yaw per metre relative to a straight GT: a segment of
    # length L whose end lies at frame f + L + 1 carries (L + 1) * 1e-4 rad of rotation error.
    G = _line(301)
    Rstep = se3.make_pose(se3.so3_exp([0.0, 0.0, 1e-4]), [1.0, 0.0, 0.0])
    P = np.stack([np.linalg.matrix_power(Rstep, i) for i in range(301)])
    S = devkit_errors(G, P)
    assert S.shape[0] > 0
    expected = (S[:, 3] + 1) * 1e-4 / S[:, 3]
    np.testing.assert_allclose(S[:, 1], expected, rtol=1e-6)


def test_devkit_float32_distances() -> None:
    G = _curvy(500, 1, step=0.8)
    d = trajectory_distances(G)
    assert d.dtype == np.float32 and d[0] == 0 and np.all(np.diff(d) >= 0)
    np.testing.assert_allclose(d[-1], 499 * 0.8, rtol=1e-5)


def test_global_frame_change_of_estimate_does_not_change_devkit_drift() -> None:
    G = _curvy(900, 2)
    P = _perturb(G, 3)
    T = se3.random_pose(np.random.default_rng(4))
    a, b = devkit_errors(G, P), devkit_errors(G, T @ P)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_pooled_sequences_concatenate_segments() -> None:
    G1, G2 = _curvy(800, 5), _curvy(1200, 6, step=1.3)
    P1, P2 = _perturb(G1, 7), _perturb(G2, 8)
    S = np.concatenate([devkit_errors(G1, P1), devkit_errors(G2, P2)])
    m = evaluate([G1, G2], [P1, P2])
    assert m.segments == S.shape[0] and m.sequences == 2
    assert m.t_err_pct == pytest.approx(100 * S[:, 2].mean(), rel=1e-12)
    assert m.r_err_deg_per_100m == pytest.approx(100 * np.degrees(S[:, 1].mean()), rel=1e-12)
    assert m.frames == 2000 and m.pairs == 1998
    # ATE pools squared residuals of per-sequence alignments.
    a1, a2 = ate(G1, P1), ate(G2, P2)
    assert m.ate_m == pytest.approx(np.sqrt((800 * a1**2 + 1200 * a2**2) / 2000), rel=1e-12)
    # Pooled means differ from the per-sequence ones unless equal: a real check.
    m1 = evaluate(G1, P1)
    assert m1.segments < m.segments


@pytest.mark.slow
@pytest.mark.shared
def test_reference_devkit_agrees_on_full_kitti_sequences() -> None:
    files = [GT_DIR / f"{s:02d}.txt" for s in range(11)]
    missing = [f for f in files if not f.exists()]
    if missing:
        pytest.skip(f"KITTI GT poses not found: {missing[0]}")
    t0 = time.perf_counter()
    gts = [read_kitti_poses(f) for f in files]
    ests = [_perturb(G, 100 + k) for k, G in enumerate(gts)]
    m = evaluate(gts, ests)
    t_main = time.perf_counter() - t0
    ref_gts = [devkit_reference.load_poses(str(f)) for f in files]
    t_ref, r_ref, segs = devkit_reference.evaluate(ref_gts, ests)
    assert sum(len(g) for g in ref_gts) == m.frames == 23201
    assert m.segments == len(segs)
    ours = np.concatenate([devkit_errors(G, P) for G, P in zip(gts, ests, strict=True)])
    theirs = np.array(segs)
    np.testing.assert_array_equal(ours[:, [0, 3]], theirs[:, [0, 3]])  # same segments, same order
    # acos near 1 is ill-conditioned: 1e-12 rad/m is 6e-9 deg/100 m.
    np.testing.assert_allclose(ours[:, 1:3], theirs[:, 1:3], rtol=1e-9, atol=1e-12)
    assert abs(m.t_err_pct - 100 * t_ref) < 1e-6
    assert abs(m.r_err_deg_per_100m - 100 * np.degrees(r_ref)) < 1e-6
    assert 0.01 < m.t_err_pct < 100  # the perturbation is not a no-op
    assert t_main < 10.0


# ---------------------------------------------------------------------------------- pair metrics
def test_pair_errors_known_answers() -> None:
    rng = np.random.default_rng(9)
    gt = np.stack([se3.random_pose(rng) for _ in range(4)])
    d = np.radians
    errs = [
        (se3.matrix_from_euler_xyz(d([0.1, 0.2, 0.3])), [0.03, 0.0, 0.04]),  # RRE 0.6, RTE 0.05
        (se3.matrix_from_euler_xyz(d([0.0, 0.0, -0.5])), [0.3, 0.0, 0.4]),  # RRE 0.5, RTE 0.5
        (se3.matrix_from_euler_xyz(d([0.7, -0.6, 0.0])), [0.0, 0.1, 0.0]),  # RRE 1.3, RTE 0.1
        (np.eye(3), [0.0, 0.0, 0.0]),
    ]
    est = np.stack([gt[k] @ se3.make_pose(R, t) for k, (R, t) in enumerate(errs)])
    rte, rre, geo = pair_errors(gt, est)
    np.testing.assert_allclose(rte, [0.05, 0.5, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(rre, [0.6, 0.5, 1.3, 0.0], atol=1e-9)
    geo_ref = [np.degrees(np.linalg.norm(se3.so3_log(R))) for R, _ in errs]
    np.testing.assert_allclose(geo, geo_ref, atol=1e-9)
    assert geo[0] < rre[0]  # geodesic <= sum of |Euler angles| for small angles


def test_success_and_means_over_successful_pairs() -> None:
    # Build an estimate whose consecutive relative poses carry chosen errors.
    G = _curvy(5, 10)
    gt_rel = se3.relative(G[:-1], G[1:])
    errs = [
        se3.make_pose(se3.matrix_from_euler_xyz(np.radians([0.2, 0.0, 0.0])), [0.1, 0, 0]),  # ok
        se3.make_pose(np.eye(3), [0.0, 0.6, 0.0]),  # RTE 0.6 fails
        se3.make_pose(se3.matrix_from_euler_xyz(np.radians([0.0, 0.0, 1.5])), [0, 0, 0]),  # fails
        se3.make_pose(se3.matrix_from_euler_xyz(np.radians([0.0, 0.4, 0.0])), [0, 0, 0.3]),  # ok
    ]
    P = [G[0]]
    for k in range(4):
        P.append(P[-1] @ gt_rel[k] @ errs[k])
    m = evaluate(G, np.stack(P))
    assert m.pairs == 4 and m.success_pct == pytest.approx(50.0)
    assert m.rte_mean_m == pytest.approx(0.2, abs=1e-9)
    assert m.rre_mean_deg == pytest.approx(0.3, abs=1e-9)
    assert m.rre_geodesic_mean_deg == pytest.approx(0.3, abs=1e-9)
    assert m.rte_mean_all_m == pytest.approx((0.1 + 0.6 + 0.0 + 0.3) / 4, abs=1e-9)
    assert m.rre_mean_all_deg == pytest.approx((0.2 + 0.0 + 1.5 + 0.4) / 4, abs=1e-9)


def test_no_successful_pair_leaves_means_undefined() -> None:
    G = _line(5)
    m = evaluate(G, _line(5, 2.0))  # 1 m error per pair
    assert m.success_pct == 0.0 and m.rte_mean_m is None and m.rre_mean_deg is None
    assert m.rte_mean_all_m == pytest.approx(1.0)
    assert "no successful frame pair" in m.note


# ---------------------------------------------------------------------------------- ATE / drift
def test_align_umeyama_recovers_rigid_transform() -> None:
    rng = np.random.default_rng(11)
    src = rng.normal(scale=10.0, size=(50, 3))
    T = se3.random_pose(rng)
    T_hat = align_umeyama(src, se3.transform_points(T, src))
    np.testing.assert_allclose(T_hat, T, atol=1e-10)
    assert np.linalg.det(T_hat[:3, :3]) == pytest.approx(1.0)
    # A reflection in the data must still give a proper rotation.
    mirrored = src * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(align_umeyama(src, mirrored)[:3, :3]) == pytest.approx(1.0)


def test_ate_of_rigidly_moved_ground_truth_is_zero() -> None:
    G = _curvy(400, 12)
    T = se3.random_pose(np.random.default_rng(13), trans_scale=50.0)
    assert ate(G, T @ G) < 1e-9
    assert evaluate(G, T @ G).ate_m < 1e-9
    # A known non-zero answer: a constant 0.3 m offset on alternating frames, mean zero.
    P = G.copy()
    P[::2, 0, 3] += 0.3
    P[1::2, 0, 3] -= 0.3
    assert ate(G, P) == pytest.approx(0.3, rel=1e-2)


def test_short_run_reports_endpoint_drift_and_note() -> None:
    G = _line(20)  # 19 m
    P = _line(20, 1.02)
    m = evaluate(G, P)
    assert m.segments == 0 and m.t_err_pct is None and m.r_err_deg_per_100m is None
    assert m.note == "no devkit segment fits (path 19.0 m < 100 m)"
    assert m.endpoint_drift_pct == pytest.approx(2.0, rel=1e-12)
    d = m.to_dict()
    assert REQUIRED_KEYS <= set(d) and d["t_err_pct"] is None
    assert json.loads(json.dumps(d)) == d


def test_to_dict_has_field_names_and_plain_types() -> None:
    G = _curvy(300, 14)
    d = evaluate(G, _perturb(G, 15)).to_dict()
    assert set(d) == {f for f in Metrics.__dataclass_fields__}
    assert REQUIRED_KEYS <= set(d)
    for k, v in d.items():
        assert v is None or type(v) in (float, int, str), (k, type(v))
    assert json.loads(json.dumps(d)) == d


# ------------------------------------------------------------------------------ bad input / files
def test_bad_arrays() -> None:
    G = _line(10)
    with pytest.raises(GeometryError, match="gt has 10 poses but est has 9"):
        evaluate(G, G[:9])
    with pytest.raises(GeometryError, match="2 ground-truth sequences but 1 estimates"):
        evaluate([G, G], [G])
    bad = G.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        evaluate(G, bad)
    with pytest.raises(GeometryError, match="expected shape"):
        devkit_errors(G[:, :3], G[:, :3])


def test_evaluate_files(tmp_path: Path) -> None:
    G1, G2 = _curvy(300, 16), _curvy(200, 17)
    P1, P2 = _perturb(G1, 18), _perturb(G2, 19)
    paths = {}
    for name, arr in {"g1": G1, "g2": G2, "p1": P1}.items():
        paths[name] = tmp_path / f"{name}.txt"
        write_kitti_poses(paths[name], arr)
    paths["p2"] = tmp_path / "p2.tum"  # TUM estimate, detected from its columns
    write_tum_poses(paths["p2"], np.arange(200) * 0.1, P2)
    m = evaluate_files([paths["g1"], paths["g2"]], [paths["p1"], paths["p2"]])
    ref = evaluate([G1, G2], [P1, P2])
    for k, v in ref.to_dict().items():
        if isinstance(v, float):
            assert m.to_dict()[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
        else:
            assert m.to_dict()[k] == v, k
    single = evaluate_files(paths["g1"], paths["p1"])
    assert single.frames == 300


def test_evaluate_files_length_mismatch(tmp_path: Path) -> None:
    g, p = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_kitti_poses(g, _line(12))
    write_kitti_poses(p, _line(10))
    with pytest.raises(PoseFileError) as exc:
        evaluate_files([g], [p])
    msg = str(exc.value)
    assert f"{g} has 12 poses" in msg and f"{p} has 10" in msg and "\n" not in msg
    with pytest.raises(PoseFileError, match="2 ground-truth files but 1 estimate files"):
        evaluate_files([g, g], [p])
    with pytest.raises(PoseFileError, match="pose file not found"):
        evaluate_files([g], [tmp_path / "missing.txt"])


# ----------------------------------------------------------------------------------------------
# Files paired by stamp, the three alignments, few-digit files: the same figures as evo
# ----------------------------------------------------------------------------------------------
SAMPLE_SEQ = Path(__file__).resolve().parents[1] / "caelo_graph" / "data" / "kitti_sample"


def _drifting_estimate(gt: np.ndarray, seed: int, scale: float = 1.0) -> np.ndarray:
    """The ground truth's steps, each off by a small random motion (an odometry's drift), chained,
    scaled and placed in another world: a trajectory no alignment fits exactly."""
    rng = np.random.default_rng(seed)
    steps = se3.relative(gt[:-1], gt[1:])
    out = [se3.make_pose(se3.so3_exp(np.array([0.1, 0.2, -0.3])), np.array([5.0, -2.0, 1.0]))]
    for T in steps:
        noise = se3.make_pose(se3.so3_exp(rng.normal(scale=2e-3, size=3)), rng.normal(scale=0.02, size=3))
        out.append(out[-1] @ T @ noise)
    P = np.stack(out)
    P[:, :3, 3] *= scale
    return P


def _write_six_digits_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """TUM with 6 significant digits (as other tools write them)."""
    from caelo_graph.io.poses import quaternion_from_matrix

    q = quaternion_from_matrix(poses[:, :3, :3])
    rows = np.concatenate([stamps[:, None], poses[:, :3, 3], q], axis=1)
    path.write_text("".join(f"{r[0]:.6f} " + " ".join(f"{v:.5e}" for v in r[1:]) + "\n" for r in rows))


def _evo_ape(gt_path: Path, est_path: Path, align: str, max_diff: float = 0.01) -> tuple[float, int]:
    """evo_ape's translation RMSE through evo's Python API (association, alignment, APE)."""
    metrics = pytest.importorskip("evo.core.metrics")
    from evo.core import sync
    from evo.tools import file_interface

    if gt_path.suffix == ".tum":
        ref = file_interface.read_tum_trajectory_file(str(gt_path))
        est = file_interface.read_tum_trajectory_file(str(est_path))
        ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff)
    else:
        ref = file_interface.read_kitti_poses_file(str(gt_path))
        est = file_interface.read_kitti_poses_file(str(est_path))
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse)), ref.num_poses


@pytest.fixture(scope="module")
def evo_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The sample's real ground truth and stamps; estimates with fewer poses and other stamps
    (every third pose dropped, stamps off by up to 4 ms, two past the 10 ms window), and the
    ground truth written with 6 digits in a turned world (rotations off by ~1e-6)."""
    d = tmp_path_factory.mktemp("evo")
    gt = read_kitti_poses(SAMPLE_SEQ / "poses" / "00.txt")
    stamps = np.loadtxt(SAMPLE_SEQ / "sequences" / "00" / "times.txt")
    rng = np.random.default_rng(3)
    est = _drifting_estimate(gt, 1, scale=0.9)
    keep = np.array([k for k in range(len(gt)) if k % 3 != 1])
    est_stamps = stamps[keep] + rng.uniform(-0.004, 0.004, size=keep.size)
    est_stamps[[2, 7]] += 0.02  # no ground truth within 10 ms
    world = se3.make_pose(se3.so3_exp(np.array([0.3, -0.5, 0.7])), np.array([1.0, 2.0, 3.0]))
    files = {"gt.tum": d / "gt.tum", "est.tum": d / "est.tum", "gt6.tum": d / "gt6.tum",
             "gt6.txt": d / "gt6.txt", "est.txt": d / "est.txt"}
    write_tum_poses(files["gt.tum"], stamps, gt)
    write_tum_poses(files["est.tum"], est_stamps, est[keep])
    _write_six_digits_tum(files["gt6.tum"], stamps, world @ gt)
    files["gt6.txt"].write_text("".join(" ".join(f"{v:.5e}" for v in T[:3].ravel()) + "\n" for T in world @ gt))
    write_kitti_poses(files["est.txt"], est)
    return files


@pytest.mark.parametrize("align", ["se3", "sim3", "none"])
@pytest.mark.parametrize("gt_name, est_name", [("gt.tum", "est.tum"), ("gt6.tum", "est.tum"), ("gt6.txt", "est.txt")])
def test_ate_matches_evo_ape(evo_files: dict[str, Path], align: str, gt_name: str, est_name: str) -> None:
    gt, est = evo_files[gt_name], evo_files[est_name]
    m = evaluate_files(gt, est, align=align, max_diff=0.01)
    want, paired = _evo_ape(gt, est, align)
    assert m.frames == paired == (11 if est_name == "est.tum" else 20)  # 13 kept, 2 past 10 ms
    assert abs(m.ate_m - want) <= 1e-9, (m.ate_m, want)
    assert m.alignment == align and (m.scale is not None) == (align == "sim3")


def test_the_alignments_differ(evo_files: dict[str, Path]) -> None:
    """So that matching evo with each is three checks, not one: the files need each alignment."""
    ates = [evaluate_files(evo_files["gt6.tum"], evo_files["est.tum"], align=a).ate_m for a in ("sim3", "se3", "none")]
    assert ates[0] < ates[1] < ates[2] and ates[2] > 1.0


def test_association_is_evos_on_sorted_and_unsorted_stamps() -> None:
    sync = pytest.importorskip("evo.core.sync")
    from caelo_graph.evaluation import associate

    rng = np.random.default_rng(5)
    for trial in range(40):
        s2 = np.round(np.sort(rng.uniform(0, 2, size=rng.integers(1, 60))), 2)  # ties on a 10 ms grid
        s1 = np.round(rng.uniform(-0.1, 2.1, size=rng.integers(1, 60)), 3)
        if trial % 2:
            rng.shuffle(s2)  # evo's linear search
        want = sync.matching_time_indices(s1, s2.copy(), max_diff=0.01)
        got = associate(s1, s2, 0.01)
        assert list(got[0]) == want[0] and list(got[1]) == want[1]


def test_sim3_recovers_a_known_scale() -> None:
    rng = np.random.default_rng(2)
    gt = np.stack([se3.random_pose(rng) for _ in range(30)])
    W = se3.make_pose(se3.so3_exp(np.array([0.4, 0.1, -1.2])), np.array([3.0, 1.0, -2.0]))
    est = W @ gt
    est[:, :3, 3] *= 0.25  # est = 0.25 (R gt + t): the fit onto gt scales by 4
    m = evaluate(gt, est, align="sim3")
    assert abs(m.scale - 4.0) < 1e-12 and m.ate_m < 1e-12
    assert evaluate(gt, est, align="se3").ate_m > 1.0


def test_tum_files_without_common_stamps_are_refused(evo_files: dict[str, Path], tmp_path: Path) -> None:
    stamps, poses = np.arange(5) + 1000.0, read_kitti_poses(SAMPLE_SEQ / "poses" / "00.txt")[:5]
    other = tmp_path / "other_clock.tum"
    write_tum_poses(other, stamps, poses)
    with pytest.raises(PoseFileError, match=r"no stamps within 0.01 s of each other"):
        evaluate_files(evo_files["gt.tum"], other)
