"""Loop closure (caelo_graph.loops.detector, odom --loops): the place context and its yaw, verification of
real revisits at any heading, refusal of wrong candidates, the database's size, the CLI outputs."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.loops.context import align_contexts, other_shift, polar_context, ring_key, yaw_of_shift, yaw_pose
from caelo_graph.loops.database import KeyframeEntry, WindowFrame
from caelo_graph.loops.detector import LoopDetector
from caelo_graph.loops.verification import loop_information
from caelo_graph.types import Scan

SECTOR_DEG = 6.0  # the default 60 sectors


def yawed(scan: Scan, deg: float, index: int, stamp: float) -> Scan:
    """The scan seen by a sensor yawed by ``deg`` at the same place: ``T_scan_new = Rz(deg)``."""
    R = se3.inverse(yaw_pose(np.radians(deg)))[:3, :3]
    return Scan(index, stamp, scan.points @ R.T, scan.intensity)


@pytest.mark.parametrize("deg", [0.0, 30.0, 90.0, 180.0, -120.0])
def test_context_column_shift_gives_the_yaw(sample_scan, deg: float) -> None:
    ref = polar_context(sample_scan.points, 20, 60, 80.0, 1.73)
    query = polar_context(yawed(sample_scan, deg, 1, 0.0).points, 20, 60, 80.0, 1.73)
    dist, shift = align_contexts(query, ref)
    err = (yaw_of_shift(shift, 60) - np.radians(deg) + np.pi) % (2 * np.pi) - np.pi
    assert abs(np.degrees(err)) <= SECTOR_DEG
    assert dist < 0.1  # the same scan: only the binning of the rotated points differs
    assert np.allclose(ring_key(query), ring_key(ref), atol=0.05)


def test_the_second_yaw_hypothesis_is_the_best_shift_90_deg_away() -> None:
    """A context symmetric under a half turn (a straight street seen either way): the second
    hypothesis from the best shift is the half turn; it is never within 90 deg of the first."""
    rng = np.random.default_rng(2)
    half = rng.uniform(0.0, 3.0, size=(20, 30)).astype(np.float32)
    ctx = np.concatenate([half, half], axis=1)
    query = np.roll(ctx, -7, axis=1) + rng.uniform(0, 0.01, size=ctx.shape).astype(np.float32)
    _, best = align_contexts(query, ctx)
    second = other_shift(query, ctx, best)
    assert abs(((second - best) % 60) - 30) <= 1  # the half turn, 180 +- 6 deg
    for shift in range(60):
        apart = abs(((other_shift(query, ctx, shift) - shift + 30) % 60) - 30) * 6.0
        assert apart >= 90.0


def test_context_of_nothing_is_empty() -> None:
    ctx = polar_context(np.zeros((0, 3)), 20, 60, 80.0, 1.73)
    assert ctx.shape == (20, 60) and not ctx.any()
    assert align_contexts(ctx, ctx)[0] == 1.0  # no columns in common: as far as it gets


@pytest.fixture(scope="module")
def front_ends(sample_scans):
    from caelo_graph.pipeline import Odometry

    odo = Odometry(load_config(None, []))
    return odo, {i: odo.front_end(sample_scans[i]) for i in (0, 3)}


def detector(odo, **loops) -> LoopDetector:
    cfg = load_config(None, [])
    lc = dataclasses.replace(cfg.loops, skip_recent_s=0.0, **loops)
    return LoopDetector(lc, cfg.matching, cfg.registration, odo.describer)


def revisit(odo, fe, scans, deg: float, **loops):
    """Keyframe 0 = sample scan 0; the query = sample scan 3 (3 m on) seen yawed by ``deg``."""
    det = detector(odo, **loops)
    a, b = scans[0], yawed(scans[3], deg, 1, 100.0)
    det.add_keyframe(0, a, fe[0].keypoints, fe[0].descriptors, fe[0].eips, np.zeros(3), 0.0)
    fb = odo.front_end(b)
    found = det.add_keyframe(1, b, fb.keypoints, fb.descriptors, fb.eips, np.zeros(3), 500.0)
    return det, found


@pytest.mark.parametrize("deg", [0.0, 180.0, 100.0])
def test_revisit_is_verified_at_any_heading(front_ends, sample_scans, sample_seq, deg: float) -> None:
    odo, fe = front_ends
    det, found = revisit(odo, fe, sample_scans, deg)
    assert len(found) == 1 and found[0].accepted, found
    c = found[0]
    assert c.redescribed == (abs(deg) > det.cfg.redescribe_above_deg)
    truth = se3.relative(sample_seq.gt_poses[0], sample_seq.gt_poses[3]) @ yaw_pose(np.radians(deg))
    err = se3.relative(truth, c.edge.T_i_j)
    assert np.degrees(se3.rotation_angle(err[:3, :3])) < 0.5
    assert np.linalg.norm(err[:3, 3]) < 0.2
    assert (c.edge.i, c.edge.j, c.edge.kind) == (0, 1, "loop")
    # The database keeps <= 100 KB a keyframe (loops.database_budget_bytes).
    assert det.stats.database_bytes / len(det.database) <= 100_000


def test_a_crossing_heading_needs_the_second_description(front_ends, sample_scans) -> None:
    """At 90 deg the descriptors of the two scans share no axes: without the second description
    RANSAC finds too few inliers (at 180 deg this street's symmetry still lets it through)."""
    odo, fe = front_ends
    _, found = revisit(odo, fe, sample_scans, 90.0, redescribe_above_deg=180.0)
    assert len(found) == 1 and not found[0].accepted and not found[0].redescribed


def test_a_different_place_is_refused(front_ends, sample_scans) -> None:
    """A synthetic street against a KITTI scan, forced through retrieval: verification refuses."""
    from caelo_graph.sim.synthetic import SyntheticSequence

    odo, fe = front_ends
    det = detector(odo, max_context_distance=1.0, prior_radius_m=1e6)
    det.add_keyframe(0, sample_scans[0], fe[0].keypoints, fe[0].descriptors, fe[0].eips, np.zeros(3), 0.0)
    syn = SyntheticSequence(frames=40, seed=3)
    for k in (10, 39):
        scan = dataclasses.replace(syn[k], index=k, stamp=100.0 + k)
        f = odo.front_end(scan)
        det.add_keyframe(k, scan, f.keypoints, f.descriptors, f.eips, np.zeros(3), 0.0)
    tried = [c for c in det.closures if c.match == 0]
    assert len(tried) == 2 and not any(c.accepted for c in tried)


# ---------------------------------------------------------------- each acceptance gate alone
# A real revisit (KITTI 00 sample scans 0 and 3, 3 m apart, the same heading) verifies at the
# defaults. Each gate's test moves that one threshold just past the value this pair measured: the
# pair then passes every gate but that one, so the gate alone decides (and a gate loosened or
# removed lets the pair through). One yaw hypothesis, so that RANSAC runs once.


def verify_revisit(odo, fe, scans, registration: dict | None = None, **loops):
    """The one closure of sample scan 3 (the query) against sample scan 0 (the database), with
    ``loops`` / ``registration`` overrides on the defaults."""
    cfg = load_config(None, [])
    lc = dataclasses.replace(cfg.loops, skip_recent_s=0.0, second_yaw=False, **loops)
    rc = dataclasses.replace(cfg.registration, **(registration or {}))
    det = LoopDetector(lc, cfg.matching, rc, odo.describer)
    det.add_keyframe(0, scans[0], fe[0].keypoints, fe[0].descriptors, fe[0].eips, np.zeros(3), 0.0)
    query = dataclasses.replace(scans[3], index=1, stamp=100.0)
    found = det.add_keyframe(1, query, fe[3].keypoints, fe[3].descriptors, fe[3].eips, np.zeros(3), 500.0)
    assert len(found) == 1, found
    return found[0]


@pytest.fixture(scope="module")
def measured(front_ends, sample_scans):
    """The revisit at the defaults: accepted, with its inliers, overlap and RMS."""
    odo, fe = front_ends
    c = verify_revisit(odo, fe, sample_scans)
    assert c.accepted and c.reason == "accepted", c
    cfg = load_config(None, []).loops
    assert c.inliers >= cfg.min_inliers and c.overlap >= cfg.min_overlap and c.rms_m <= cfg.max_rms_m
    return c


def test_the_inlier_gate_alone(front_ends, sample_scans, measured) -> None:
    """RANSAC's inliers n: ``min_inliers = n`` accepts, ``n + 1`` refuses for "inliers" (a gate at
    half its value, or one off, would accept)."""
    odo, fe = front_ends
    n = measured.inliers
    at = verify_revisit(odo, fe, sample_scans, min_inliers=n)
    assert at.accepted and at.inliers == n
    above = verify_revisit(odo, fe, sample_scans, min_inliers=n + 1)
    assert not above.accepted and above.reason == "inliers" and above.inliers == n and above.edge is None


def test_the_overlap_gate_alone(front_ends, sample_scans, measured) -> None:
    odo, fe = front_ends
    assert verify_revisit(odo, fe, sample_scans, min_overlap=measured.overlap).accepted
    c = verify_revisit(odo, fe, sample_scans, min_overlap=measured.overlap + 1e-6)
    assert not c.accepted and c.reason == "overlap" and c.edge is None
    assert (c.inliers, c.overlap, c.rms_m) == (measured.inliers, measured.overlap, measured.rms_m)


def test_the_rms_gate_alone(front_ends, sample_scans, measured) -> None:
    odo, fe = front_ends
    assert verify_revisit(odo, fe, sample_scans, max_rms_m=measured.rms_m).accepted
    c = verify_revisit(odo, fe, sample_scans, max_rms_m=measured.rms_m - 1e-6)
    assert not c.accepted and c.reason == "rms" and c.edge is None
    assert (c.inliers, c.overlap, c.rms_m) == (measured.inliers, measured.overlap, measured.rms_m)


@pytest.mark.parametrize("bound", ["max_correction_deg", "max_correction_m"])
def test_the_icp_correction_gate_alone(front_ends, sample_scans, measured, bound: str) -> None:
    """ICP always moves the RANSAC estimate a little: with either correction bound (rotation or
    translation) at 1e-9 the same fit, which passes every other gate, is refused for
    "icp_correction"."""
    odo, fe = front_ends
    c = verify_revisit(odo, fe, sample_scans, registration={bound: 1e-9})
    assert not c.accepted and c.reason == "icp_correction" and c.edge is None
    assert (c.inliers, c.overlap, c.rms_m) == (measured.inliers, measured.overlap, measured.rms_m)


def test_the_second_yaw_hypothesis_verifies_a_street_seen_the_other_way(front_ends) -> None:
    """The reverse drive (seed 0): frame 120 on the way out, frame 632 on the way back 4.4 m away
    in the opposite lane, heading the other way (180 deg). The facades on both sides fool the
    context: its best shift says 6 deg, RANSAC fails there; the best shift >= 90 deg from it is
    the half turn, at which the pair verifies with the true pose. Without the second hypothesis
    the pair is refused. (The distance gate is widened: the pair is near its 4.5 m default.)"""
    from caelo_graph.sim.synthetic import SyntheticSequence

    odo, _ = front_ends
    seq = SyntheticSequence(frames=900, seed=0, route="reverse")
    gt = seq.gt_poses
    a, b = 120, 632
    truth = se3.relative(gt[a], gt[b])
    assert 4.0 < np.linalg.norm(truth[:3, 3]) < 4.5
    assert np.degrees(se3.rotation_angle(truth[:3, :3])) > 175.0
    scan_a, scan_b = seq[a], dataclasses.replace(seq[b], stamp=100.0)
    fa, fb = odo.front_end(scan_a), odo.front_end(scan_b)
    results = {}
    for second in (True, False):
        det = detector(odo, second_yaw=second, max_distance_m=6.0)
        det.add_keyframe(a, scan_a, fa.keypoints, fa.descriptors, fa.eips, gt[a][:3, 3], 0.0)
        found = det.add_keyframe(b, scan_b, fb.keypoints, fb.descriptors, fb.eips, gt[b][:3, 3], 500.0)
        assert len(found) == 1, found
        results[second] = found[0]
        ctx_q, ctx_db = det.context_of(scan_b, fb.eips), det.database[0].context
    _, best = align_contexts(ctx_q, ctx_db)
    assert abs(np.degrees(yaw_of_shift(best, 60))) <= 30.0  # the context's first hypothesis is wrong
    without = results[False]
    assert not without.accepted and without.reason == "inliers" and without.inliers < 30
    c = results[True]
    assert c.accepted and c.redescribed and abs(abs(c.yaw_deg) - 180.0) <= SECTOR_DEG, c
    err = se3.relative(truth, c.edge.T_i_j)
    assert np.degrees(se3.rotation_angle(err[:3, :3])) < 0.5 and np.linalg.norm(err[:3, 3]) < 0.1


def _pass(odo, det, scans, gt, frames: list[int], offset: int, stamp0: float) -> list:
    """Feed sample scans ``frames`` as one keyframe (the last) with the others as its window,
    frame indices ``offset + n``, poses from ground truth; returns the keyframe's closures."""
    *window, k = frames
    wf = [WindowFrame(offset + i, stamp0 + 0.1 * i, se3.relative(gt[k], gt[i]), odo.front_end(scans[i]).eips)
          for i in window]
    fk = odo.front_end(dataclasses.replace(scans[k], index=offset + k, stamp=stamp0 + 0.1 * k))
    return det.add_keyframe(offset + k, dataclasses.replace(scans[k], index=offset + k, stamp=stamp0 + 0.1 * k),
                            fk.keypoints, fk.descriptors, fk.eips, gt[k][:3, 3], 0.0, window=wf)


def test_a_pair_a_few_metres_apart_is_re_anchored_on_the_nearest_scans(front_ends, sample_scans, sample_seq) -> None:
    """The database holds scan 0; the second pass's keyframe is scan 6 (~5 m on, beyond a 3 m
    distance gate) with scans 1, 3, 5 in its window. The verified pair is re-anchored on the
    window scan nearest scan 0 (scan 1), with the right pose; without a window it is refused."""
    odo, fe = front_ends
    gt = sample_seq.gt_poses
    assert np.linalg.norm(gt[6, :3, 3] - gt[0, :3, 3]) > 3.0
    det = detector(odo, max_distance_m=3.0)
    det.add_keyframe(0, sample_scans[0], fe[0].keypoints, fe[0].descriptors, fe[0].eips, gt[0][:3, 3], 0.0)
    found = _pass(odo, det, sample_scans, gt, [1, 3, 5, 6], 100, 100.0)
    direct = [c for c in found if not c.anchored]
    assert len(direct) == 1 and direct[0].reason == "distance" and direct[0].edge is None
    anchored = [c for c in found if c.accepted]
    assert len(anchored) == 1 and anchored[0].anchored, [(c.query, c.match, c.reason) for c in found]
    c = anchored[0]
    assert (c.match, c.query, c.keyframe) == (0, 101, 106) and (c.edge.i, c.edge.j) == (0, 101)
    err = se3.relative(se3.relative(gt[0], gt[1]), c.edge.T_i_j)
    assert np.degrees(se3.rotation_angle(err[:3, :3])) < 0.5 and np.linalg.norm(err[:3, 3]) < 0.1
    # Without a window there is nothing nearer to anchor on: the pair stays refused.
    det = detector(odo, max_distance_m=3.0)
    det.add_keyframe(0, sample_scans[0], fe[0].keypoints, fe[0].descriptors, fe[0].eips, gt[0][:3, 3], 0.0)
    f6 = odo.front_end(sample_scans[6])
    found = det.add_keyframe(106, dataclasses.replace(sample_scans[6], index=106, stamp=100.6), f6.keypoints,
                             f6.descriptors, f6.eips, gt[6][:3, 3], 0.0)
    assert len(found) == 1 and not found[0].accepted and found[0].reason == "distance"


@pytest.mark.slow
def test_satellites_reach_the_frames_between_keyframes(front_ends, sample_scans, sample_seq) -> None:
    """First pass: keyframes 0 and 8, frames 1-7 between them; keyframe 8's entry keeps one
    satellite (frame 4, its EIPs and pose) and stays within the size bound. Second pass: keyframe
    scan 5 with scan 3 in its window: a loop joins the satellite, frame 4, to its nearest scan.
    (KITTI's scans hold more EIPs than the synthetic drives': at the 100 KB budget this satellite
    would be thinned to 1 m voxels, too coarse for the RMS gate, so the budget is raised here.)"""
    odo, fe = front_ends
    gt = sample_seq.gt_poses
    det = detector(odo, database_budget_bytes=150_000)
    det.add_keyframe(0, sample_scans[0], fe[0].keypoints, fe[0].descriptors, fe[0].eips, gt[0][:3, 3], 0.0)
    _pass(odo, det, sample_scans, gt, list(range(1, 9)), 0, 0.0)
    entry = det.database[-1]
    assert entry.index == 8 and [s.index for s in entry.satellites] == [4]
    assert np.allclose(entry.satellites[0].T_k_s, se3.relative(gt[8], gt[4]), atol=1e-6)
    assert det.database[0].nbytes < entry.nbytes <= det.cfg.database_budget_bytes
    found = _pass(odo, det, sample_scans, gt, [3, 5], 100, 100.0)
    to_satellite = [c for c in found if c.accepted and c.match == 4]
    assert len(to_satellite) == 1 and to_satellite[0].query in (103, 105), [(c.query, c.match, c.reason) for c in found]
    c = to_satellite[0]
    err = se3.relative(se3.relative(gt[4], gt[c.query - 100]), c.edge.T_i_j)
    assert np.degrees(se3.rotation_angle(err[:3, :3])) < 0.5 and np.linalg.norm(err[:3, 3]) < 0.1
    # Each database scan gives one loop per search, none twice.
    pairs = [(c.match, c.query) for c in det.closures if c.accepted]
    assert len(pairs) == len(set(pairs)) and len({m for m, _ in pairs}) == len(pairs)


def _keyframe(odo, det, scans, gt, k: int, index: int, stamp: float, window: list[tuple[int, int, float]] = (),
              offset_m: float = 0.0) -> list:
    """Sample scan ``k`` as keyframe ``index`` with its odometry pose from ground truth and the
    window frames ``(scan, index, stamp)``; ``offset_m`` moves only the position that the
    retrieval's prior sees (so that retrieval finds nothing)."""
    wf = [WindowFrame(i, t, se3.relative(gt[k], gt[s]), odo.front_end(scans[s]).eips) for s, i, t in window]
    scan = dataclasses.replace(scans[k], index=index, stamp=stamp)
    f = odo.front_end(scan)
    return det.add_keyframe(index, scan, f.keypoints, f.descriptors, f.eips, gt[k][:3, 3] + [offset_m, 0.0, 0.0],
                            0.0, window=wf, pose=gt[k])


def _first_pass(odo, scans, gt, **loops) -> LoopDetector:
    """Keyframes 0 and 8 (7.2 m apart) of a first pass, no satellites; a 3 m distance gate."""
    cfg = load_config(None, [])
    lc = dataclasses.replace(cfg.loops, max_distance_m=3.0, satellites=0, verify_candidates=1, **loops)
    det = LoopDetector(lc, cfg.matching, cfg.registration, odo.describer)
    _keyframe(odo, det, scans, gt, 0, 0, 0.0)
    _keyframe(odo, det, scans, gt, 8, 8, 0.8)
    assert [e.index for e in det.database] == [0, 8] and all(e.pose is not None for e in det.database)
    return det


def _check_pose(c, gt, offset: int = 200) -> None:
    err = se3.relative(se3.relative(gt[c.match], gt[c.query - offset]), c.edge.T_i_j)
    assert np.degrees(se3.rotation_angle(err[:3, :3])) < 0.5 and np.linalg.norm(err[:3, 3]) < 0.1


@pytest.mark.slow
def test_re_anchoring_reaches_the_neighbouring_entries(front_ends, sample_scans, sample_seq) -> None:
    """Second pass: keyframe scan 1 with scan 7 in its window; one candidate is verified. Its
    pair joins scan 1 to keyframe 0; scan 7 lies 0.9 m from the database's keyframe 8, placed by the
    first pass's odometry: re-anchoring reaches it there too. With ``reanchor_neighbours=0`` only
    the verified entry's scans are reached."""
    odo, _ = front_ends
    gt = sample_seq.gt_poses
    for neighbours, expected in ((1, {(0, 201), (8, 207)}), (0, None)):
        det = _first_pass(odo, sample_scans, gt, reanchor_neighbours=neighbours)
        found = _keyframe(odo, det, sample_scans, gt, 1, 201, 100.6, window=[(7, 207, 100.0)])
        accepted = [c for c in found if c.accepted]
        pairs = {(c.match, c.query) for c in accepted}
        if expected is None:
            assert len(pairs) == 1 and pairs < {(0, 201), (8, 207)}, [(c.match, c.query, c.reason) for c in found]
            continue
        assert pairs == expected, [(c.match, c.query, c.reason) for c in found]
        for c in accepted:
            _check_pose(c, gt)


@pytest.mark.slow
def test_a_revisit_is_followed_to_the_next_keyframe(front_ends, sample_scans, sample_seq) -> None:
    """Second pass, same direction: keyframe scan 2 (window: scan 1) verifies against keyframe 0;
    the next keyframe, scan 7 (window: scan 6), gets no candidate from retrieval (its prior is
    moved away). Following the revisit, the pose verified at scan 2 carried on by the odometry
    reaches keyframe 8 from scan 7, with the right pose; with ``track=False`` scan 7 finds nothing."""
    odo, _ = front_ends
    gt = sample_seq.gt_poses
    for track in (True, False):
        det = _first_pass(odo, sample_scans, gt, track=track)
        first = _keyframe(odo, det, sample_scans, gt, 2, 202, 100.2, window=[(1, 201, 100.1)])
        assert any(c.accepted and c.match == 0 for c in first), [(c.match, c.query, c.reason) for c in first]
        assert det.stats.candidates == 1
        found = _keyframe(odo, det, sample_scans, gt, 7, 207, 100.7, window=[(6, 206, 100.6)], offset_m=1e4)
        assert det.stats.candidates == 1  # retrieval found nothing for scan 7
        accepted = [c for c in found if c.accepted]
        if not track:
            assert found == []
            continue
        assert [(c.match, c.query) for c in accepted] == [(8, 207)], [(c.match, c.query, c.reason) for c in found]
        assert accepted[0].tracked and accepted[0].anchored and accepted[0].keyframe == 207
        _check_pose(accepted[0], gt)


@pytest.mark.slow
def test_satellites_are_thinned_to_the_budget(front_ends, sample_scans, sample_seq) -> None:
    """A tight budget: the keyframe's own part stays whole, the satellite is voxelised coarser
    until the entry fits; a budget with no room left drops it."""
    odo, _ = front_ends
    gt = sample_seq.gt_poses
    full = detector(odo)
    _pass(odo, full, sample_scans, gt, list(range(0, 9)), 0, 0.0)
    own = dataclasses.replace(full.database[-1], satellites=())
    sat = full.database[-1].satellites[0]
    budget = own.nbytes + sat.nbytes // 2
    tight = detector(odo, database_budget_bytes=budget)
    _pass(odo, tight, sample_scans, gt, list(range(0, 9)), 0, 0.0)
    entry = tight.database[-1]
    assert entry.nbytes <= budget and len(entry.satellites) == 1
    assert 30 <= len(entry.satellites[0].eips) < len(sat.eips) and np.array_equal(entry.eips, own.eips)
    none = detector(odo, database_budget_bytes=own.nbytes)
    _pass(odo, none, sample_scans, gt, list(range(0, 9)), 0, 0.0)
    assert none.database[-1].satellites == ()


def _entry(index: int, stamp: float, xy: tuple[float, float], travelled: float) -> KeyframeEntry:
    ctx = np.ones((20, 60), np.float32)
    return KeyframeEntry(index, stamp, np.array([*xy, 0.0]), travelled, ctx, ring_key(ctx),
                         np.zeros((0, 3), np.int16), np.zeros((0, 60), np.float16), np.zeros((0, 3), np.int16))


def test_candidates_skip_recent_keyframes_and_respect_the_growing_position_prior() -> None:
    cfg = load_config(None, [])
    det = LoopDetector(cfg.loops, cfg.matching, cfg.registration)  # skip 30 s, 15 m + 10 % of travel
    det.database = [
        _entry(0, 0.0, (0.0, 0.0), 0.0),      # old, here: a candidate
        _entry(1, 50.0, (0.0, 0.0), 400.0),   # too recent (t = 60 s)
        _entry(2, 5.0, (40.0, 0.0), 100.0),   # 40 m away, 300 m travelled since: 15 + 30 = 45 m
        _entry(3, 5.0, (40.0, 0.0), 350.0),   # 40 m away, 50 m travelled since: 15 + 5 = 20 m
    ]
    ctx = np.ones((20, 60), np.float32)
    found = det._candidates(60.0, np.zeros(3), 400.0, ctx, ring_key(ctx))
    assert sorted(e.index for e, _, _ in found) == [0, 2]


def test_loop_information_has_the_floor() -> None:
    from caelo_graph.frontend.information import information_from_sigmas

    info = loop_information(information_from_sigmas(1e-5, 1e-4), 0.005, 0.05)
    sigmas = np.sqrt(np.diag(np.linalg.inv(info)))
    assert np.all(sigmas[:3] >= 0.005) and np.all(sigmas[3:] >= 0.05)
    assert np.allclose(info, info.T)


@pytest.mark.slow
def test_revisits_in_a_real_drive_become_graph_loops(sample_scans, sample_seq) -> None:
    """KITTI 00 frames 16-35 driven forward on the even scans, then backward on the odd ones:
    every place is seen twice, never from the same scan. Accepted loops join the graph; each
    links two scans within 4.5 m in ground truth with the right relative pose."""
    from caelo_graph.pipeline import Odometry, run

    order = list(range(0, 20, 2)) + list(range(19, 0, -2))
    scans = [dataclasses.replace(sample_scans[i], index=n, stamp=0.5 * n) for n, i in enumerate(order)]
    gt = sample_seq.gt_poses[order]
    cfg = load_config(None, ["backend.kind=graph", "loops.enabled=true", "loops.skip_recent_s=2",
                             "keyframes.max_gap=3"])
    odo = Odometry(cfg)
    result = run(scans, cfg, odometry=odo)
    loops = result.loop_edges
    assert len(loops) >= 2, [(c.query, c.match, c.reason) for c in result.loops]
    for e in loops:
        assert np.linalg.norm(gt[e.i, :3, 3] - gt[e.j, :3, 3]) <= 4.5
        err = se3.relative(se3.relative(gt[e.i], gt[e.j]), e.T_i_j)
        assert np.linalg.norm(err[:3, 3]) < 0.3 and np.degrees(se3.rotation_angle(err[:3, :3])) < 1.0
    assert result.loop_stats["accepted"] == len(loops)
    # The online keyframe graph (iSAM2) took every searched keyframe and every loop, and agrees
    # with the batch solve over all frames at the end.
    assert len(odo.online.loops) == len(loops) and set(odo.online.keys) <= set(result.keyframes)
    last = max(odo.online.keys)
    assert np.linalg.norm(odo.online_pose(last)[:3, 3] - result.poses[last, :3, 3]) < 0.1


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "caelo_graph.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def test_odom_loops_with_the_backward_back_end_is_a_clear_error(tmp_path: Path) -> None:
    r = cli("odom", "--frames", "0:2", "--loops", "--backend", "backward", "--out", str(tmp_path / "o"),
            cwd=tmp_path)
    assert r.returncode == 2
    assert "--loops needs the graph back end" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_odom_loops_writes_loops_graph_and_counts(tmp_path: Path) -> None:
    import gtsam

    out = tmp_path / "with"
    r = cli("odom", "--frames", "0:12", "--loops", "--set", "loops.skip_recent_s=0.3", "--set",
            "keyframes.max_gap=3", "--out", str(out), "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = (out / "loops.txt").read_text().splitlines()
    assert lines[0].startswith("#")
    for line in (ln for ln in lines if not ln.startswith("#")):
        i, j, inliers, fitness, *_ = line.split()
        assert int(i) > int(j) and int(inliers) >= 30 and 0 < float(fitness) <= 1
    graph, values = gtsam.readG2o(str(out / "graph.g2o"), True)
    assert values.size() == 12 and graph.size() >= 11
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frame_to_frame"]["backend"] == "graph"
    assert {"accepted", "rejected", "ms_per_frame", "bytes_per_keyframe"} <= set(metrics["loops"])
    assert metrics["loops"]["queries"] >= 2

    plain = tmp_path / "without"
    r = cli("odom", "--frames", "0:12", "--backend", "graph", "--out", str(plain), "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert not (plain / "loops.txt").exists() and not (plain / "graph.g2o").exists()
    assert "loops" not in json.loads((plain / "metrics.json").read_text())
