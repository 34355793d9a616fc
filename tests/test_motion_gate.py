"""The constant-velocity plausibility gate on RANSAC steps (matching.max_step_change_m / _deg)."""

from __future__ import annotations

import dataclasses

import numpy as np

from caelo_graph.config import load_config
from caelo_graph.pipeline import run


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
