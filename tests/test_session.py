"""Maps that last: drives that come back through one simulated scene (start, direction, noise
seed, origin.txt), the saved session (round trip, refusals) and relocalisation of a new drive in
it (a fix on a revisiting drive, none in another scene)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.errors import ConfigError, OutputError
from caelo_graph.sim.synthetic import SyntheticSequence


def _scene_key(seq: SyntheticSequence) -> bytes:
    """Bytes of every object of the scene, in order."""
    parts = []
    for name, value in sorted(vars(seq.scene).items()):
        if isinstance(value, np.ndarray):
            parts.append(name.encode() + value.tobytes())
    return b"".join(parts)


@pytest.mark.parametrize("route", ["loop", "reverse"])
def test_two_drives_of_one_scene_meet_where_the_start_says(route: str) -> None:
    """Drive B starts 40 m along drive A's route (forward), or there heading the other way: the
    scene is the same object for object; B's origin (its frame 0 in the scene's frame) is the
    road's pose 40 m along A's route, heading the same way or the other; B's frames, put in A's
    frame through the origins, pass within 1.5 m of A's nearest frame."""
    a = SyntheticSequence(frames=120, seed=2, route=route)
    assert _scene_key(a) and np.allclose(a.origin_pose, np.eye(4), atol=1e-12)
    xy, yaw = a.path.at(np.array([40.0]))
    for direction, turn in (("forward", 0.0), ("backward", np.pi)):
        b = SyntheticSequence(frames=8, seed=2, route=route, start_m=40.0, direction=direction)
        assert _scene_key(b) == _scene_key(a)
        o = b.origin_pose
        np.testing.assert_allclose(o[:3, 3], [xy[0, 0], xy[0, 1], 0.0], atol=1e-9)
        heading = np.arctan2(o[1, 0], o[0, 0])
        assert abs((heading - yaw[0] - turn + np.pi) % (2 * np.pi) - np.pi) < 1e-9
        in_a = se3.inverse(a.origin_pose) @ b.origin_pose @ b.gt_poses
        gap = np.linalg.norm(in_a[:, None, :3, 3] - a.gt_poses[None, :, :3, 3], axis=2).min(axis=1)
        assert gap.max() < 1.5, gap
        assert np.allclose(b.gt_poses[0], np.eye(4), atol=1e-12)  # B's own frame: frame 0


def test_the_drive_seed_changes_the_noise_only() -> None:
    a = SyntheticSequence(frames=3, seed=1, route="loop")
    b = SyntheticSequence(frames=3, seed=1, route="loop", drive_seed=7)
    same = SyntheticSequence(frames=3, seed=1, route="loop", drive_seed=1)
    assert np.array_equal(a.gt_poses, b.gt_poses) and _scene_key(a) == _scene_key(b)
    assert not np.array_equal(a[2].points, b[2].points)
    assert np.array_equal(a[2].points, same[2].points)


def test_drives_the_scene_cannot_take_are_refused() -> None:
    with pytest.raises(ConfigError, match="route: loop or reverse"):
        SyntheticSequence(frames=3, route="open", start_m=10.0)
    with pytest.raises(ConfigError, match="route: loop or reverse"):
        SyntheticSequence(frames=3, route="open", direction="backward")
    with pytest.raises(ConfigError, match="direction"):
        SyntheticSequence(frames=3, route="loop", direction="sideways")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="start_m"):
        SyntheticSequence(frames=3, route="loop", start_m=-1.0)


