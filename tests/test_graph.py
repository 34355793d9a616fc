"""The GTSAM factor graph (backend/graph.py), the noise models it consumes (information.py) and
adds (backend/noise.py), and its place in the package: no front-end module imports the back end."""

from __future__ import annotations

import ast
import doctest
import importlib
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.backend import graph as graph_module
from caelo_graph.backend.graph import PoseGraph, check_information
from caelo_graph.backend.trajectory import smooth_trajectory
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.information import information_from_point_pairs, information_from_sigmas
from caelo_graph.types import Edge


# ---------------------------------------------------------------- fixtures
def hexagon(radius: float = 5.0) -> np.ndarray:
    """Six poses on a circle, each facing along the tangent (like GTSAM's pose3example)."""
    poses = []
    for k in range(6):
        theta = k * np.pi / 3
        R = se3.so3_exp([0.0, 0.0, theta + np.pi / 2])
        poses.append(se3.make_pose(R, [radius * np.cos(theta), radius * np.sin(theta), 0.0]))
    return np.stack(poses)


def perturb(rng, poses, rot=0.1, trans=0.5):
    return np.stack(
        [
            T
            @ se3.exp(
                np.concatenate([rng.normal(scale=rot, size=3), rng.normal(scale=trans, size=3)])
            )
            for T in poses
        ]
    )


def chain(n, rng, step_noise=(0.002, 0.02)):
    """Truth: a gently turning 3-D drive. Returns truth poses and noisy odometry links."""
    step = se3.exp([0.001, 0.002, 0.03, 1.0, 0.0, 0.02])
    truth = [np.eye(4)]
    for _ in range(n - 1):
        truth.append(truth[-1] @ step)
    truth = np.stack(truth)
    links = []
    for k in range(n - 1):
        noise = np.concatenate(
            [rng.normal(scale=step_noise[0], size=3), rng.normal(scale=step_noise[1], size=3)]
        )
        links.append(se3.relative(truth[k], truth[k + 1]) @ se3.exp(noise))
    return truth, links


def integrate(links):
    poses = [np.eye(4)]
    for L in links:
        poses.append(poses[-1] @ L)
    return np.stack(poses)


def ate(a, b):
    return float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))


INFO = information_from_sigmas(0.002, 0.02)


# ---------------------------------------------------------------- known answers
@pytest.mark.parametrize("solver", ["batch", "isam2"])
def test_perturbed_hexagon_returns_to_truth(solver):
    truth = hexagon()
    rng = np.random.default_rng(0)
    initial = perturb(rng, truth)
    initial[0] = truth[0]
    g = PoseGraph(solver=solver)
    for k, T in enumerate(initial):
        g.add_pose(k, T)
    g.add_prior(0, truth[0])
    info = information_from_sigmas(0.05, 0.1)
    for k in range(6):
        j = (k + 1) % 6
        g.add_edge(k, j, se3.relative(truth[k], truth[j]), info)
    out = g.optimize()
    assert g.keys == list(range(6))
    np.testing.assert_allclose(out, truth, atol=1e-5)
    # The perturbation was real.
    assert np.max(np.abs(initial - truth)) > 0.3


def test_batch_and_isam2_agree_with_loop_closure():
    rng = np.random.default_rng(1)
    n = 60
    truth, links = chain(n, rng)
    odom = integrate(links)
    edges = [Edge(k, k + 1, links[k], INFO, kind="ransac") for k in range(n - 1)]
    loop = se3.relative(truth[0], truth[-1])
    edges.append(Edge(0, n - 1, loop, information_from_sigmas(0.001, 0.01), kind="loop"))
    batch = smooth_trajectory(odom, edges, solver="batch", robust_kernel="none")
    isam = smooth_trajectory(odom, edges, solver="isam2", robust_kernel="none")
    # iSAM2 keeps linearisation points whose update is below relinearize_threshold (0.01):
    # agreement to ~1e-5 m; with a tiny threshold it is ~1e-8 m.
    np.testing.assert_allclose(isam, batch, atol=1e-4)
    isam_fine = smooth_trajectory(
        odom, edges, solver="isam2", robust_kernel="none", relinearize_threshold=1e-6
    )
    np.testing.assert_allclose(isam_fine, batch, atol=1e-6)
    # The loop closure helps: the end returns close to the truth.
    assert np.linalg.norm(batch[-1, :3, 3] - truth[-1, :3, 3]) < 0.5 * np.linalg.norm(
        odom[-1, :3, 3] - truth[-1, :3, 3]
    )


