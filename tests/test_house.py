"""Issue 15, "each fact once": the shared SE(3) maths in se3.py against the code it replaced.

The old implementations are kept here, verbatim, as test oracles: Kabsch (matching.py twice,
evaluation.py), the geodesic angle (se3.py, evaluation.py) and the ``[-[p]x, I]`` Jacobian
(backend/noise.py, registration.py). The new functions must give the same numbers, bit for bit
where the old code fed the odometry, within 1e-12 elsewhere. Also the layering (the front end
imports no back end), the tunables now in the config, and the small bugs of the issue.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import BackendConfig, MatchingConfig, PipelineConfig, RegistrationConfig

ROOT = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(15)


# ---------------------------------------------------------------- the old code, as oracles
def old_estimate_rigid(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None):
    """matching.estimate_rigid before issue 15 (less its input checks)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs = w @ src
    ct = w @ tgt
    H = (src - cs).T @ ((tgt - ct) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return se3.make_pose(R, ct - R @ cs)


def old_kabsch_batch(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """matching._kabsch_batch before issue 15."""
    cs = src.mean(axis=1, keepdims=True)
    ct = tgt.mean(axis=1, keepdims=True)
    H = np.einsum("bni,bnj->bij", src - cs, tgt - ct)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d[d == 0] = 1.0
    D = np.zeros((len(src), 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = V @ D @ np.swapaxes(U, -1, -2)
    T = np.zeros((len(src), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = ct[:, 0] - np.einsum("bij,bj->bi", R, cs[:, 0])
    T[:, 3, 3] = 1.0
    return T


def old_align_umeyama(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """evaluation.align_umeyama before issue 15 (less its input checks)."""
    A, B = src, dst
    mu_a, mu_b = A.mean(axis=0), B.mean(axis=0)
    cov = (B - mu_b).T @ (A - mu_a) / A.shape[0]
    U, _, Vt = np.linalg.svd(cov)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt
    return se3.make_pose(R, mu_b - R @ mu_a)


def old_rotation_angle(R: np.ndarray) -> np.ndarray:
    """se3.rotation_angle before issue 15 (the acos form)."""
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def old_geodesic_angle(R: np.ndarray) -> np.ndarray:
    """evaluation._geodesic_angle before issue 15 (the atan2 form)."""
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    s = 0.5 * np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def old_point_pair_jacobians(src: np.ndarray) -> np.ndarray:
    """backend.noise.point_pair_jacobians before issue 15 (registration._gn_step had the same)."""
    P = len(src)
    J = np.zeros((P, 3, 6))
    x, y, z = src[:, 0], src[:, 1], src[:, 2]
    J[:, 0, 1], J[:, 0, 2] = z, -y
    J[:, 1, 0], J[:, 1, 2] = -z, x
    J[:, 2, 0], J[:, 2, 1] = y, -x
    J[:, :, 3:] = np.eye(3)
    return J


def old_information_from_correspondences(src, tgt, T_tgt_src, sigma_floor_m):
    """backend.noise.information_from_correspondences before issue 15 (the success path)."""
    from caelo_graph.frontend.information import information_from_point_pairs

    r = se3.transform_points(T_tgt_src, src) - tgt
    sigma = max(float(np.sqrt(np.mean(r**2))), float(sigma_floor_m))
    return information_from_point_pairs(src, tgt, T_tgt_src, sigma)


# ---------------------------------------------------------------- random data
def pairs(n: int, noise: float = 0.05, outliers: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) src, (n, 3) tgt = T src + noise, with a fraction of the pairs scrambled."""
    T = se3.random_pose(RNG)
    src = RNG.normal(scale=10.0, size=(n, 3))
    tgt = se3.transform_points(T, src) + RNG.normal(scale=noise, size=(n, 3))
    bad = RNG.random(n) < outliers
    tgt[bad] = RNG.normal(scale=10.0, size=(int(bad.sum()), 3))
    return src, tgt


def random_rotations(n: int, lo: float, hi: float) -> np.ndarray:
    axes = RNG.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = RNG.uniform(lo, hi, size=n)
    return np.stack([se3.so3_exp(a * t) for a, t in zip(axes, angles)])


# ---------------------------------------------------------------- Kabsch
@pytest.mark.parametrize("n", [3, 4, 10, 100, 1000])
def test_kabsch_is_the_old_estimate_rigid_bit_for_bit(n: int) -> None:
    for _ in range(30):
        src, tgt = pairs(n, outliers=0.3)
        assert np.array_equal(se3.kabsch(src, tgt), old_estimate_rigid(src, tgt))
        w = RNG.random(n)
        assert np.array_equal(se3.kabsch(src, tgt, w), old_estimate_rigid(src, tgt, w))


def test_estimate_rigid_is_kabsch() -> None:
    from caelo_graph.frontend.matching import estimate_rigid

    for _ in range(20):
        src, tgt = pairs(50)
        w = 1.0 / (1.0 + RNG.random(50))
        assert np.array_equal(estimate_rigid(src, tgt), old_estimate_rigid(src, tgt))
        assert np.array_equal(estimate_rigid(src, tgt, w), old_estimate_rigid(src, tgt, w))


def test_kabsch_stack_is_each_fit_alone_and_the_old_batch() -> None:
    # RANSAC's minimal samples: a stack of 3-point fits, many of them far off.
    src = RNG.normal(scale=10.0, size=(500, 3, 3))
    tgt = RNG.normal(scale=10.0, size=(500, 3, 3))
    tgt[:250] = se3.transform_points(se3.random_pose(RNG), src[:250].reshape(-1, 3)).reshape(
        250, 3, 3
    )
    T = se3.kabsch(src, tgt)
    assert T.shape == (500, 4, 4)
    for b in range(0, 500, 7):
        assert np.array_equal(T[b], se3.kabsch(src[b], tgt[b]))
    np.testing.assert_allclose(T, old_kabsch_batch(src, tgt), rtol=0, atol=1e-12)
    w = RNG.random((500, 3))
    Tw = se3.kabsch(src, tgt, w)
    for b in range(0, 500, 11):
        assert np.array_equal(Tw[b], se3.kabsch(src[b], tgt[b], w[b]))


@pytest.mark.parametrize("n", [1, 2, 3, 20, 500])
def test_kabsch_is_the_old_align_umeyama(n: int) -> None:
    from caelo_graph.evaluation import align_umeyama

    for _ in range(20):
        src, tgt = pairs(n, noise=0.5)
        old = old_align_umeyama(src, tgt)
        if n >= 3:
            np.testing.assert_allclose(se3.kabsch(src, tgt), old, rtol=0, atol=1e-12)
            np.testing.assert_allclose(align_umeyama(src, tgt), old, rtol=0, atol=1e-12)
        else:
            # Degenerate: the rotation about the unobserved axes is arbitrary in both; the fit is
            # exact either way.
            for T in (se3.kabsch(src, tgt), align_umeyama(src, tgt)):
                se3.check_se3(T)
                np.testing.assert_allclose(
                    se3.transform_points(T, src).mean(0), tgt.mean(0), atol=1e-9
                )
    one = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(align_umeyama(one, one + 1.0)[:3, :3], np.eye(3), atol=1e-12)


def test_kabsch_recovers_a_known_transform_and_never_reflects() -> None:
    T = se3.random_pose(RNG)
    src = RNG.normal(size=(40, 3))
    np.testing.assert_allclose(se3.kabsch(src, se3.transform_points(T, src)), T, atol=1e-10)
    mirrored = src * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(se3.kabsch(src, mirrored)[:3, :3]) == pytest.approx(1.0)


# ---------------------------------------------------------------- the geodesic angle
def test_rotation_angle_is_the_old_evaluation_angle_bit_for_bit() -> None:
    R = random_rotations(2000, 0.0, np.pi)
    assert np.array_equal(se3.rotation_angle(R), old_geodesic_angle(R))
    noisy = R + RNG.normal(scale=2e-7, size=R.shape)  # KITTI GT is orthonormal to ~2e-7
    assert np.array_equal(se3.rotation_angle(noisy), old_geodesic_angle(noisy))


def test_rotation_angle_is_the_old_acos_form_away_from_0() -> None:
    R = random_rotations(2000, 1e-3, np.pi - 1e-3)
    np.testing.assert_allclose(se3.rotation_angle(R), old_rotation_angle(R), rtol=0, atol=1e-12)
    for k in range(0, 2000, 97):
        assert se3.rotation_angle(R[k]) == old_geodesic_angle(R[k])


def test_rotation_angle_is_accurate_near_0() -> None:
    axis = np.array([0.0, 0.6, 0.8])
    for angle in (1e-12, 1e-9, 1e-6):
        R = se3.so3_exp(axis * angle)
        assert se3.rotation_angle(R) == pytest.approx(angle, rel=1e-6)
    # The old acos form cannot resolve these (cos rounds to 1).
    assert old_rotation_angle(se3.so3_exp(axis * 1e-9)) == 0.0


def test_pair_errors_geodesic_is_unchanged() -> None:
    from caelo_graph.evaluation import pair_errors

    gt = np.stack([se3.random_pose(RNG, rot_scale=0.05) for _ in range(200)])
    est = gt @ np.stack([se3.random_pose(RNG, rot_scale=0.01, trans_scale=0.1) for _ in gt])
    _, _, geo = pair_errors(gt, est)
    R_err = np.swapaxes(gt[:, :3, :3], 1, 2) @ est[:, :3, :3]
    assert np.array_equal(geo, np.degrees(old_geodesic_angle(R_err)))


# ---------------------------------------------------------------- the point Jacobian
def test_point_jacobians_are_the_old_ones_bit_for_bit() -> None:
    p = RNG.normal(scale=30.0, size=(1000, 3))
    assert np.array_equal(se3.point_jacobians(p), old_point_pair_jacobians(p))
    assert se3.point_jacobians(np.zeros((0, 3))).shape == (0, 3, 6)


def test_point_jacobians_are_the_derivative_of_exp() -> None:
    p = RNG.normal(size=(5, 3))
    J = se3.point_jacobians(p)
    eps = 1e-6
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = eps
        num = (se3.transform_points(se3.exp(xi), p) - se3.transform_points(se3.exp(-xi), p)) / (
            2 * eps
        )
        np.testing.assert_allclose(J[:, :, i], num, atol=1e-8)


def test_icp_gauss_newton_step_unchanged() -> None:
    """registration._gn_step's point-to-point block now comes from se3.point_jacobians."""
    from caelo_graph.frontend.icp import _gn_step

    moved, q = pairs(200, noise=0.1)
    J = old_point_pair_jacobians(moved)
    H = np.einsum("pki,pkj->ij", J, J)
    g = np.einsum("pki,pk->i", J, moved - q)
    empty = np.zeros((0, 3))
    assert np.array_equal(_gn_step(moved, q, empty, empty, empty), -np.linalg.solve(H, g))


def test_information_from_correspondences_unchanged() -> None:
    from caelo_graph.frontend.information import information_from_correspondences

    for floor in (0.02, 0.05, 1.0):
        src, tgt = pairs(100, noise=0.1)
        T = se3.kabsch(src, tgt)
        new = information_from_correspondences(src, tgt, T, floor)
        assert np.array_equal(new, old_information_from_correspondences(src, tgt, T, floor))
    line = np.outer(np.arange(10.0), [1.0, 0.0, 0.0])
    assert not np.any(information_from_correspondences(line, line, np.eye(4), 0.05)[:1])
    assert not np.any(information_from_correspondences(line[:2], line[:2], np.eye(4), 0.05))


# ---------------------------------------------------------------- layering
def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


@pytest.mark.parametrize("module", ["matching", "registration", "information", "se3"])
def test_front_end_imports_no_back_end(module: str) -> None:
    imported = _imports(ROOT / "caelo_graph" / f"{module}.py")
    assert not [m for m in imported if m.startswith("caelo_graph.backend")]


def test_top_level_names_still_resolve() -> None:
    from caelo_graph import PoseGraph, information_from_point_pairs, information_from_sigmas
    from caelo_graph.frontend.information import information_from_sigmas as direct

    assert information_from_sigmas is direct
    assert callable(PoseGraph) and callable(information_from_point_pairs)


# ---------------------------------------------------------------- tunables in the config
def test_tunables_have_their_old_values() -> None:
    cfg = PipelineConfig()
    assert cfg.registration.ground_z_max_m == -1.2
    assert cfg.registration.point_sigma_floor_m == 0.02
    assert cfg.matching.point_sigma_floor_m == 0.05
    assert cfg.backend.relinearize_threshold == 0.01
    assert cfg.backend.prediction_sigma_rot_rad == 0.05
    assert cfg.backend.prediction_sigma_trans_m == 1.0
    assert cfg.projection.max_range_m == 1000.0


def test_prediction_information_is_the_old_weak_factor() -> None:
    from caelo_graph.backend.noise import prediction_information
    from caelo_graph.frontend.information import information_from_sigmas

    old = information_from_sigmas(np.full(3, 0.05), np.full(3, 1.0))
    assert np.array_equal(prediction_information(BackendConfig()), old)


def test_ground_height_comes_from_the_config() -> None:
    from caelo_graph.frontend.voxels import extract_ground

    pts = np.stack(np.meshgrid(np.arange(-5.0, 5.0, 0.5), np.arange(-5.0, 5.0, 0.5)), -1)
    pts = pts.reshape(-1, 2)
    cloud = np.concatenate(
        [np.c_[pts, np.full(len(pts), -1.73)], np.c_[pts, np.full(len(pts), -1.0)]]
    )
    cfg = RegistrationConfig()
    assert np.all(extract_ground(cloud, cfg.ground_voxel_m, cfg.ground_z_max_m)[:, 2] < -1.2)
    assert len(extract_ground(cloud)) == len(extract_ground(cloud, 0.5, -1.2))
    assert np.any(extract_ground(cloud, 0.5, -0.5)[:, 2] > -1.2)


def test_match_frames_takes_its_sigma_floor_from_its_section() -> None:
    import dataclasses

    from caelo_graph.frontend.matching import match_frames
    from caelo_graph.types import Descriptors, Keypoints

    src, tgt = pairs(200, noise=0.001)
    desc = Descriptors(RNG.normal(size=(200, 60)).astype(np.float32))
    def kp(xyz: np.ndarray) -> Keypoints:
        return Keypoints(xyz, np.zeros((len(xyz), 2), np.int64), np.ones(len(xyz), np.float32))

    def edge(cfg: MatchingConfig):
        return match_frames(0, 1, kp(tgt), desc, kp(src), desc, cfg, np.random.default_rng(0))

    base = edge(MatchingConfig())
    coarse = edge(dataclasses.replace(MatchingConfig(), point_sigma_floor_m=0.5))
    assert base.success and np.array_equal(base.T_i_j, coarse.T_i_j)
    np.testing.assert_allclose(coarse.information, base.information * (0.05 / 0.5) ** 2, rtol=1e-12)


@pytest.mark.parametrize(
    "item",
    [
        "registration.point_sigma_floor_m=0",
        "matching.point_sigma_floor_m=-0.1",
        "backend.relinearize_threshold=-1",
        "backend.prediction_sigma_rot_rad=0",
        "backend.prediction_sigma_trans_m=0",
        "projection.max_range_m=0",
    ],
)
def test_new_fields_are_validated(item: str) -> None:
    from caelo_graph.config import load_config
    from caelo_graph.errors import ConfigError

    with pytest.raises(ConfigError, match=item.split("=")[0]):
        load_config(overrides=[item])


# ---------------------------------------------------------------- small bugs
def test_bench_backend_defaults_to_the_pipelines_kernel() -> None:
    text = (ROOT / "scripts" / "bench_backend.py").read_text()
    assert 'default="huber"' not in text
    assert "feed_isam2(" in text and "by_last" not in text  # the loop lives in graph.py only


def test_bench_backend_runs(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_backend.py"), "--frames", "40",
         "--keyframe-every", "8", "--json", str(out)],
        check=True, capture_output=True, text=True, timeout=120,
    )
    import json

    fig = json.loads(out.read_text())
    assert fig["kernel"] == BackendConfig().robust_kernel
    assert fig["isam2_vs_batch_max_m"] < 1e-3


def test_feed_isam2_is_smooth_trajectorys_loop() -> None:
    from caelo_graph.backend.graph import PoseGraph, feed_isam2, smooth_trajectory
    from caelo_graph.frontend.information import information_from_sigmas
    from caelo_graph.types import Edge

    truth = np.stack([se3.exp([0, 0, 0.01 * k, k, 0, 0]) for k in range(12)])
    info = information_from_sigmas(0.01, 0.05)
    edges = [
        Edge(k, k + 1, se3.relative(truth[k], truth[k + 1]) @ se3.exp(RNG.normal(0, 0.01, 6)), info)
        for k in range(11)
    ] + [Edge(0, 8, se3.relative(truth[0], truth[8]), info, kind="icp")]
    odom = [np.eye(4)]
    for e in edges[:11]:
        odom.append(odom[-1] @ e.T_i_j)
    odom = np.stack(odom)
    g = PoseGraph(solver="isam2")
    assert list(feed_isam2(g, odom, edges)) == list(range(12))
    np.testing.assert_allclose(
        g.optimize(), smooth_trajectory(odom, edges, solver="isam2", robust_kernel="none"),
        atol=0,
    )


def _fake_kitti(root: Path, frames: int = 4) -> None:
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(frames):
        pts = np.c_[RNG.normal(scale=10.0, size=(50, 3)), RNG.random(50)].astype(np.float32)
        pts.tofile(seq / "velodyne" / f"{k:06d}.bin")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(frames)))
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * frames)


def test_make_sample_keeps_what_it_did_not_create(tmp_path: Path) -> None:
    kitti, out = tmp_path / "kitti", tmp_path / "sample"
    _fake_kitti(kitti)
    out.mkdir()
    (out / "LICENSE-KITTI.md").write_text("licence\n")
    (out / "README.md").write_text("readme\n")
    (out / "notes.txt").write_text("mine\n")
    (out / "sequences" / "00" / "velodyne").mkdir(parents=True)
    (out / "sequences" / "00" / "velodyne" / "000099.xz").write_bytes(b"stale")
    cmd = [sys.executable, str(ROOT / "scripts" / "make_sample.py"), "--kitti-root", str(kitti),
           "--frames", "1:3", "--out", str(out)]
    for _ in range(2):  # a rebuild too
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=120)
        assert (out / "LICENSE-KITTI.md").read_text() == "licence\n"
        assert (out / "README.md").read_text() == "readme\n"
        assert (out / "notes.txt").read_text() == "mine\n"
        xz = sorted(p.name for p in (out / "sequences" / "00" / "velodyne").iterdir())
        assert xz == ["000001.xz", "000002.xz"]
        assert len((out / "poses" / "00.txt").read_text().splitlines()) == 2
        assert len((out / "sequences" / "00" / "times.txt").read_text().split()) == 2
    assert not list(tmp_path.glob("**/.sample.*"))


def test_make_sample_writes_the_licence_into_a_new_folder(tmp_path: Path) -> None:
    kitti, out = tmp_path / "kitti", tmp_path / "new_sample"
    _fake_kitti(kitti)
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_sample.py"), "--kitti-root", str(kitti),
         "--frames", "0:2", "--out", str(out)],
        check=True, capture_output=True, text=True, timeout=120,
    )
    text = (out / "LICENSE-KITTI.md").read_text()
    assert "CC BY-NC-SA 3.0" in text and "Geiger2012CVPR" in text


# ---------------------------------------------------------------- dead code
def test_dead_code_is_gone() -> None:
    import caelo_graph.types as types

    assert not hasattr(types, "Trajectory")
    assert not hasattr(se3, "_EPS")
    noise = (ROOT / "caelo_graph" / "backend" / "noise.py").read_text()
    tree = ast.parse(noise)
    nested = [
        n for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
        for n in ast.walk(f) if isinstance(n, ast.Import | ast.ImportFrom)
    ]
    assert not nested
