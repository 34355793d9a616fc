"""The odometry end to end with the shipped weights: the CLI on the bundled sample, its outputs,
eval agreeing with metrics.json, empty and duplicated scans, Ctrl-C, determinism, back ends."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.errors import ConfigError
from caelo_graph.evaluation import evaluate, evaluate_files
from caelo_graph.io.datasets import open_sequence, parse_frames
from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence
from caelo_graph.io.poses import read_kitti_poses
from caelo_graph.backend.trajectory import apply_backend
from caelo_graph.pipeline import Odometry, run

OUTPUTS = ("poses.txt", "poses_f2f.txt", "keyframes.txt", "config.yaml", "metrics.json", "trajectory.png")


def odom(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "caelo_graph.cli", "odom", "--no-progress", *args],
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("odom") / "run"
    res = odom("--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    return out


@pytest.mark.slow
def test_odom_on_bundled_sample_writes_everything(sample_run: Path) -> None:
    for name in OUTPUTS:
        assert (sample_run / name).is_file(), name
    assert not (sample_run.parent / "latest").exists()  # only default results/ folders get the link
    assert "kind: backward" in (sample_run / "config.yaml").read_text()
    poses = read_kitti_poses(sample_run / "poses.txt")
    assert len(poses) == 20 == len(read_kitti_poses(sample_run / "poses_f2f.txt"))
    kfs = [int(v) for v in (sample_run / "keyframes.txt").read_text().split()]
    assert kfs[0] == 0 and kfs[-1] == 19 and kfs == sorted(set(kfs))
    m = json.loads((sample_run / "metrics.json").read_text())
    assert m["frame_to_frame"]["pairs"] == 19
    # Real odometry on real scans: the consecutive pairs must be accurate.
    assert m["success_pct"] >= 90.0 and m["ate_m"] < 0.5, m


def test_eval_agrees_with_metrics_json(sample_run: Path) -> None:
    m = json.loads((sample_run / "metrics.json").read_text())
    e = evaluate_files([SAMPLE_ROOT / "poses" / "00.txt"], [sample_run / "poses.txt"]).to_dict()
    for key in ("ate_m", "rte_mean_m", "rre_mean_deg", "success_pct", "endpoint_drift_pct", "segments"):
        assert e[key] == pytest.approx(m[key], rel=1e-9, abs=1e-12), key


def test_default_backend_refines_the_sample(sample_run: Path) -> None:
    """The headline claim on real scans: the default back end (the backward update) at least
    halves the ATE of the frame-to-frame chain it refines (0.017 m against 0.108 m when written).
    A back end that silently handed the chain back would leave the two equal."""
    gt = SAMPLE_ROOT / "poses" / "00.txt"
    refined = evaluate_files([gt], [sample_run / "poses.txt"]).ate_m
    chain = evaluate_files([gt], [sample_run / "poses_f2f.txt"]).ate_m
    assert refined <= 0.5 * chain, (refined, chain)
    assert not np.allclose(read_kitti_poses(sample_run / "poses.txt"), read_kitti_poses(sample_run / "poses_f2f.txt"))


@pytest.mark.slow
def test_graph_backend_and_frames_slice(tmp_path: Path) -> None:
    """The default run above uses the backward update; this one the factor graph."""
    out = tmp_path / "graph"
    res = odom("--backend", "graph", "--frames", "0:6", "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    for name in OUTPUTS:
        assert (out / name).is_file()
    assert len(read_kitti_poses(out / "poses.txt")) == 6
    assert "backend:\n  kind: graph" in (out / "config.yaml").read_text().replace("\r", "")


def _tree_with_empty_and_duplicate(kitti_tree, tmp_path: Path) -> Path:
    """The sample's first 6 scans (calib.txt, no times or poses); frame 2 is empty and frame 4
    duplicates frame 3."""
    root = kitti_tree(tmp_path / "kitti", frames=6, times=False, poses=False)
    velo = sorted((root / "sequences" / "00" / "velodyne").iterdir())
    shutil.copy(velo[3], velo[4])  # frame 4 duplicates frame 3
    velo[2].with_suffix(".bin").write_bytes(b"")  # frame 2 is empty ...
    velo[2].unlink()  # ... instead of its real scan
    return root


@pytest.mark.slow
def test_empty_and_duplicated_scans_are_marked(kitti_tree, tmp_path: Path) -> None:
    root = _tree_with_empty_and_duplicate(kitti_tree, tmp_path)
    out = tmp_path / "run"
    res = odom("--kitti-root", str(root), "--seq", "00", "--backend", "graph", "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    flags = m["frame_to_frame"]["flags"]
    assert "empty" in flags["2"] and "duplicate" in flags["4"], flags
    assert 2 in m["frame_to_frame"]["failed_frames"] and 3 in m["frame_to_frame"]["failed_frames"]
    poses = read_kitti_poses(out / "poses.txt")
    assert len(poses) == 6 and np.isfinite(poses).all()
    # The duplicate pair is solved, and solved as no motion.
    rel = np.linalg.inv(poses[3]) @ poses[4]
    assert np.linalg.norm(rel[:3, 3]) < 0.05


def test_interrupt_keeps_the_frames_so_far() -> None:
    cfg = load_config()
    seq = open_sequence(None, cfg, frames=parse_frames("0:5"))

    def scans():
        for k, s in enumerate(seq):
            if k == 3:
                raise KeyboardInterrupt
            yield s

    res = run(scans(), cfg)
    assert res.interrupted and len(res.poses) == 3 and res.keyframes[-1] == 2


def test_same_input_and_seed_give_the_same_poses() -> None:
    cfg = load_config(None, ["matching.seed=5"])
    seq = KittiSequence(SAMPLE_ROOT, "00", frames=slice(0, 4))
    a = run(seq, cfg, backend="graph")
    b = run(seq, cfg, backend="graph")
    np.testing.assert_array_equal(a.poses, b.poses)
    assert [e.inlier_pairs.tolist() for e in a.edges] == [e.inlier_pairs.tolist() for e in b.edges]


@pytest.fixture(scope="module")
def synthetic_drive():
    """A 30-frame simulated HDL-64E drive (``--seq synthetic``, exact ground truth): the front end
    once, the default back end (backward) through ``run``, the factor graph on the same edges."""
    cfg = load_config(None, ["synthetic.frames=30"])
    assert cfg.backend.kind == "backward"
    seq = open_sequence("synthetic", cfg)
    res = run(seq, cfg, odometry=Odometry(cfg))
    graph = apply_backend("graph", res.poses_f2f, res.keyframes, res.edges,
                          {e.j: e for e in res.keyframe_edges}, cfg)
    return seq, res, graph


@pytest.mark.slow
def test_synthetic_drive_known_answer(synthetic_drive) -> None:
    """On the simulated HDL-64E the ground truth is exact: the chain must follow it."""
    seq, res, graph = synthetic_drive
    assert res.backend == "backward" and len(res.poses) == 30 and len(res.keyframes) >= 3
    assert evaluate(seq.gt_poses, res.poses_f2f).success_pct == 100.0
    for poses in (res.poses, graph):
        m = evaluate(seq.gt_poses, poses)
        assert m.success_pct == 100.0 and m.ate_m < 0.3, m


def test_synthetic_drive_backends_beat_the_chain(synthetic_drive) -> None:
    """The headline claim on a known answer: both refining back ends end clearly below the ATE of
    the frame-to-frame chain (about 0.6 of it at 30 frames, over drive and RANSAC seeds 0-3)."""
    seq, res, graph = synthetic_drive
    chain = evaluate(seq.gt_poses, res.poses_f2f).ate_m
    backward = evaluate(seq.gt_poses, res.poses).ate_m
    smoothed = evaluate(seq.gt_poses, graph).ate_m
    assert backward < 0.8 * chain and smoothed < 0.8 * chain, (backward, smoothed, chain)


@pytest.mark.slow
def test_match_command_writes_table3_json(tmp_path: Path) -> None:
    out = tmp_path / "match.json"
    res = subprocess.run([sys.executable, "-m", "caelo_graph.cli", "match", "--frames", "0:4", "--max-gap", "2",
                          "--json", str(out), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    d = json.loads(out.read_text())
    for key in ("pairs", "success_pct", "inlier_ratio_pct", "rte_mean_m", "rre_mean_deg", "iterations_mean"):
        assert key in d and key in d["per_gap"]["1"] and key in d["per_gap"]["2"]
    assert d["pairs"] == 5 and d["per_gap"]["1"]["pairs"] == 3 and d["success_pct"] == 100.0
    assert "gap" in res.stdout and "success%" in res.stdout


def test_consumed_edges_drop_their_inlier_pairs() -> None:
    """Memory stays flat: once a keyframe is decided, the edges before it keep no inlier pairs."""
    cfg = load_config(None, ["keyframes.max_gap=3", "keyframes.min_gap=1"])
    seq = KittiSequence(SAMPLE_ROOT, "00", frames=slice(0, 8))
    res = run(seq, cfg)
    last = res.keyframes[-2]  # finish() closes the final frame as a keyframe too
    assert last >= 3
    assert all(len(e.inlier_pairs) == 0 for e in res.edges[:last])
    assert all(e.success and e.inlier_ratio > 0.2 for e in res.edges)  # the figures stay
    assert res.f2f_stats()["inlier_ratio_pct"] > 20


@pytest.mark.slow
def test_frame_workers_give_the_serial_poses() -> None:
    """Front ends of two frames at once (threads) register exactly what the serial loop does,
    given the same torch thread count; the thread count is restored afterwards."""
    import torch

    from caelo_graph.frontend.parallel import frame_workers, torch_threads
    from caelo_graph.pipeline import Odometry

    cfg = load_config(None, ["model.threads=1", "keyframes.max_gap=3"])
    seq = KittiSequence(SAMPLE_ROOT, "00", frames=slice(0, 6))
    before = torch.get_num_threads()
    runs = []
    for workers in (1, 2):
        odo = Odometry(cfg)
        poses = list(odo.register_frames(seq, workers=workers))
        assert torch.get_num_threads() == before
        runs.append((np.stack(poses), odo.finish()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1].poses, runs[1][1].poses)
    assert runs[0][1].keyframes == runs[1][1].keyframes and len(runs[0][0]) == 6
    auto = load_config(None, [])
    assert frame_workers(auto) == (2 if (os.cpu_count() or 1) >= 2 else 1)
    assert torch_threads(auto, 2) == max(1, (os.cpu_count() or 1) // 2)
    assert frame_workers(dataclasses.replace(auto, model=dataclasses.replace(auto.model, device="cuda"))) == 1
    with pytest.raises(ConfigError, match="frame workers"):
        next(Odometry(cfg).register_frames(seq, workers=0))


# ---------------------------------------------------------------- faults inside a frame
FAULT_SETS = ["keyframes.max_gap=3", "keyframes.min_gap=1"]


@pytest.fixture(scope="module")
def sample_front_ends(sample_scans) -> dict:
    """The real front ends of sample scans 0-5, computed once: the fault tests below feed them
    through ``run`` (a front end depends on its scan alone) instead of computing them again."""
    odo = Odometry(load_config(None, FAULT_SETS))
    return {s.index: odo.front_end(s) for s in sample_scans[:6]}


def _run_cached(scans, front_ends: dict, sets: list[str] = (), setup=None):
    cfg = load_config(None, [*FAULT_SETS, *sets])
    odo = Odometry(cfg)
    odo.front_end = lambda scan: front_ends[scan.index]
    if setup is not None:
        setup(odo)
    return run(scans, cfg, odometry=odo, backend="none")


@pytest.fixture(scope="module")
def clean_fault_run(sample_scans, sample_front_ends):
    res = _run_cached(sample_scans[:6], sample_front_ends)
    assert res.error is None and not res.interrupted and res.keyframes == [0, 3, 5]
    return res


def test_a_refinement_that_raises_keeps_the_ransac_edges_and_flags_the_keyframe(
    sample_scans, sample_front_ends, clean_fault_run, monkeypatch
) -> None:
    """The second keyframe refinement raises (as a real drive's did: "T_i_j_init: rotation block
    is not orthonormal"): the run goes on, keyframe 5 keeps the composed RANSAC edges and is
    flagged; the other refinement is the clean run's."""
    from caelo_graph.errors import GeometryError
    from caelo_graph.frontend import icp

    real, calls = icp.refine_keyframe_edge, []

    def second_fails(*args, **kwargs):
        calls.append(kwargs["j"])
        if len(calls) == 2:
            raise GeometryError("refine_keyframe_edge: T_i_j_init: rotation block is not orthonormal")
        return real(*args, **kwargs)

    monkeypatch.setattr(icp, "refine_keyframe_edge", second_fails)
    res = _run_cached(sample_scans[:6], sample_front_ends)
    assert calls == [3, 5] and res.error is None and not res.interrupted and len(res.poses) == 6
    assert res.flags[5] == ["refinement_failed"] and res.rejected_refinements == [(3, 5)]
    assert [(e.i, e.j) for e in res.keyframe_edges] == [(0, 3)]
    np.testing.assert_array_equal(res.keyframe_edges[0].T_i_j, clean_fault_run.keyframe_edges[0].T_i_j)
    np.testing.assert_array_equal(res.poses_f2f, clean_fault_run.poses_f2f)
    # Keyframe 5 follows the refined keyframe 3 by the frame-to-frame chain.
    chain = res.poses[3] @ se3.relative(res.poses_f2f[3], res.poses_f2f[5])
    np.testing.assert_allclose(res.poses[5], chain, atol=1e-12)
    assert res.f2f_stats()["flags"]["5"] == ["refinement_failed"]


def _raise_in_matching(monkeypatch, frame: int) -> None:
    from caelo_graph.frontend import matching

    real = matching.match_frames

    def failing(i, j, *args, **kwargs):
        if j == frame:
            raise RuntimeError("boom\nsecond line")
        return real(i, j, *args, **kwargs)

    monkeypatch.setattr(matching, "match_frames", failing)


def _raise_in_selector(frame: int):
    def setup(odo: Odometry) -> None:
        real = odo.selector.push

        def push(edge):
            real(edge)  # the selector has taken the edge, the pose is chained: then it fails
            if edge.j == frame:
                raise RuntimeError("boom\nsecond line")

        odo.selector.push = push

    return setup


@pytest.mark.parametrize("where", ["matching", "after the pose is chained"])
def test_an_unexpected_error_in_frame_k_ends_the_run_with_the_frames_before_it(
    where, sample_scans, sample_front_ends, clean_fault_run, monkeypatch
) -> None:
    setup = None
    if where == "matching":
        _raise_in_matching(monkeypatch, 4)
    else:
        setup = _raise_in_selector(4)
    res = _run_cached(sample_scans[:6], sample_front_ends, setup=setup)
    assert res.error == "frame 4: RuntimeError: boom second line" and res.interrupted
    assert len(res.poses) == 4 and len(res.edges) == 3 and res.keyframes == [0, 3]
    np.testing.assert_array_equal(res.poses_f2f, clean_fault_run.poses_f2f[:4])
    np.testing.assert_array_equal(res.keyframe_edges[0].T_i_j, clean_fault_run.keyframe_edges[0].T_i_j)
    assert all(j < 4 for j in res.flags) and res.f2f_stats()["error"] == res.error


def test_an_error_before_the_first_frame_is_raised(sample_scans, sample_front_ends) -> None:
    def setup(odo: Odometry) -> None:
        odo.front_end = lambda scan: (_ for _ in ()).throw(RuntimeError("no model"))

    with pytest.raises(RuntimeError, match="no model"):
        _run_cached(sample_scans[:2], sample_front_ends, setup=setup)


def test_ctrl_c_inside_a_keyframe_refinement_undoes_that_frame(
    sample_scans, sample_front_ends, clean_fault_run, monkeypatch
) -> None:
    """KeyboardInterrupt while keyframe 3 is refined (frame 3 half done): frame 3 is undone, the
    result covers frames 0-2 with frame 2 as the last keyframe, as a stop after frame 2 would."""
    from caelo_graph.frontend import icp

    real = icp.refine_keyframe_edge

    def interrupted(*args, **kwargs):
        if kwargs["j"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(icp, "refine_keyframe_edge", interrupted)
    res = _run_cached(sample_scans[:6], sample_front_ends)
    assert res.interrupted and res.error is None and len(res.poses) == 3
    assert res.keyframes == [0, 2] and [(e.i, e.j) for e in res.keyframe_edges] == [(0, 2)]
    np.testing.assert_array_equal(res.poses_f2f, clean_fault_run.poses_f2f[:3])


def test_a_drifted_rotation_does_not_enter_the_chain(sample_scans, sample_front_ends, monkeypatch) -> None:
    """RANSAC steps off orthonormal by ~1e-8: the chained poses are re-orthonormalised."""
    from caelo_graph.frontend import matching

    real = matching.match_frames
    S = np.array([[1.0, 0.3, -0.2], [0.3, -0.5, 0.1], [-0.2, 0.1, 0.7]])

    def drifted(*args, **kwargs):
        e = real(*args, **kwargs)
        T = e.T_i_j.copy()
        T[:3, :3] = T[:3, :3] @ (np.eye(3) + 1e-8 * S)
        return dataclasses.replace(e, T_i_j=T)

    monkeypatch.setattr(matching, "match_frames", drifted)
    res = _run_cached(sample_scans[:6], sample_front_ends)
    assert all(se3.orthonormality_error(e.T_i_j[:3, :3]) > 1e-9 for e in res.edges)
    assert all(se3.orthonormality_error(T[:3, :3]) <= se3.ORTHONORMAL_TOL for T in res.poses_f2f)


def test_odom_writes_the_frames_before_an_unexpected_error(tmp_path: Path, monkeypatch, capsys) -> None:
    """The command: an error in frame 4 of 6 -> poses of frames 0-3 written, exit code 1, the
    error named on one line."""
    from caelo_graph.cli import main

    _raise_in_matching(monkeypatch, 4)
    out = tmp_path / "run"
    rc = main(["odom", "--frames", "0:6", "--map-voxel", "0", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1, err
    lines = [ln for ln in err.splitlines() if ln.startswith("caelo-graph odom: error:")]
    assert lines == [f"caelo-graph odom: error: frame 4: RuntimeError: boom second line; wrote the 4 frames "
                     f"before it to {out}"], err
    assert len(read_kitti_poses(out / "poses.txt")) == 4
    m = json.loads((out / "metrics.json").read_text())
    assert m["frame_to_frame"]["error"] == "frame 4: RuntimeError: boom second line"
    assert m["frame_to_frame"]["interrupted"] is True


# ---------------------------------------------------------------- the library API
@pytest.mark.slow
def test_register_frame_takes_numpy_arrays_as_kiss_icp_does(sample_scans) -> None:
    """(N, 4) x, y, z, intensity and (N, 3) arrays give the poses a Scan gives, bit for bit;
    per-point timestamps are a Scan's time (the scan is deskewed with them: the poses of a Scan
    with that time, bit for bit, and a small correction of the step); a wrong shape is a
    GeometryError."""
    import dataclasses

    from caelo_graph.errors import GeometryError

    cfg = load_config()
    scans = sample_scans[:2]
    by_scan, by_xyzi, by_xyz, by_timed = Odometry(cfg), Odometry(cfg), Odometry(cfg), Odometry(cfg)
    for k, s in enumerate(scans):
        expected = by_scan.register_frame(s)
        np.testing.assert_array_equal(by_xyzi.register_frame(np.c_[s.points, s.intensity]), expected)
        times = np.linspace(0.0, 0.1, len(s.points))
        # (an array's scan is stamped index / 10 s: the deskewing's scan period comes from stamps)
        timed = by_timed.register_frame(dataclasses.replace(s, index=k, stamp=k / 10.0,
                                                            time=times.astype(np.float32)))
        np.testing.assert_array_equal(by_xyz.register_frame(s.points, timestamps=times), timed)
    assert np.linalg.norm(by_scan.poses[1][:3, 3]) > 0.5  # a real step
    assert by_xyz.deskewer.summary()["deskewed"] and not by_scan.deskewer.summary()["deskewed"]
    step = se3.relative(by_scan.poses[1], by_xyz.poses[1])
    assert 0 < np.linalg.norm(step[:3, 3]) < 0.01  # deskewed: a correction, and a small one
    with pytest.raises(GeometryError, match=r"\(N, 3\) or \(N, 4\)"):
        by_xyz.register_frame(np.zeros((10, 2)))
    with pytest.raises(GeometryError, match="one per point"):
        by_xyz.register_frame(scans[0].points, timestamps=np.zeros(3))
    assert len(by_xyz.poses) == 2  # a refused frame is not registered


def test_the_front_ends_ground_comes_from_the_config(sample_scans) -> None:
    """registration.ground_z_max_m bounds the ground points handed to ICP (z in the LiDAR frame)."""
    scan = sample_scans[0]
    low = Odometry(load_config()).front_end(scan).ground
    high = Odometry(load_config(None, ["registration.ground_z_max_m=-0.5"])).front_end(scan).ground
    assert len(low) > 100 and low[:, 2].max() < -1.2
    assert len(high) > len(low) and high[:, 2].max() > -1.2


GOLDEN = Path(__file__).parent / "data"


@pytest.mark.parametrize("encoder", ["", "table2"])
def test_the_sample_gives_the_poses_it_gave_before_the_package_was_regrouped(tmp_path: Path, encoder: str) -> None:
    """``odom --frames 0:20`` on the bundled sample, default config: the poses and keyframes the
    package wrote before its modules were regrouped into wings and split (files written then by
    the same command). Regrouping, splitting and new features off by default must leave them as
    they were; a change that moves them on purpose regenerates the files and says why.

    ``table2``: with ``--set model.cae3d=cae3d.pt`` (the Table 2 3D encoder), the files written
    before the distilled encoder became the default; the default's files were written by the
    command when it did (its descriptors differ from the Table 2 encoder's by ~1 % of their
    variance: the poses move by up to 8 mm), and again when the CPU default ran the 2D CAE's
    response layer and the distilled encoder in numpy instead of torch (the same maps within
    float32 tolerance: the poses moved by 0.2 mm; the Table 2 files by 1e-9 m)."""
    from caelo_graph import cli

    out = tmp_path / "run"
    sets = ["--set", "model.cae3d=cae3d.pt"] if encoder else []
    assert cli.main(["odom", "--no-progress", "--frames", "0:20", "--map-voxel", "0", *sets, "--out", str(out)]) == 0
    tag = f"_{encoder}" if encoder else ""
    want = read_kitti_poses(GOLDEN / f"sample_00_frames_0_20{tag}_poses.txt")
    got = read_kitti_poses(out / "poses.txt")
    assert got.shape == want.shape == (20, 4, 4)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert (out / "keyframes.txt").read_text() == (GOLDEN / f"sample_00_frames_0_20{tag}_keyframes.txt").read_text()