def test_incremental_update_grows_and_matches_batch():
    rng = np.random.default_rng(2)
    truth, links = chain(20, rng)
    odom = integrate(links)
    inc = PoseGraph(solver="isam2")
    inc.add_pose(0, odom[0])
    inc.add_prior(0, odom[0])
    for k in range(1, 20):
        inc.add_pose(k, odom[k])
        inc.add_edge(k - 1, k, links[k - 1], INFO)
        if k == 19:
            inc.add_edge(0, 19, se3.relative(truth[0], truth[19]), INFO)
        est = inc.update()
        assert est.shape == (k + 1, 4, 4)
    np.testing.assert_allclose(inc.estimate(19), est[19])
    batch = PoseGraph()
    for k in range(20):
        batch.add_pose(k, odom[k])
    batch.add_prior(0, odom[0])
    for k in range(1, 20):
        batch.add_edge(k - 1, k, links[k - 1], INFO)
    batch.add_edge(0, 19, se3.relative(truth[0], truth[19]), INFO)
    np.testing.assert_allclose(inc.optimize(), batch.optimize(), atol=1e-4)


@pytest.mark.parametrize("solver", ["batch", "isam2"])
@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_robust_kernel_downweights_outlier_edge(kernel, solver):
    rng = np.random.default_rng(3)
    n = 30
    truth, links = chain(n, rng, step_noise=(0.0005, 0.005))
    odom = integrate(links)
    edges = [Edge(k, k + 1, links[k], INFO, kind="ransac") for k in range(n - 1)]
    # An outlier "loop closure" between 5 and 25: 8 m and 0.5 rad off, same confidence as odometry.
    wrong = se3.relative(truth[5], truth[25]) @ se3.exp([0.0, 0.0, 0.5, 8.0, 0.0, 0.0])
    edges.append(Edge(5, 25, wrong, INFO, kind="loop"))
    plain = smooth_trajectory(odom, edges, solver=solver, robust_kernel="none")
    robust = smooth_trajectory(odom, edges, solver=solver, robust_kernel=kernel)
    e_plain, e_robust, e_odom = ate(plain, truth), ate(robust, truth), ate(odom, truth)
    assert e_plain > 50 * e_odom  # the outlier wrecks the plain least-squares solution
    # Huber's influence is bounded but not zero (a ~400-sigma outlier still pulls); Cauchy's
    # redescends and the solution stays at the odometry's accuracy.
    bound = 0.75 * e_plain if kernel == "huber" else 2.0 * e_odom
    assert e_robust < bound, (e_robust, e_plain, e_odom)


def test_icp_edges_are_not_robustified():
    # The same wrong edge, as an ICP edge (strong, no kernel), is followed even with a kernel.
    rng = np.random.default_rng(4)
    n = 12
    truth, links = chain(n, rng, step_noise=(0.0005, 0.005))
    odom = integrate(links)
    wrong = se3.relative(truth[2], truth[10]) @ se3.exp([0.0, 0.0, 0.0, 3.0, 0.0, 0.0])
    base = [Edge(k, k + 1, links[k], INFO, kind="ransac") for k in range(n - 1)]
    as_icp = smooth_trajectory(
        odom, base + [Edge(2, 10, wrong, INFO, kind="icp")], robust_kernel="huber"
    )
    as_loop = smooth_trajectory(
        odom, base + [Edge(2, 10, wrong, INFO, kind="loop")], robust_kernel="huber"
    )
    d_icp = np.linalg.norm(se3.relative(as_icp[2], as_icp[10])[:3, 3] - wrong[:3, 3])
    d_loop = np.linalg.norm(se3.relative(as_loop[2], as_loop[10])[:3, 3] - wrong[:3, 3])
    assert d_icp < d_loop


# ---------------------------------------------------------------- marginals: tangent order
def test_prior_sigmas_come_back_in_gtsam_order():
    g = PoseGraph()
    pose = se3.make_pose(se3.so3_exp([0.3, -0.2, 1.0]), [4.0, -2.0, 1.0])
    g.add_pose(0, pose)
    g.add_prior(0, pose, information_from_sigmas([0.01, 0.02, 0.03], [1.0, 2.0, 3.0]))
    g.optimize()
    cov = g.marginals(0)
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [0.01, 0.02, 0.03, 1.0, 2.0, 3.0], rtol=1e-6)