def test_synth_writes_the_origin_of_a_drive_that_starts_elsewhere(tmp_path) -> None:
    """origin.txt is frame 0 in the scene's frame, in the camera frame as poses/SS.txt."""
    from caelo_graph.config import load_config
    from caelo_graph.io.kitti_export import KITTI_00_TR, write_kitti_sequence
    from caelo_graph.sim.synthetic import from_config

    syn = load_config(None, ["synthetic.frames=2", "synthetic.route=loop", "synthetic.start_m=25",
                             "synthetic.direction=backward"]).synthetic
    seq = from_config(syn)
    assert seq.start_m == 25.0 and seq.direction == "backward" and seq.drive_seed == seq.seed
    write_kitti_sequence(seq, tmp_path, "05")
    row = np.loadtxt(tmp_path / "sequences" / "05" / "origin.txt").reshape(3, 4)
    want = KITTI_00_TR @ seq.origin_pose @ np.linalg.inv(KITTI_00_TR)
    np.testing.assert_allclose(row, want[:3], rtol=0, atol=1e-9)
    assert np.linalg.norm(seq.origin_pose[:3, 3]) > 5.0  # not the identity: it starts elsewhere


# ------------------------------------------------------------------ saved sessions and relocalisation

MAP_FRAMES = list(range(0, 40, 8))  # drive A's keyframes: 5 keyframes over ~30 m


@pytest.fixture(scope="module")
def prior_map():
    """Drive A (the reverse route, seed 0): keyframes every 8 frames in the loop database, at
    their true poses; the session's entries at those poses (the map frame is A's frame 0)."""
    from caelo_graph.config import load_config
    from caelo_graph.loops.detector import LoopDetector
    from caelo_graph.loops.session import Session, entries_in_map
    from caelo_graph.pipeline import Odometry

    cfg = load_config(None, [])
    odo = Odometry(cfg)
    a = SyntheticSequence(frames=MAP_FRAMES[-1] + 1, seed=0, route="reverse")
    det = LoopDetector(cfg.loops, cfg.matching, cfg.registration, odo.describer)
    gt = a.gt_poses
    for k in MAP_FRAMES:
        fe = odo.front_end(a[k])
        det.add_keyframe(k, a[k], fe.keypoints, fe.descriptors, fe.eips, gt[k][:3, 3], 0.0, pose=gt[k])
    return cfg, odo, a, Session(entries_in_map(det.database, gt), {})


def _meta(cfg, sha: str = "a" * 64):
    from caelo_graph.loops.session import session_meta

    return session_meta(cfg, {"cae2d": sha, "cae3d": "b" * 64})


