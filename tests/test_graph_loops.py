"""Loop factors in the GTSAM graph: the loop API of PoseGraph, the DCS kernel that switches a false
loop off, batch and iSAM2 alike, write_g2o, and the README example.

The data: a drifted circuit with a known answer. 100 poses on a circle of 25 m (80 per lap, so
poses 80..99 pass over 0..19 again), odometry steps with seeded Gaussian noise (4 mrad, 3 cm per
step, the information the odometry claims), true loops (k + 80, k) measured with 2 mrad / 2 cm of
noise, and an injected false loop that claims two poses 46 m apart coincide, as confident as the
true ones.
"""

from __future__ import annotations

import re
from pathlib import Path

import gtsam
import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.backend.graph import LoopFactor, PoseGraph
from caelo_graph.backend.trajectory import feed_isam2, smooth_trajectory
from caelo_graph.config import BackendConfig, load_config
from caelo_graph.errors import ConfigError, GeometryError, OutputError
from caelo_graph.evaluation import ate
from caelo_graph.frontend.information import information_from_sigmas
from caelo_graph.types import Edge

LAP, EXTRA, RADIUS = 80, 20, 25.0
ODO_SIGMAS = (0.004, 0.03)  # rad, m per step
LOOP_SIGMAS = (0.002, 0.02)  # rad, m
ODO_INFO = information_from_sigmas(*ODO_SIGMAS)
LOOP_INFO = information_from_sigmas(*LOOP_SIGMAS)
FALSE_LOOP = (95, 45)  # 46 m apart in truth
ROOT = Path(__file__).resolve().parents[1]


def _noise(rng: np.random.Generator, sigmas: tuple[float, float]) -> np.ndarray:
    return se3.exp(
        np.concatenate([rng.normal(scale=sigmas[0], size=3), rng.normal(scale=sigmas[1], size=3)])
    )


def circuit(seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[Edge], list[Edge]]:
    """Truth (N, 4, 4), odometry (N, 4, 4), odometry edges and true loop edges (kind "loop")."""
    rng = np.random.default_rng(seed)
    dtheta = 2 * np.pi / LAP
    chord = 2 * RADIUS * np.sin(dtheta / 2)
    step = se3.make_pose(
        se3.so3_exp([0.0, 0.0, dtheta]),
        [chord * np.cos(dtheta / 2), chord * np.sin(dtheta / 2), 0.0],
    )
    truth = [np.eye(4)]
    for _ in range(LAP + EXTRA - 1):
        truth.append(truth[-1] @ step)
    truth = np.stack(truth)
    links = [
        se3.relative(truth[k], truth[k + 1]) @ _noise(rng, ODO_SIGMAS)
        for k in range(len(truth) - 1)
    ]
    odom = [np.eye(4)]
    for link in links:
        odom.append(odom[-1] @ link)
    edges = [Edge(k, k + 1, link, ODO_INFO, kind="ransac") for k, link in enumerate(links)]
    loops = [
        Edge(
            k + LAP,
            k,
            se3.relative(truth[k + LAP], truth[k]) @ _noise(rng, LOOP_SIGMAS),
            LOOP_INFO,
            kind="loop",
        )
        for k in range(0, EXTRA, 4)
    ]
    return truth, np.stack(odom), edges, loops


def false_loop() -> Edge:
    return Edge(*FALSE_LOOP, np.eye(4), LOOP_INFO, kind="loop")


def max_move(a: np.ndarray, b: np.ndarray) -> float:
    """Largest position difference (m) between two trajectories."""
    return float(np.max(np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)))


def solve(odom: np.ndarray, edges: list[Edge], solver: str, **kw) -> tuple[np.ndarray, PoseGraph]:
    """Batch: every pose, prior and edge, then optimize(). iSAM2: feed_isam2, then optimize()."""
    graph = PoseGraph(solver=solver, **kw)  # type: ignore[arg-type]
    if solver == "batch":
        for k, T in enumerate(odom):
            graph.add_pose(k, T)
        graph.add_prior(0, odom[0])
        for e in edges:
            graph.add_edge_obj(e)
    else:
        for _ in feed_isam2(graph, odom, edges):
            pass
    return graph.optimize(), graph