def test_edge_sigmas_come_back_in_frame_j():
    # Strong prior on 0; pose 1 only through the edge: its marginal is the edge covariance, in
    # pose 1's own frame (right perturbation), rotation first.
    g = PoseGraph()
    T01 = se3.make_pose(se3.so3_exp([0.0, 0.0, 0.8]), [2.0, 1.0, 0.0])
    g.add_pose(0, np.eye(4))
    g.add_pose(1, T01)
    g.add_prior(0, np.eye(4))
    g.add_edge(0, 1, T01, information_from_sigmas(0.01, [1.0, 0.5, 0.25]))
    g.optimize()
    np.testing.assert_allclose(
        np.sqrt(np.diag(g.marginals(1))), [0.01, 0.01, 0.01, 1.0, 0.5, 0.25], rtol=1e-4
    )


# ---------------------------------------------------------------- noise from point pairs
def test_points_along_x_known_answer():
    s = np.array([-3.0, -1.0, 2.0, 5.0])
    src = np.stack([s, np.zeros(4), np.zeros(4)], axis=1)
    T = se3.make_pose(se3.so3_exp([0.1, 0.2, 0.3]), [1.0, 2.0, 3.0])
    sigma = 0.1
    info = information_from_point_pairs(src, se3.transform_points(T, src), T, sigma)
    # Rotation about x is unobserved.
    np.testing.assert_allclose(info[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(info[:, 0], 0.0, atol=1e-12)
    # -[p]x^2 = diag(0, s^2, s^2); translation block P I; coupling [p]x.
    np.testing.assert_allclose(info[1, 1], np.sum(s**2) / sigma**2)
    np.testing.assert_allclose(info[2, 2], np.sum(s**2) / sigma**2)
    np.testing.assert_allclose(info[3:, 3:], 4 * np.eye(3) / sigma**2)
    sx = np.sum(s)
    np.testing.assert_allclose(
        info[:3, 3:], np.array([[0, 0, 0], [0, 0, -sx], [0, sx, 0]]) / sigma**2
    )
    # And the graph refuses it.
    with pytest.raises(GeometryError, match="positive definite|singular"):
        check_information(info)


def test_point_pair_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    src = rng.normal(scale=10.0, size=(7, 3))
    T = se3.random_pose(rng)
    J = T[:3, :3] @ se3.point_jacobians(src)  # (P, 3, 6): d r / d xi
    h = 1e-6
    for a in range(6):
        e = np.zeros(6)
        e[a] = h
        plus = se3.transform_points(T @ se3.exp(e), src)
        minus = se3.transform_points(T @ se3.exp(-e), src)
        np.testing.assert_allclose((plus - minus) / (2 * h), J[:, :, a], atol=1e-6)


def test_point_pair_information_predicts_fit_covariance():
    # Monte Carlo: the spread of a least-squares rigid fit, as a right perturbation of the truth,
    # has covariance inv(information).
    rng = np.random.default_rng(6)
    src = rng.normal(scale=[8.0, 4.0, 1.0], size=(40, 3))
    T = se3.make_pose(se3.so3_exp([0.2, -0.1, 0.7]), [3.0, -1.0, 0.5])
    sigma = 0.05
    clean = se3.transform_points(T, src)
    xis = []
    for _ in range(400):
        T_est = se3.kabsch(src, clean + rng.normal(scale=sigma, size=clean.shape))
        xis.append(se3.log(se3.inverse(T) @ T_est))
    emp = np.cov(np.array(xis).T)
    pred = np.linalg.inv(information_from_point_pairs(src, clean, T, sigma))
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(pred)), rtol=0.15)


def test_point_pair_information_in_graph_gives_its_inverse():
    rng = np.random.default_rng(7)
    src = rng.normal(scale=5.0, size=(30, 3))
    T = se3.random_pose(rng, rot_scale=0.2)
    info = information_from_point_pairs(src, se3.transform_points(T, src), T, 0.1)
    g = PoseGraph()
    g.add_pose(0, np.eye(4))
    g.add_pose(1, T)
    g.add_prior(0, np.eye(4))
    g.add_edge(0, 1, T, info)
    g.optimize()
    np.testing.assert_allclose(g.marginals(1), np.linalg.inv(info), rtol=1e-4, atol=1e-10)


def test_point_sigma_estimated_from_residuals():
    rng = np.random.default_rng(8)
    src = rng.normal(scale=5.0, size=(2000, 3))
    T = se3.random_pose(rng)
    tgt = se3.transform_points(T, src) + rng.normal(scale=0.2, size=src.shape)
    est = information_from_point_pairs(src, tgt, T, None)
    ref = information_from_point_pairs(src, tgt, T, 0.2)
    np.testing.assert_allclose(est, ref, rtol=0.1)
    exact = information_from_point_pairs(src[:5], se3.transform_points(T, src[:5]), T, None)
    np.testing.assert_allclose(
        exact, information_from_point_pairs(src[:5], src[:5], np.eye(4), 1e-3)
    )


