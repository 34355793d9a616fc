"""The constant-velocity plausibility gate on RANSAC steps (matching.max_step_change_m / _deg):
translation and rotation each refuse a step, refusals in a row are capped, and the gate is stated
per matching.step_change_period_s of the scans' stamps (a 2 Hz input gets five times 10 Hz's)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.frontend.matching import step_gate_scale
from caelo_graph.pipeline import MAX_REFUSED_IN_A_ROW, Odometry, run
from caelo_graph.types import Scan

#: Without keyframe ICP the prediction is the last accepted RANSAC step alone.
NO_ICP = ["registration.enabled=false"]


@pytest.mark.slow
def test_real_drive_passes_the_gate(sample_scans) -> None:
    """KITTI 00 frames 16-35: no step is refused (the GT step changes by <= 0.03 m a frame)."""
    result = run(sample_scans[:8], load_config(None, []))
    assert not any("implausible_step" in f for f in result.flags.values())
    assert result.failed_frames == []


@pytest.mark.slow
def test_a_step_to_the_same_place_is_refused_and_predicted(sample_scans, sample_seq) -> None:
    """Scan 5 fed twice: RANSAC finds the identity step while the car moved ~1 m a frame before.
    With the gate the repeated frame takes the constant-velocity prediction; without, the identity."""
    order = [0, 1, 2, 3, 4, 5, 5, 6]
    scans = [dataclasses.replace(sample_scans[i], index=n) for n, i in enumerate(order)]
    gated = run(scans, load_config(None, []))
    assert "implausible_step" in gated.flags[6] and 6 in gated.failed_frames
    assert gated.edges[5].kind == "prediction"
    assert np.allclose(gated.edges[5].T_i_j, gated.edges[4].T_i_j)
    assert np.linalg.norm(gated.edges[5].T_i_j[:3, 3]) > 0.5
    plain = run(scans, load_config(None, ["matching.max_step_change_m=0", "matching.max_step_change_deg=0"]))
    assert "implausible_step" not in plain.flags.get(6, []) and plain.edges[5].kind == "ransac"
    assert np.linalg.norm(plain.edges[5].T_i_j[:3, 3]) < 0.05


@pytest.fixture(scope="module")
def front_ends(sample_scans):
    """The front ends of sample scans 0-5, and of scan 5 turned by 5 deg about the sensor's z axis
    (a step off the prediction in rotation only: turning about the sensor's own origin leaves the
    step's translation as it was)."""
    odo = Odometry(load_config(None, NO_ICP))
    scans = list(sample_scans[:6])
    R = se3.so3_exp([0.0, 0.0, np.radians(5.0)])
    s5 = scans[5]
    turned = Scan(5, s5.stamp, s5.points @ R.T, s5.intensity, s5.flags)
    return scans, [odo.front_end(s) for s in scans], turned, odo.front_end(turned)


@pytest.fixture(scope="module")
def turned_12(sample_scans):
    """Scan 5 turned by 12 deg about the sensor's z axis, and its front end."""
    R = se3.so3_exp([0.0, 0.0, np.radians(12.0)])
    s5 = sample_scans[5]
    scan = Scan(5, s5.stamp, s5.points @ R.T, s5.intensity, s5.flags)
    return scan, Odometry(load_config(None, NO_ICP)).front_end(scan)


def _register(cfg_sets: list[str], pairs) -> Odometry:
    odo = Odometry(load_config(None, NO_ICP + cfg_sets))
    for scan, fe in pairs:
        odo.register_front_end(scan, fe)
    return odo


def test_a_step_off_in_rotation_only_is_refused(front_ends) -> None:
    scans, fes, turned, fe_turned = front_ends
    pairs = list(zip(scans[:5], fes[:5])) + [(turned, fe_turned)]
    gated = _register([], pairs)
    assert "implausible_step" in gated.flags[5] and gated.edges[4].kind == "prediction"
    # The translation gate alone lets it through: the step is off by ~5 deg and a few cm.
    by_distance = _register(["matching.max_step_change_deg=0"], pairs)
    edge = by_distance.edges[4]
    assert edge.kind == "ransac" and "implausible_step" not in by_distance.flags.get(5, [])
    d = se3.relative(by_distance.edges[3].T_i_j, edge.T_i_j)
    assert 4.0 < np.degrees(se3.rotation_angle(d[:3, :3])) < 6.0
    assert np.linalg.norm(d[:3, 3]) < 0.3


def test_refusals_in_a_row_are_capped(front_ends) -> None:
    """Scan 5 held for 12 more frames (the car stopped): the identity steps are refused against
    the ~1 m prediction MAX_REFUSED_IN_A_ROW times, then taken as they are, and the gate follows."""
    scans, fes, _, _ = front_ends
    held = [(dataclasses.replace(scans[5], index=6 + n), fes[5]) for n in range(12)]
    odo = _register([], list(zip(scans, fes)) + held)
    refused = sorted(j for j, f in odo.flags.items() if "implausible_step" in f)
    assert refused == list(range(6, 6 + MAX_REFUSED_IN_A_ROW))
    first_taken = 6 + MAX_REFUSED_IN_A_ROW
    for j in (first_taken, first_taken + 1):
        assert odo.edges[j - 1].kind == "ransac" and np.linalg.norm(odo.edges[j - 1].T_i_j[:3, 3]) < 0.01
    assert len(odo.poses) == 18


def test_gate_scale_follows_the_stamps_snapped_to_whole_hz() -> None:
    """KITTI's stamps (0.1036 s apart) give exactly today's per-frame gate; a dropped frame at
    10 Hz twice it, 2 Hz five times; no interval or a per-frame gate: 1."""
    assert step_gate_scale(0.103614, 0.1) == 1.0 and step_gate_scale(0.0995, 0.1) == 1.0
    assert step_gate_scale(0.2072, 0.1) == pytest.approx(2.0)
    assert step_gate_scale(0.5, 0.1) == pytest.approx(5.0)
    assert step_gate_scale(2.5, 0.1) == pytest.approx(25.0)  # below 1 Hz: the interval itself
    assert step_gate_scale(0.0, 0.1) == 1.0 and step_gate_scale(-0.1, 0.1) == 1.0
    assert step_gate_scale(0.5, 0.0) == 1.0


def _at_rate(pairs, hz: float):
    """The same scans and front ends, stamped ``hz`` apart."""
    return [(dataclasses.replace(scan, stamp=n / hz), fe) for n, (scan, fe) in enumerate(pairs)]


def test_the_gate_is_per_second_at_2_hz(front_ends, turned_12) -> None:
    """The 5 deg turn refused at 10 Hz (2 deg a frame) passes at 2 Hz (10 deg a frame); a 12 deg
    turn is still refused at 2 Hz; a per-frame gate (period 0) refuses the 5 deg turn at 2 Hz."""
    scans, fes, turned, fe_turned = front_ends
    head = list(zip(scans[:5], fes[:5]))
    at_10 = _register([], _at_rate(head + [(turned, fe_turned)], 10.0))
    assert "implausible_step" in at_10.flags[5]
    at_2 = _register([], _at_rate(head + [(turned, fe_turned)], 2.0))
    assert at_2.edges[4].kind == "ransac" and "implausible_step" not in at_2.flags.get(5, [])
    far = _register([], _at_rate(head + [turned_12], 2.0))
    assert "implausible_step" in far.flags[5] and far.edges[4].kind == "prediction"
    per_frame = _register(["matching.step_change_period_s=0"], _at_rate(head + [(turned, fe_turned)], 2.0))
    assert "implausible_step" in per_frame.flags[5]


def test_no_gate_for_a_folder_without_stamps(front_ends, sample_scans, tmp_path) -> None:  # noqa: ANN001
    """A folder of scans has no stamps (each frame taken as 0.1 s): the gate is off there and says
    so, and the 5 deg turn refused for stamped scans is taken; a KITTI tree's stamps keep it on."""
    from caelo_graph.io.folders import FolderSequence

    for n, scan in enumerate(sample_scans[:3]):
        np.save(tmp_path / f"{n:06d}.npy", scan.points.astype(np.float32))
    folder = FolderSequence(tmp_path)
    scans, fes, turned, fe_turned = front_ends
    pairs = list(zip(scans[:5], fes[:5])) + [(turned, fe_turned)]
    odo = Odometry(load_config(None, NO_ICP))
    odo.gate.adopt(folder)
    assert odo.gate.off and odo.gate.summary() == "off: no stamps in the data"
    for scan, fe in pairs:
        odo.register_front_end(scan, fe)
    assert odo.edges[4].kind == "ransac" and "implausible_step" not in odo.flags.get(5, [])
    stamped = Odometry(load_config(None, NO_ICP))
    stamped.gate.adopt(scans)  # a list declares nothing: the gate stays on
    assert not stamped.gate.off and stamped.gate.summary().startswith("0.3 m / 2 deg per 0.1 s")
