"""Per-point time (units, origins, azimuth) and constant-velocity deskewing; real scans from
``../shared/data/real_sensors`` (Ouster OS1-64, Nebula VLP-16, Luminar bag) marked ``shared``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.frontend.deskew import (
    azimuth_time,
    deskew_points,
    scan_time,
    seconds_from_start,
    split_seconds,
)

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_sensors"


def _real(path: str) -> Path:
    p = REAL / path
    if not p.exists():
        pytest.skip(f"{p} not found (developer data)")
    return p


def _ring(n_beams: int = 16, n_cols: int = 900, clockwise: bool = False, start_deg: float = 0.0) -> np.ndarray:
    """Points of a spinning ring in firing order (beam by beam), 10 m away."""
    az = np.deg2rad(start_deg) + (-1 if clockwise else 1) * np.linspace(0, 2 * np.pi, n_cols, endpoint=False)
    el = np.deg2rad(np.linspace(-15, 15, n_beams))
    A, E = np.meshgrid(az, el)
    r = 10.0 + np.zeros_like(A)
    return np.stack([r * np.cos(E) * np.cos(A), r * np.cos(E) * np.sin(A), r * np.sin(E)], -1).reshape(-1, 3)


# -- units and origins --------------------------------------------------------------------------
@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6, 1e9])
def test_float_units_told_apart_by_span(scale: float) -> None:
    t = np.linspace(0.0, 0.1, 1000)
    np.testing.assert_allclose(seconds_from_start(t * scale), t, atol=1e-6)


def test_integer_fields_are_nanoseconds_and_absolute_stamps_lose_nothing() -> None:
    rel = np.arange(0, 100_000_000, 100_000, dtype=np.int64)  # 0 .. 0.1 s in ns
    np.testing.assert_allclose(seconds_from_start(rel.astype(np.uint32)), rel * 1e-9, atol=1e-7)
    epoch = 1_700_000_000_123_456_789 + rel  # absolute ns: float64 would lose ~256 ns
    np.testing.assert_allclose(seconds_from_start(epoch), rel * 1e-9, atol=1e-7)
    # a float epoch in seconds: taken from the earliest
    np.testing.assert_allclose(seconds_from_start(1.7e9 + rel * 1e-9), rel * 1e-9, atol=1e-6)


def test_relative_offsets_keep_their_origin_when_the_first_points_are_gone() -> None:
    t = np.linspace(0.0, 0.1, 1000)[50:]  # a driver's offsets, the first 50 points dropped (NaN)
    np.testing.assert_allclose(seconds_from_start(t), t, atol=1e-7)


def test_split_seconds_and_nanoseconds() -> None:
    sec = np.array([10, 10, 11, 11], np.uint32)
    nsec = np.array([950_000_000, 999_999_999, 0, 40_000_000], np.uint32)
    np.testing.assert_allclose(split_seconds(sec, nsec), [0.0, 0.049999999, 0.05, 0.09], atol=1e-7)


# -- azimuth time -------------------------------------------------------------------------------
@pytest.mark.parametrize("clockwise", [False, True])
@pytest.mark.parametrize("start_deg", [0.0, 137.0, -90.0])
def test_azimuth_time_finds_direction_and_start(clockwise: bool, start_deg: float) -> None:
    pts = _ring(clockwise=clockwise, start_deg=start_deg)
    t = azimuth_time(pts, 0.1)
    expected = np.tile(np.linspace(0, 0.1, 900, endpoint=False), 16)
    np.testing.assert_allclose(t, expected, atol=1e-6)


def test_azimuth_time_refuses_points_out_of_firing_order() -> None:
    pts = _ring()
    assert azimuth_time(pts[np.random.default_rng(0).permutation(len(pts))]) is None
    assert azimuth_time(pts[:400]) is None  # less than half a turn


# -- deskewing ----------------------------------------------------------------------------------
def test_deskew_matches_the_exponential_point_by_point() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3)) * 20
    t = rng.uniform(0, 0.1, 500).astype(np.float32)
    T = se3.exp(np.array([0.01, -0.02, 0.12, 1.6, 0.1, -0.05]))
    out = deskew_points(pts, t, T, 0.1, t_ref=0.05)
    xi = se3.log(T)
    ref = np.array([(se3.exp((float(ti) - 0.05) / 0.1 * xi) @ np.r_[p, 1.0])[:3] for p, ti in zip(pts, t)])
    np.testing.assert_allclose(out, ref, atol=1e-9)


def test_deskew_undoes_a_simulated_sweep() -> None:
    """A wall seen while the sensor drives at 20 m/s and turns: each point measured from its own
    pose; deskewed to mid-scan it lies where the mid-scan sensor sees it."""
    rng = np.random.default_rng(2)
    world = np.c_[rng.uniform(-20, 20, 2000), rng.uniform(-20, 20, 2000), rng.uniform(-1, 3, 2000)]
    t = np.sort(rng.uniform(0, 0.1, 2000))
    xi = np.array([0.0, 0.0, 0.15, 2.0, 0.0, 0.0])  # per 0.1 s: 2 m and 8.6 deg
    measured = np.array([(se3.inverse(se3.exp((ti - 0.05) / 0.1 * xi)) @ np.r_[p, 1])[:3] for p, ti in zip(world, t)])
    out = deskew_points(measured, t.astype(np.float32), se3.exp(xi), 0.1, t_ref=0.05)
    assert np.abs(measured - world).max() > 0.5  # the distortion is real
    np.testing.assert_allclose(out, world, atol=1e-5)


# -- real sensors -------------------------------------------------------------------------------
@pytest.mark.shared
@pytest.mark.parametrize("n", [0, 1, 2])
def test_ouster_azimuth_time_agrees_with_recorded_time(n: int) -> None:
    raw = np.fromfile(_real(f"newer_college_os1/raw_0{n}.bin"), np.float32).reshape(-1, 3).astype(np.float64)
    recorded = np.fromfile(_real(f"newer_college_os1/times_0{n}.bin"), np.float32)
    t = azimuth_time(raw, 0.1)
    assert t is not None
    err = np.abs(t - recorded)
    assert np.median(err) < 0.002 and np.mean(err < 0.005) > 0.9  # the turn read from the data
    # the same points read backwards: the turn's direction flips, times mirror
    back = azimuth_time(raw[::-1], 0.1)
    assert np.median(np.abs(back - (recorded.max() - recorded[::-1]))) < 0.002


@pytest.mark.shared
def test_ouster_scan_time_prefers_the_recorded_field() -> None:
    raw = np.fromfile(_real("newer_college_os1/raw_00.bin"), np.float32).reshape(-1, 3).astype(np.float64)
    recorded = np.fromfile(_real("newer_college_os1/times_00.bin"), np.float32)
    t, source = scan_time(raw, recorded)
    assert source == "field" and t is recorded
    assert scan_time(raw, None)[1] == "azimuth"


@pytest.mark.shared
def test_vlp16_time_stamp_read_as_nanoseconds_and_per_packet_offsets_refused() -> None:
    from caelo_graph.io.folders import read_scan

    path = _real("nebula_single_frames/vlp16.pcd")
    scan = read_scan(path, 0, 0.0, 0.0)
    assert scan.time is not None and len(scan.time) == len(scan.points)
    assert scan.time.min() == pytest.approx(2303e-9) and scan.time.max() == pytest.approx(1306368e-9)
    t, source = scan_time(scan.points, scan.time)
    assert source == "azimuth"  # 1.3 ms of per-packet offsets for a whole turn
    assert 0.095 < float(t.max()) <= 0.1


@pytest.mark.shared
def test_luminar_bag_time_from_seconds_and_nanoseconds() -> None:
    from caelo_graph.io.bags import BagSequence

    seq = BagSequence(_real("luminar_ros1/luminar.bag"))
    for scan in seq:
        assert scan.time is not None and scan.time.dtype == np.float32 and len(scan.time) == len(scan.points)
        assert float(scan.time.min()) == 0.0 and 0.05 < float(scan.time.max()) < 0.1  # a 10 Hz sensor
        assert len(np.unique(scan.time)) > 100  # the nanoseconds are read, not only the seconds


# -- the odometry's deskewer --------------------------------------------------------------------
def _swept_ring_scan(index: int, xi: np.ndarray):
    """A ring of walls measured over a 0.1 s turn while moving by ``Exp(xi)`` a scan."""
    from caelo_graph.types import Scan

    world = _ring(16, 900) * np.array([1.0, 1.5, 1.0])
    t = np.tile(np.linspace(0, 0.1, 900, endpoint=False), 16)
    pts = np.array([(se3.inverse(se3.exp((ti - 0.05) / 0.1 * xi)) @ np.r_[p, 1])[:3] for p, ti in zip(world, t)])
    return Scan(index, index / 10, pts, np.zeros(len(pts), np.float32), time=t.astype(np.float32)), world


def test_deskewer_modes_and_compensated_input() -> None:
    from caelo_graph.frontend.deskew import Deskewer

    xi = np.array([0, 0, 0.1, 1.5, 0, 0])
    scan, world = _swept_ring_scan(1, xi)
    assert Deskewer("auto", compensated=True).first_pass(1, scan, se3.exp(xi)) is scan
    assert Deskewer("off").first_pass(1, scan, se3.exp(xi)) is scan
    forced = Deskewer("on", compensated=True)
    forced.first_pass(0, scan, np.eye(4))
    out = forced.first_pass(1, scan, se3.exp(xi))  # "on" deskews KITTI-like input too
    assert forced.sources["field"] == 2 and forced.summary()["deskewed"]
    np.testing.assert_allclose(out.points, world, atol=2e-3)  # t_ref: the span's middle, 0.04994 s
    timeless = Deskewer("on")
    timeless.first_pass(1, dataclasses.replace(scan, time=None), se3.exp(xi))
    timeless.first_pass(2, dataclasses.replace(scan, time=None, points=scan.points[::-3][::-1][:5]), se3.exp(xi))
    assert timeless.sources == {"field": 0, "azimuth": 1, "none": 1}


def test_first_scan_decides_where_compensation_is_not_known(monkeypatch) -> None:
    """A plain list of scans (no ``motion_compensated``): scans without a time field turn
    deskewing off for the run, so the front ends run in parallel workers; scans with one are
    deskewed in order, one worker. Input known to be distorted: the azimuth time decides."""
    from caelo_graph.config import load_config
    from caelo_graph.frontend import parallel
    from caelo_graph.pipeline import Odometry

    xi = np.array([0, 0, 0.1, 1.5, 0, 0])
    timed = [_swept_ring_scan(i, xi)[0] for i in range(3)]
    workers: list[int] = []
    real = parallel.parallel_front_ends

    def spy(front_end, scans, n, threads, *args):
        workers.append(n)
        return real(front_end, scans, n, threads, *args)

    monkeypatch.setattr("caelo_graph.pipeline.parallel_front_ends", spy)
    cfg = load_config(None, ["model.frame_workers=2", "registration.enabled=false"])
    plain = Odometry(cfg)
    assert len(list(plain.register_frames(iter([dataclasses.replace(s, time=None) for s in timed])))) == 3
    assert workers == [2] and not plain.deskewer.enabled and plain.deskewer.summary()["untimed_input"]
    swept = Odometry(cfg)
    assert len(list(swept.register_frames(list(timed)))) == 3
    assert workers == [2, 1] and swept.deskewer.enabled and swept.deskewer.sources["field"] == 3
    # Input known to be distorted, no time field: the azimuth order says (shuffled: no time).
    order = np.random.default_rng(0).permutation(len(timed[0].points))
    shuffled = [dataclasses.replace(s, time=None, points=s.points[order]) for s in timed]
    for scans, untimed in ((shuffled, True), ([dataclasses.replace(s, time=None) for s in timed], False)):
        odo = Odometry(cfg, motion_compensated=False)
        assert len(list(odo.register_frames(scans))) == 3
        assert odo.deskewer.untimed is untimed and workers[-1] == (2 if untimed else 1)
    assert odo.deskewer.sources["azimuth"] == 3


def test_second_pass_swaps_the_motion_on_a_subset() -> None:
    """EIP-like subsets deskewed with a wrong motion first are redone with the right one: exactly
    with their points' times (the EIPs' path), to within the direction grid's cells without (the
    ground's path: a 1 deg cell spans 0.28 ms of the turn, <= ~6 mm at this 20 m/s and 69 deg/s)."""
    from caelo_graph.frontend.deskew import FRAME_GRID_BINS, Deskewer

    xi = np.array([0, 0, 0.12, 2.0, 0, 0])
    scan, world = _swept_ring_scan(1, xi)
    dsk = Deskewer("on")
    dsk.first_pass(0, scan, np.eye(4))
    first = dsk.first_pass(1, scan, se3.exp(0.5 * xi))  # a poor prediction
    subset = first.points[::7]
    assert np.abs(subset - world[::7]).max() > 0.2
    exact = dsk.second_pass(1, subset, se3.exp(xi), scan.time[::7])
    # t_ref is the span's middle, 0.04994 s: the world (at 0.05 s) lies 0.06 ms of motion away, ~2 mm
    np.testing.assert_allclose(exact, world[::7], atol=3e-3)
    right = Deskewer("on")
    right.first_pass(0, scan, np.eye(4))
    np.testing.assert_allclose(exact, right.first_pass(1, scan, se3.exp(xi)).points[::7], atol=1e-9)
    redone = dsk.second_pass(1, subset, se3.exp(xi))
    assert FRAME_GRID_BINS[0] == 360
    np.testing.assert_allclose(redone, world[::7], atol=6e-3)
    assert np.median(np.abs(redone - world[::7])) < 1e-3
    np.testing.assert_allclose(dsk.second_pass(1, subset, se3.exp(0.5 * xi)), subset, atol=1e-9)
    dsk.forget_before(2)
    assert dsk.second_pass(1, subset, se3.exp(xi)) is subset