def test_information_from_sigmas_order():
    L = information_from_sigmas([0.1, 0.2, 0.3], [1.0, 2.0, 4.0])
    np.testing.assert_allclose(np.diag(L), 1 / np.array([0.1, 0.2, 0.3, 1.0, 2.0, 4.0]) ** 2)
    np.testing.assert_allclose(L, np.diag(np.diag(L)))


@pytest.mark.parametrize(
    "args, match",
    [
        (([0.1, 0.1], 1.0), "3 values"),
        ((0.0, 1.0), "> 0"),
        ((0.1, [1.0, np.nan, 1.0]), "finite"),
    ],
)
def test_information_from_sigmas_bad(args, match):
    with pytest.raises(GeometryError, match=match):
        information_from_sigmas(*args)


@pytest.mark.parametrize(
    "src, tgt, T, sigma, match",
    [
        (np.zeros((5, 2)), np.zeros((5, 2)), np.eye(4), 0.1, r"\(P, 3\)"),
        (np.zeros((5, 3)), np.zeros((4, 3)), np.eye(4), 0.1, r"\(P, 3\)"),
        (np.zeros((2, 3)), np.zeros((2, 3)), np.eye(4), 0.1, "at least 3"),
        (np.full((4, 3), np.nan), np.zeros((4, 3)), np.eye(4), 0.1, "NaN"),
        (np.zeros((4, 3)), np.zeros((4, 3)), 2 * np.eye(4), 0.1, "T_tgt_src"),
        (np.zeros((4, 3)), np.zeros((4, 3)), np.eye(4), -1.0, "sigma"),
    ],
)
def test_information_from_point_pairs_bad(src, tgt, T, sigma, match):
    with pytest.raises(GeometryError, match=match):
        information_from_point_pairs(src, tgt, T, sigma)


# ---------------------------------------------------------------- bad input to the graph
def _two_pose_graph():
    g = PoseGraph()
    g.add_pose(0, np.eye(4))
    g.add_pose(1, se3.make_pose(np.eye(3), [1.0, 0.0, 0.0]))
    return g


def test_edge_between_unknown_keys():
    g = _two_pose_graph()
    with pytest.raises(GeometryError, match=r"unknown key\(s\) \[7\]"):
        g.add_edge(1, 7, np.eye(4), INFO)
    with pytest.raises(GeometryError, match=r"unknown key\(s\) \[5, 6\]"):
        g.add_edge(5, 6, np.eye(4), INFO)
    with pytest.raises(GeometryError, match="unknown key 3"):
        g.add_prior(3, np.eye(4))
    with pytest.raises(GeometryError, match="unknown key 9"):
        g.marginals(9)
    with pytest.raises(GeometryError, match="two different keys"):
        g.add_edge(1, 1, np.eye(4), INFO)


@pytest.mark.parametrize(
    "info, match",
    [
        (-np.eye(6), "not positive definite"),
        (np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.0]), "positive definite|singular"),
        (np.eye(6) + np.triu(np.ones((6, 6)), 1), "not symmetric"),
        (np.full((6, 6), np.nan), "NaN"),
        (np.eye(3), r"shape \(6, 6\)"),
    ],
)
def test_bad_information(info, match):
    g = _two_pose_graph()
    with pytest.raises(GeometryError, match=match):
        g.add_edge(0, 1, np.eye(4), info)
    with pytest.raises(GeometryError, match=match):
        g.add_prior(0, np.eye(4), info)


@pytest.mark.parametrize(
    "pose, match",
    [
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.eye(3), r"\(4, 4\)"),
    ],
)
def test_non_se3_poses(pose, match):
    g = _two_pose_graph()
    with pytest.raises(GeometryError, match=match):
        g.add_pose(2, pose)
    with pytest.raises(GeometryError, match=match):
        g.add_prior(0, pose)
    with pytest.raises(GeometryError, match=match):
        g.add_edge(0, 1, pose, INFO)
    assert g.keys == [0, 1]  # nothing half-added


def test_duplicate_and_bad_keys():
    g = _two_pose_graph()
    with pytest.raises(GeometryError, match="key 1 already exists"):
        g.add_pose(1, np.eye(4))
    with pytest.raises(GeometryError, match=">= 0"):
        g.add_pose(-1, np.eye(4))
    with pytest.raises(GeometryError, match="must be an int"):
        g.add_pose(2.5, np.eye(4))  # type: ignore[arg-type]


