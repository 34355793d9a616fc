"""The constant-velocity plausibility gate on RANSAC steps (matching.max_step_change_m / _deg):
translation and rotation each refuse a step, and refusals in a row are capped."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.config import load_config
from caelo_graph.pipeline import MAX_REFUSED_IN_A_ROW, Odometry, run
from caelo_graph.types import Scan

#: Without keyframe ICP the prediction is the last accepted RANSAC step alone.
NO_ICP = ["registration.enabled=false"]


def test_real_drive_passes_the_gate(sample_scans) -> None:
    """KITTI 00 frames 16-35: no step is refused (the GT step changes by <= 0.03 m a frame)."""
    result = run(sample_scans[:8], load_config(None, []))
    assert not any("implausible_step" in f for f in result.flags.values())
    assert result.failed_frames == []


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