def test_a_saved_session_loads_back_entry_for_entry(prior_map, tmp_path) -> None:
    from caelo_graph.io.results import read_marker
    from caelo_graph.loops.session import load_session, save_session

    cfg, _, _, session = prior_map
    (tmp_path / "map.ply").write_text("ply\n")
    out = save_session(tmp_path / "s", session.entries, _meta(cfg), copies=[tmp_path / "map.ply", tmp_path / "no.g2o"])
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["database.npz", "map.ply",
                                                                                     "session.json"]
    assert read_marker(out)["state"] == "complete"
    back = load_session(out, _meta(cfg))
    assert len(back.entries) == len(session.entries) == len(MAP_FRAMES)
    for e, f in zip(session.entries, back.entries):
        assert e.index == f.index and e.stamp == f.stamp
        for name in ("keypoints", "descriptors", "eips", "context", "key", "pose", "position"):
            a, b = getattr(e, name), getattr(f, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name
    with pytest.raises(OutputError, match="--overwrite"):  # the results-folder rules: none unasked
        save_session(tmp_path / "s", session.entries, _meta(cfg))
    assert save_session(tmp_path / "s", session.entries[:2], _meta(cfg), overwrite=True) == out
    assert len(load_session(out).entries) == 2


def test_sessions_made_otherwise_are_refused_in_one_line(prior_map, tmp_path) -> None:
    import dataclasses as dc
    import json

    from caelo_graph.loops.session import SessionError, load_session, save_session

    cfg, _, _, session = prior_map
    out = save_session(tmp_path / "s", session.entries[:1], _meta(cfg))
    other_geometry = dc.replace(cfg, projection=dc.replace(cfg.projection, beams=32))
    other_context = dc.replace(cfg, loops=dc.replace(cfg.loops, sectors=30))
    for now, words in ((_meta(cfg, "c" * 64), "other cae2d weights"),
                       (_meta(other_geometry), "sensor geometry \\(projection.beams"),
                       (_meta(other_context), "sensor context \\(sectors")):
        with pytest.raises(SessionError, match=words) as err:
            load_session(out, now)
        assert "\n" not in str(err.value)
    meta = json.loads((out / "session.json").read_text())
    (out / "session.json").write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(SessionError, match="version 99"):
        load_session(out)
    (out / "session.json").write_text(json.dumps(meta))
    np.savez(out / "database.npz", index=np.array([object()], dtype=object))  # a pickle inside
    with pytest.raises(SessionError, match="cannot be read"):
        load_session(out)
    with pytest.raises(SessionError, match="no session.json"):
        load_session(tmp_path)


def _relocalise(prior_map, drive: SyntheticSequence, frames: list[int], **kw):
    from caelo_graph.loops.session import Relocaliser

    cfg, odo, _, session = prior_map
    rel = Relocaliser(session, cfg.loops, cfg.matching, cfg.registration, odo.describer, **kw)
    for f in frames:
        fe = odo.front_end(drive[f])
        rel.query(f, drive[f], fe.keypoints, fe.descriptors, fe.eips, drive.gt_poses[f])
        if rel.first_fix is not None:
            break
    return rel


@pytest.mark.parametrize("start_m, direction", [(13.0, "forward"), (22.0, "backward")])
@pytest.mark.parametrize("cheap", [False, True])
def test_a_drive_through_the_mapped_scene_is_fixed_in_the_map_frame(prior_map, start_m, direction, cheap) -> None:
    """Drive B starts between A's keyframes (other noise), either way round: its first keyframe
    is fixed, with B's frame in A's frame within 5 cm and 0.5 deg of the truth (the origins);
    the poses in the map frame follow. ``cheap``: as odom --prior-map queries (the best 448
    keypoints, 1,000 RANSAC iterations)."""
    from caelo_graph.backend.joint import keyframe_chain
    from caelo_graph.loops.prior_map import place

    cfg, _, a, session = prior_map
    b = SyntheticSequence(frames=9, seed=0, route="reverse", start_m=start_m, direction=direction, drive_seed=5)
    rel = _relocalise(prior_map, b, [0, 8], **({"query_keypoints": 448, "ransac_iterations": 1000} if cheap else {}))
    assert rel.first_fix == 0, rel.summary()
    assert rel.verifier.matching.max_iterations == (1000 if cheap else 10000)
    truth = se3.inverse(a.origin_pose) @ b.origin_pose  # B's frame 0 in A's frame
    err = se3.relative(truth, rel.T_map_o)
    assert np.linalg.norm(err[:3, 3]) < 0.05 and np.degrees(se3.rotation_angle(err[:3, :3])) < 0.5
    s = rel.summary()
    assert s["fixed"] and s["inter_session_loops"] == 1 and s["first_fix_frame"] == 0
    mapped, summary = place(session, rel, b.gt_poses, keyframe_chain(b.gt_poses), cfg.backend)
    np.testing.assert_allclose(mapped[:, :3, 3], (truth @ b.gt_poses)[:, :3, 3], atol=0.05)
    assert summary["loops_switched_off"] == 0 and summary["fixed"]


def test_a_drive_through_another_scene_is_never_fixed(prior_map) -> None:
    from caelo_graph.backend.joint import keyframe_chain
    from caelo_graph.loops.prior_map import place

    cfg, _, _, session = prior_map
    b = SyntheticSequence(frames=9, seed=1, route="reverse")
    rel = _relocalise(prior_map, b, [0, 8])
    s = rel.summary()
    assert not s["fixed"] and s["first_fix_frame"] is None and s["queries"] == 2
    assert sum(s["rejected"].values()) > 0  # candidates were verified, and refused
    assert place(session, rel, b.gt_poses, keyframe_chain(b.gt_poses), cfg.backend)[0] is None


def test_save_map_without_the_loop_database_is_one_line(tmp_path) -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "caelo_graph.cli", "odom", "--frames", "0:2", "--out",
                        str(tmp_path / "o"), "--save-map", str(tmp_path / "s"), "--no-progress"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and "add --loops" in r.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "s").exists()  # refused before the run