def test_unanchored_graph_is_refused():
    g = _two_pose_graph()
    g.add_edge(0, 1, se3.make_pose(np.eye(3), [1.0, 0.0, 0.0]), INFO)
    with pytest.raises(GeometryError, match="not connected to any prior"):
        g.optimize()
    with pytest.raises(GeometryError, match="not connected to any prior"):
        g.update()
    g.add_prior(0, np.eye(4))
    g.add_pose(2, np.eye(4))  # an orphan
    with pytest.raises(GeometryError, match=r"key\(s\) \[2\]"):
        g.optimize()


def test_bad_options():
    with pytest.raises(GeometryError, match="robust_kernel"):
        PoseGraph(robust_kernel="tukey")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="solver"):
        PoseGraph(solver="dogleg")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="robust_k"):
        PoseGraph(robust_k=0.0)
    with pytest.raises(GeometryError, match="no poses"):
        PoseGraph().optimize()


def test_smooth_trajectory_bad_edges():
    poses = np.stack([np.eye(4)] * 3)
    with pytest.raises(GeometryError, match=r"unknown frame\(s\) \[3\]"):
        smooth_trajectory(poses, [Edge(1, 3, np.eye(4), INFO)])
    with pytest.raises(GeometryError, match=r"\(N, 4, 4\)"):
        smooth_trajectory(np.eye(4), [])
    with pytest.raises(GeometryError, match="not positive definite"):
        smooth_trajectory(poses, [Edge(0, 1, np.eye(4), -np.eye(6))])


# ---------------------------------------------------------------- the README example
def test_readme_example_runs():
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = [t for t in finder.find(graph_module) if t.examples]
    assert any(t.name.endswith("PoseGraph") for t in tests)
    for t in tests:
        runner.run(t)
    result = runner.summarize(verbose=False)
    assert result.attempted > 10
    assert result.failed == 0


# ---------------------------------------------------------------- the back end's own noise
def test_prediction_information_is_the_configured_sigmas() -> None:
    """diag(1 / sigma^2), rotation first: 0.05 rad and 1 m by default, and what the config says."""
    import dataclasses

    from caelo_graph.backend.noise import prediction_information
    from caelo_graph.config import BackendConfig

    cfg = BackendConfig()
    expected = np.diag([1 / cfg.prediction_sigma_rot_rad**2] * 3 + [1 / cfg.prediction_sigma_trans_m**2] * 3)
    np.testing.assert_allclose(prediction_information(cfg), expected, rtol=1e-15)
    other = dataclasses.replace(cfg, prediction_sigma_rot_rad=0.5, prediction_sigma_trans_m=2.0)
    np.testing.assert_allclose(np.diag(prediction_information(other)), [4.0] * 3 + [0.25] * 3, rtol=1e-15)


# ---------------------------------------------------------------- layering and public names
ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_no_front_end_module_imports_the_back_end() -> None:
    """The front end and the ground floor (se3, types) never reach up into backend/."""
    paths = sorted((ROOT / "caelo_graph" / "frontend").glob("*.py"))
    paths += [ROOT / "caelo_graph" / "se3.py", ROOT / "caelo_graph" / "types.py"]
    assert len(paths) > 8
    for path in paths:
        assert not [m for m in _imports(path) if m.startswith("caelo_graph.backend")], path.name


def test_every_public_name_resolves_where_the_package_says() -> None:
    import caelo_graph

    for name, module in caelo_graph._LAZY.items():
        assert getattr(caelo_graph, name) is getattr(importlib.import_module(module), name), name
    from caelo_graph.backend.trajectory import smooth_trajectory as direct

    assert caelo_graph.smooth_trajectory is direct and caelo_graph.PoseGraph is PoseGraph



def test_point_pair_information_is_the_sum_of_point_jacobians(sample_scan) -> None:  # noqa: ANN001
    """The closed form (from sum p p^T and sum p) equals sum_k J_k^T J_k / sigma^2 with J_k the
    point Jacobians [-[p_k]x, I] summed one by one, on a real scan's points."""
    src = sample_scan.points[::40].astype(np.float64)
    T = se3.exp(np.array([0.01, 0.02, -0.1, 1.0, 0.5, 0.0]))
    J = se3.point_jacobians(src)
    want = np.einsum("pki,pkj->ij", J, J) / 0.05**2
    got = information_from_point_pairs(src, se3.transform_points(T, src), T, 0.05)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(got, got.T)