# -- the map from deskewed scans ----------------------------------------------------------------
def test_map_of_a_distorted_drive_is_built_from_deskewed_scans() -> None:
    """Fused with their true poses, swept scans give a map off the instantaneous drive's map;
    deskewed with their steps (what a deskewed run passes), the map lies on it."""
    from types import SimpleNamespace

    from scipy.spatial import cKDTree

    from caelo_graph.runs.outputs import build_map, map_steps
    from caelo_graph.sim.synthetic import SyntheticSequence

    kw = dict(frames=4, seed=2, range_noise_m=0.0, speed_mps=20.0)
    swept, still = SyntheticSequence(sweep_s=0.1, **kw), SyntheticSequence(**kw)
    gt = swept.gt_poses
    assert map_steps(SimpleNamespace(poses=gt, deskew={"deskewed": False})) is None
    steps = map_steps(SimpleNamespace(poses=gt, deskew={"deskewed": True}))
    np.testing.assert_allclose(steps[2], se3.exp(0.5 * se3.log(se3.inverse(gt[1]) @ gt[3])), atol=1e-12)
    np.testing.assert_allclose(steps[0], se3.inverse(gt[0]) @ gt[1], atol=1e-12)
    np.testing.assert_allclose(steps[3], se3.inverse(gt[2]) @ gt[3], atol=1e-12)

    def centroids(seq, steps=None) -> np.ndarray:
        return build_map(seq, gt, 0.1, 80.0, steps=steps).centroids()[0]

    ref = cKDTree(centroids(still))
    raw = np.percentile(ref.query(centroids(swept))[0], 90)
    fixed = np.percentile(ref.query(centroids(swept, steps))[0], 90)
    assert fixed < 0.6 * raw, (raw, fixed)