# ---------------------------------------------------------------- true loops
def test_true_loops_cut_the_drift_in_batch_and_isam2() -> None:
    truth, odom, edges, loops = circuit()
    e_odom = ate(truth, odom)
    batch, g_batch = solve(odom, edges + loops, "batch")
    isam, g_isam = solve(odom, edges + loops, "isam2")
    e_batch, e_isam = ate(truth, batch), ate(truth, isam)
    # Measured: 0.774 m without loops, 0.184 m with them (0.24x), batch and iSAM2 alike.
    assert e_odom > 0.5, e_odom
    assert e_batch <= 0.3 * e_odom and e_isam <= 0.3 * e_odom, (e_odom, e_batch, e_isam)
    assert max_move(batch, isam) < 2e-3
    # The loops were 95-120 sigmas off at the odometry estimate; at the solution they count in full.
    assert len(g_batch.loops) == len(g_isam.loops) == len(loops)
    for g in (g_batch, g_isam):
        assert np.all(g.loop_weights() == 1.0) and np.all(g.loop_residuals() < 10.0)
    # Without the loops the graph is the odometry chain: no better than the odometry.
    chain, _ = solve(odom, edges, "batch")
    assert ate(truth, chain) == pytest.approx(e_odom, rel=1e-3)


def test_a_loop_joins_when_its_later_frame_arrives() -> None:
    truth, odom, edges, loops = circuit()
    graph = PoseGraph(solver="isam2")
    seen = {k: len(graph.loops) for k in feed_isam2(graph, odom, edges + loops)}
    assert [seen[k] for k in (79, 80, 83, 84, 99)] == [0, 1, 1, 2, 5]
    assert [(lp.i, lp.j) for lp in graph.loops] == [(e.i, e.j) for e in loops]


# ---------------------------------------------------------------- a false loop
@pytest.mark.parametrize("solver", ["batch", "isam2"])
def test_false_loop_is_switched_off_and_wrecks_the_map_without_a_kernel(solver: str) -> None:
    truth, odom, edges, loops = circuit()
    clean, _ = solve(odom, edges + loops, solver)
    robust, graph = solve(odom, edges + loops + [false_loop()], solver)
    e_clean, e_robust = ate(truth, clean), ate(truth, robust)
    # DCS: the false loop changes nothing that matters (measured: ATE 0.184 m both, < 1 mm moved).
    assert e_robust <= 1.1 * e_clean, (e_clean, e_robust)
    assert max_move(clean, robust) < 0.01
    # iSAM2 adds the loops as their later frame arrives: the false one (95) before (96, 16).
    wrong = [(lp.i, lp.j) for lp in graph.loops].index(FALSE_LOOP)
    weights, right = graph.loop_weights(), np.arange(len(graph.loops)) != wrong
    assert weights[wrong] < 1e-6 and np.all(weights[right] == 1.0), weights
    assert graph.loop_residuals()[wrong] > 1000.0  # the 46 m it claims away, in 2 cm sigmas

    # Plain least squares on the same loops: the false loop folds the circle (measured: ATE
    # 15.2 m batch, 17.8 m iSAM2; the poses move by up to 42 m).
    plain_clean, _ = solve(odom, edges + loops, solver, loop_kernel="none")
    plain, g_plain = solve(odom, edges + loops + [false_loop()], solver, loop_kernel="none")
    assert ate(truth, plain_clean) == pytest.approx(e_clean, abs=1e-3)
    assert ate(truth, plain) > 20 * e_clean, (ate(truth, plain), e_clean)
    assert max_move(plain_clean, plain) > 20.0
    assert np.all(g_plain.loop_weights() == 1.0)


def test_a_near_false_loop_only_bends_the_map_locally() -> None:
    """A false loop 3.9 m off (95 -> 17, where 95 is over 15): a few cm with DCS, 2.4 m without."""
    truth, odom, edges, loops = circuit()
    near = Edge(95, 17, np.eye(4), LOOP_INFO, kind="loop")
    clean, _ = solve(odom, edges + loops, "batch")
    robust, _ = solve(odom, edges + loops + [near], "batch")
    plain, _ = solve(odom, edges + loops + [near], "batch", loop_kernel="none")
    assert max_move(clean, robust) < 0.1 < 1.0 < max_move(clean, plain)
    assert ate(truth, robust) <= 1.1 * ate(truth, clean) < ate(truth, plain)


def test_huber_bounds_the_false_loop_but_still_bends_the_map() -> None:
    """Why the default is redescending: Huber's influence never vanishes."""
    truth, odom, edges, loops = circuit()
    clean, _ = solve(odom, edges + loops, "batch")
    huber, _ = solve(
        odom, edges + loops + [false_loop()], "batch", loop_kernel="huber", loop_kernel_k=1.345
    )
    plain, _ = solve(odom, edges + loops + [false_loop()], "batch", loop_kernel="none")
    assert 2 * ate(truth, clean) < ate(truth, huber) < ate(truth, plain)