# ------------------------------------------------------------------ odom --prior-map and merge (CLI)

def _cli(tmp: Path, *argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "caelo_graph.cli", *argv], capture_output=True, text=True,
                          cwd=tmp, timeout=600, env=env)


def _drive(*sets: str) -> list[str]:
    out = ["--seq", "synthetic", "--map-voxel", "0", "--no-progress", "--set", "synthetic.route=reverse"]
    for s in sets:
        out += ["--set", s]
    return out


@pytest.fixture(scope="module")
def saved_map(tmp_path_factory):
    """Drive A through the CLI (24 frames of the reverse route, seed 0) saved as a session."""
    tmp = tmp_path_factory.mktemp("saved_map")
    r = _cli(tmp, "odom", *_drive("synthetic.frames=24"), "--loops", "--out", str(tmp / "a"),
             "--save-map", str(tmp / "map"))
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp


@pytest.mark.slow
def test_odom_prior_map_puts_a_revisiting_drive_in_the_map_frame(saved_map) -> None:
    """Drive B (backward from 10 m, other noise) is fixed within its first two keyframes; poses.txt
    is in A's frame (B's truth through the origins, within 0.15 m, frames before the fix too);
    metrics.json says so."""
    from caelo_graph.io.poses import read_poses

    tmp = saved_map
    r = _cli(tmp, "odom", *_drive("synthetic.frames=12", "synthetic.start_m=10", "synthetic.direction=backward",
                                  "synthetic.drive_seed=3"), "--out", str(tmp / "b"), "--prior-map", str(tmp / "map"))
    assert r.returncode == 0, r.stderr[-2000:]
    reloc = json.loads((tmp / "b" / "metrics.json").read_text())["relocalisation"]
    keyframes = [int(k) for k in (tmp / "b" / "keyframes.txt").read_text().split()]
    assert reloc["fixed"] and reloc["first_fix_frame"] in keyframes[:2] and reloc["inter_session_loops"] >= 1, reloc
    assert reloc["loops_switched_off"] == 0 and reloc["ms_per_query"] > 0 and isinstance(reloc["rejected"], dict)
    truth = _in_a(SyntheticSequence(frames=12, seed=0, route="reverse", start_m=10.0, direction="backward",
                                    drive_seed=3))
    gap = np.linalg.norm(np.asarray(read_poses(tmp / "b" / "poses.txt"))[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert gap.max() < 0.15, gap


def _in_a(b: SyntheticSequence) -> np.ndarray:
    """(N, 4, 4) drive b's true poses in drive A's frame (through the origins)."""
    a = SyntheticSequence(frames=2, seed=0, route="reverse")
    return se3.inverse(a.origin_pose) @ b.origin_pose @ b.gt_poses


@pytest.mark.slow
def test_merge_joins_two_sessions_into_one_that_loads(saved_map) -> None:
    """Session C (forward from 6 m, its own frame) merged into A's: one session with both
    databases, C's keyframes in A's frame within 0.15 m of the truth, loadable as --prior-map is."""
    from caelo_graph.loops.session import load_session

    tmp = saved_map
    r = _cli(tmp, "odom", *_drive("synthetic.frames=12", "synthetic.start_m=6", "synthetic.drive_seed=4"),
             "--out", str(tmp / "c"), "--loops", "--save-map", str(tmp / "map_c"))
    assert r.returncode == 0, r.stderr[-2000:]
    r = _cli(tmp, "merge", str(tmp / "map"), str(tmp / "map_c"), "--out", str(tmp / "ac"), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["inter_session_loops"] >= 1
    merged = load_session(tmp / "ac", _meta_of(tmp / "map"))
    first, second = load_session(tmp / "map"), load_session(tmp / "map_c")
    assert len(merged.entries) == len(first.entries) + len(second.entries)
    truth = _in_a(SyntheticSequence(frames=12, seed=0, route="reverse", start_m=6.0, drive_seed=4))
    top = max(x.index for x in first.entries)
    for e, f in zip(merged.entries[len(first.entries):], second.entries):
        assert e.index > top and np.linalg.norm(e.pose[:3, 3] - truth[f.index][:3, 3]) < 0.15


def _meta_of(folder: Path) -> dict:
    """The compatibility record a run with the saved config would have (what --prior-map checks)."""
    from caelo_graph.loops.session import read_meta

    m = read_meta(folder)
    return {k: m[k] for k in ("weights_sha256", "geometry", "context")}


@pytest.mark.slow
def test_odom_prior_map_of_another_scene_keeps_the_own_frame(saved_map) -> None:
    """A drive through another scene (seed 1): rc 0, a warning, fixed false, poses from identity."""
    from caelo_graph.io.poses import read_poses

    tmp = saved_map
    r = _cli(tmp, "odom", *_drive("synthetic.frames=10", "synthetic.seed=1"), "--out", str(tmp / "o"),
             "--prior-map", str(tmp / "map"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no keyframe" in r.stderr and "fixed: false" in r.stderr
    reloc = json.loads((tmp / "o" / "metrics.json").read_text())["relocalisation"]
    assert not reloc["fixed"] and reloc["first_fix_frame"] is None and reloc["inter_session_loops"] == 0
    assert reloc["queries"] >= 2 and sum(reloc["rejected"].values()) >= 1
    np.testing.assert_allclose(np.asarray(read_poses(tmp / "o" / "poses.txt"))[0], np.eye(4), atol=1e-6)


@pytest.mark.slow
def test_odom_prior_map_made_with_other_weights_is_refused_before_the_run(saved_map, tmp_path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(saved_map / "map", bad)
    meta = json.loads((bad / "session.json").read_text())
    meta["weights_sha256"]["cae2d"] = "0" * 64
    (bad / "session.json").write_text(json.dumps(meta))
    r = _cli(tmp_path, "odom", *_drive("synthetic.frames=4"), "--out", str(tmp_path / "o"), "--prior-map", str(bad))
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "other cae2d weights" in r.stderr and not (tmp_path / "o").exists()
    r = _cli(tmp_path, "merge", str(saved_map / "map"), str(bad), "--out", str(tmp_path / "m"))
    assert r.returncode != 0 and "merge" in r.stderr and "other cae2d weights" in r.stderr
    assert not (tmp_path / "m").exists()


@pytest.mark.slow
@pytest.mark.parametrize("flag", ["--out", "--save-map"])
def test_odom_never_writes_into_or_over_the_prior_map(saved_map, flag) -> None:
    """--out or --save-map naming the --prior-map session (even with --overwrite, which would
    otherwise replace an earlier caelo-graph result) is refused in one line before the run, and the
    session is left byte for byte."""
    tmp = saved_map
    before = {p.name: p.read_bytes() for p in (tmp / "map").iterdir() if p.is_file()}
    for target in (tmp / "map", tmp / "map" / "inner"):
        other = {"--out": ["--save-map", str(tmp / "never")], "--save-map": ["--out", str(tmp / "never")]}[flag]
        r = _cli(tmp, "odom", *_drive("synthetic.frames=4"), "--loops", flag, str(target), *other,
                 "--prior-map", str(tmp / "map"), "--overwrite")
        assert r.returncode != 0 and r.stderr.strip().count("\n") == 0, r.stderr
        assert str(tmp / "map") in r.stderr
    assert {p.name: p.read_bytes() for p in (tmp / "map").iterdir() if p.is_file()} == before
    assert not (tmp / "never").exists() and not (tmp / "map" / "inner").exists()