# -- the edge refit with the motion it measured -------------------------------------------------
def test_refine_edges_refits_both_edges_with_the_measured_motion() -> None:
    """Three scans of a static ring of walls swept at 2 m and 6.9 deg a scan; the first pass
    deskews them with poor motions (none, half, 1.5 times), so the fitted edges are biased. Deskewed
    again with the motion each edge measured and refit, edge (1, 2) and the revised edge (0, 1)
    lie closer to the true step, and pose 1 follows the revised edge."""
    from types import SimpleNamespace

    from caelo_graph.config import load_config
    from caelo_graph.frontend.deskew import Deskewer
    from caelo_graph.frontend.matching import estimate_rigid
    from caelo_graph.types import Edge, Keypoints, Scan

    xi = np.array([0.0, 0.0, 0.12, 2.0, 0.1, 0.0])
    world = _ring(16, 900) * np.array([1.0, 1.5, 1.0])
    t = np.tile(np.linspace(0, 0.1, 900, endpoint=False), 16)
    dsk, window, sub = Deskewer("on"), {}, np.arange(0, len(world), 37)
    for f, guess in enumerate([np.eye(4), se3.exp(0.5 * xi), se3.exp(1.5 * xi)]):
        full = np.empty_like(world)
        for ti in np.unique(t):  # each column from the pose at its time
            col = t == ti
            full[col] = se3.transform_points(se3.inverse(se3.exp((f + (ti - 0.05) / 0.1) * xi)), world[col])
        dsk.first_pass(f, Scan(f, f / 10, full, np.zeros(len(full), np.float32), time=t.astype(np.float32)), guess)
        kp = dsk._kept[f][0][sub]  # the first pass's points
        window[f] = SimpleNamespace(keypoints=Keypoints(kp, np.zeros((len(kp), 2), np.int64), np.zeros(len(kp), np.float32)))
    pairs = np.stack([np.arange(len(sub))] * 2, axis=1)
    true = se3.exp(xi)

    def err(T: np.ndarray) -> float:
        return float(np.linalg.norm(se3.relative(true, T)[:3, 3]))

    def fitted(i: int) -> Edge:
        T = estimate_rigid(window[i + 1].keypoints.xyz, window[i].keypoints.xyz)
        return Edge(i, i + 1, T, np.eye(6), inlier_pairs=pairs)

    cfg = load_config(None).matching
    e01 = fitted(0)
    edges, poses = [], [np.eye(4)]
    e01_new = dsk.refine_edges(1, window, edges, poses, e01, cfg)
    assert err(e01_new.T_i_j) < 0.5 * err(e01.T_i_j) and err(e01.T_i_j) > 0.05, (err(e01.T_i_j), err(e01_new.T_i_j))
    edges.append(e01_new)
    poses.append(poses[0] @ e01_new.T_i_j)
    e12 = fitted(1)
    e12_new = dsk.refine_edges(2, window, edges, poses, e12, cfg)
    assert err(e12_new.T_i_j) < 0.5 * err(e12.T_i_j) and err(e12.T_i_j) > 0.05, (err(e12.T_i_j), err(e12_new.T_i_j))
    assert edges[-1] is not e01_new and err(edges[-1].T_i_j) < 0.1 * err(e01.T_i_j)
    np.testing.assert_allclose(poses[-1], edges[-1].T_i_j, atol=1e-9)
    assert dsk.summary()["refit_ms_per_frame_median"] > 0
    # frames without a first pass (deskewing off, no time) and failed edges are left as they are
    off = Deskewer("off")
    assert off.refine_edges(1, window, [], [np.eye(4)], e01, cfg) is e01
    failed = dataclasses.replace(e12, success=False)
    assert dsk.refine_edges(2, window, edges, poses, failed, cfg) is failed


@pytest.mark.shared
def test_ouster_deskewed_as_the_source_deskewed_it() -> None:
    """Newer College OS1-64: the raw points deskewed by us (recorded time, constant velocity at the
    source's own motion over the turn) lie within 5 cm (median) of the source's deskewed points,
    where the raw points lie 21-68 cm off; the azimuth time does nearly as well."""
    import importlib.util

    folder = _real("newer_college_os1")
    spec = importlib.util.spec_from_file_location("bench_deskew", Path(__file__).resolve().parents[1] / "scripts" / "bench_deskew.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.newer_college(str(folder))
    assert len(rows) == 3
    for row in rows:
        assert row["time"] == "field" and row["raw"][0] > 0.2, row
        assert row["ours"][0] < min(0.05, 0.25 * row["raw"][0]) and row["ours"][1] < 0.25 * row["raw"][1], row
        assert row["ours_azimuth"][0] < min(0.08, 0.35 * row["raw"][0]), row