def test_too_narrow_a_gate_switches_off_the_true_loops_too() -> None:
    """The price of a redescending kernel: loops ~100 sigmas off are not pulled in at k = 3."""
    truth, odom, edges, loops = circuit()
    out, graph = solve(odom, edges + loops, "batch", loop_kernel_k=3.0)
    assert ate(truth, out) > 0.9 * ate(truth, odom)
    assert np.all(graph.loop_weights() < 0.01)


@pytest.mark.parametrize("kernel", ["dcs", "geman_mcclure", "cauchy"])
def test_smooth_trajectory_gives_loop_edges_the_loop_kernel(kernel: str) -> None:
    truth, odom, edges, loops = circuit()
    for solver in ("batch", "isam2"):
        out = smooth_trajectory(
            odom,
            edges + loops + [false_loop()],
            solver=solver,
            loop_kernel=kernel,
            loop_kernel_k=10.0,
        )
        assert ate(truth, out) < 0.3 * ate(truth, odom), (kernel, solver)
    # Without loop_kernel the loop edges keep robust_kernel's treatment (none by default); a
    # loop_kernel alone gets BackendConfig's threshold (30: these loops, ~120 sigmas off, pulled in).
    plain = smooth_trajectory(odom, edges + loops + [false_loop()])
    assert ate(truth, plain) > 10 * ate(truth, odom)
    dcs = smooth_trajectory(odom, edges + loops + [false_loop()], loop_kernel="dcs")
    assert ate(truth, dcs) < 0.3 * ate(truth, odom)


# ---------------------------------------------------------------- the API
def _square_graph(**kw) -> PoseGraph:
    g = PoseGraph(**kw)
    for k in range(4):
        g.add_pose(k, se3.make_pose(np.eye(3), [float(k), 0.0, 0.0]))
    g.add_prior(0, np.eye(4))
    for k in range(3):
        g.add_edge(k, k + 1, se3.make_pose(np.eye(3), [1.0, 0.0, 0.0]), ODO_INFO)
    return g


def test_loops_lists_what_was_added() -> None:
    g = _square_graph()
    T = se3.make_pose(np.eye(3), [3.0, 0.0, 0.0])
    assert g.add_loop(0, 3, T, LOOP_INFO) == 0
    assert g.add_loop(3, 1, se3.inverse(T), LOOP_INFO, robust=False) == 1
    g.add_edge_obj(Edge(2, 0, se3.make_pose(np.eye(3), [20.0, 0.0, 0.0]), LOOP_INFO, kind="loop"))
    loops = g.loops
    assert [(lp.i, lp.j, lp.robust) for lp in loops] == [(0, 3, True), (3, 1, False), (2, 0, True)]
    assert isinstance(loops[0], LoopFactor)
    i, j, T_i_j, info, robust = loops[0]
    np.testing.assert_array_equal(T_i_j, T)
    np.testing.assert_array_equal(info, LOOP_INFO)
    loops.clear()  # a copy
    assert len(g.loops) == 3
    # Before any solve: residuals at the initial guesses; the robust=False loop always weighs 1.
    assert g.loop_residuals()[0] == pytest.approx(0.0, abs=1e-9)
    g.optimize()
    w = g.loop_weights()
    assert w.shape == (3,) and w[1] == 1.0 and w[2] < 1e-3  # 2 -> 0 is 22 m off: switched off


def test_a_graph_without_loops_reports_empty_arrays() -> None:
    g = _square_graph()
    assert g.loops == [] and g.loop_residuals().shape == (0,) and g.loop_weights().shape == (0,)


@pytest.mark.parametrize(
    "args, words",
    [
        ((0, 0, np.eye(4), LOOP_INFO), r"^add_loop: a loop needs two different keys, got 0 and 0$"),
        ((0, 7, np.eye(4), LOOP_INFO), r"^add_loop: loop 0 -> 7 refers to unknown key\(s\) \[7\]$"),
        ((-1, 2, np.eye(4), LOOP_INFO), r"^add_loop: key must be >= 0, got -1$"),
        ((0, 2.5, np.eye(4), LOOP_INFO), r"^add_loop: key must be an int, got float$"),
        (
            (0, 2, np.eye(3), LOOP_INFO),
            r"^add_loop: T_i_j of loop 0 -> 2: expected a \(4, 4\) pose",
        ),
        ((0, 2, 2 * np.eye(4), LOOP_INFO), r"^add_loop: T_i_j of loop 0 -> 2"),
        (
            (0, 2, np.eye(4), -LOOP_INFO),
            r"^add_loop: information of loop 0 -> 2: not positive definite",
        ),
        (
            (0, 2, np.eye(4), np.eye(5)),
            r"^add_loop: information of loop 0 -> 2: expected shape \(6, 6\)",
        ),
        ((0, 2, np.eye(4), np.full((6, 6), np.nan)), r"information of loop 0 -> 2: contains NaN"),
        (
            (0, 2, np.eye(4), np.triu(np.ones((6, 6)))),
            r"information of loop 0 -> 2: not symmetric$",
        ),
    ],
)
def test_bad_loops_are_one_line_errors_and_add_nothing(args: tuple, words: str) -> None:
    g = _square_graph()
    with pytest.raises(GeometryError, match=words) as err:
        g.add_loop(*args)
    assert "\n" not in str(err.value)
    assert g.loops == [] and g.loop_weights().shape == (0,)
    np.testing.assert_allclose(g.optimize()[3, :3, 3], [3.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(
    "kw, words",
    [
        (
            {"loop_kernel": "tukey"},
            "loop_kernel must be one of none, huber, cauchy, geman_mcclure, dcs",
        ),
        ({"loop_kernel_k": 0.0}, "loop_kernel_k must be finite and > 0, got 0.0"),
        ({"loop_kernel_k": float("nan")}, "loop_kernel_k must be finite and > 0, got nan"),
    ],
)
def test_bad_loop_options(kw: dict, words: str) -> None:
    with pytest.raises(GeometryError, match=words) as err:
        PoseGraph(**kw)
    assert "\n" not in str(err.value)


def test_config_keys() -> None:
    assert (BackendConfig.loop_kernel, BackendConfig.loop_kernel_k) == ("dcs", 30.0)
    cfg = load_config(None, ["backend.loop_kernel=geman_mcclure", "backend.loop_kernel_k=5"])
    assert (cfg.backend.loop_kernel, cfg.backend.loop_kernel_k) == ("geman_mcclure", 5.0)
    with pytest.raises(ConfigError, match=r"^config backend.loop_kernel_k: 0.0 must be > 0$"):
        load_config(None, ["backend.loop_kernel_k=0"])
    g = PoseGraph()
    assert (g.loop_kernel, g.loop_kernel_k) == ("dcs", 30.0)


# ---------------------------------------------------------------- g2o
def test_write_g2o_round_trips_through_gtsam(tmp_path: Path) -> None:
    truth, odom, edges, loops = circuit()
    out, graph = solve(odom, edges + loops + [false_loop()], "batch")
    path = graph.write_g2o(tmp_path / "graph.g2o")
    assert path == tmp_path / "graph.g2o" and [p.name for p in tmp_path.iterdir()] == ["graph.g2o"]
    text = path.read_text()
    assert text.count("VERTEX_SE3:QUAT") == len(odom)
    assert text.count("EDGE_SE3:QUAT") == len(edges) + len(loops) + 1
    read, values = gtsam.readG2o(str(path), True)
    assert values.size() == len(odom) and read.size() == len(edges) + len(loops) + 1
    # The vertices are the latest estimate, to writeG2o's 6 significant digits; the loop's
    # information comes back.
    np.testing.assert_allclose(values.atPose3(60).matrix(), out[60], rtol=1e-5, atol=1e-5)
    last = read.at(read.size() - 1)
    assert (last.keys()[0], last.keys()[1]) == FALSE_LOOP
    np.testing.assert_allclose(np.asarray(last.noiseModel().information()), LOOP_INFO, rtol=1e-6)


def test_write_g2o_errors(tmp_path: Path) -> None:
    with pytest.raises(GeometryError, match="no poses"):
        PoseGraph().write_g2o(tmp_path / "g.g2o")
    g = _square_graph()
    with pytest.raises(OutputError, match=r"cannot write the graph") as err:
        g.write_g2o(tmp_path / "missing" / "g.g2o")
    assert "\n" not in str(err.value)
    target = tmp_path / "g.g2o"
    target.write_text("keep")
    g.write_g2o(target)  # replaced whole
    assert target.read_text().startswith("VERTEX_SE3:QUAT 0 ")


# ---------------------------------------------------------------- the README example
def test_readme_loop_example_runs() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", readme, flags=re.S) if "add_loop(" in b]
    assert len(blocks) == 1
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)  # noqa: S102 - the README's own example
    poses, graph = scope["poses"], scope["graph"]
    assert poses.shape == (9, 4, 4)
    np.testing.assert_allclose(poses[8, :3, 3], poses[0, :3, 3], atol=1e-3)  # the octagon closed
    w = graph.loop_weights()
    assert w[0] == 1.0 and w[1] < 1e-3  # the true loop counts, the wrong one is off
