"""The motion gate: a RANSAC step too far off the constant-velocity prediction is refused.

Two steps ``dt`` apart differ by the change of velocity over ``dt``: a step far off the last
accepted one is a match to similar-looking structure (a scene symmetric about an axis, such as a
circular turnaround, gives a near-identity step while the car moves), not motion. The gate,
``matching.max_step_change_m`` / ``_deg``, is stated per ``step_change_period_s`` of the scans'
stamps (0.3 m / 2 deg per 0.1 s: a car; :func:`~caelo_graph.frontend.matching.step_gate_scale`).
After :data:`MAX_REFUSED_IN_A_ROW` refusals in a row the next step is taken as it is, so that the
gate never locks the odometry on a prediction the motion has left.

A gate per second needs the time between scans. Where the data holds no stamps (a folder of
scans: ``stamp_source`` ``"index"``, each frame taken as 0.1 s) the gate is off
(:meth:`MotionGate.adopt`): such a folder often keeps every n-th scan, or was recorded by hand,
and a guessed 0.1 s turns real motion into refusals. The gate is a car's, so a scene smaller than a
street (``--sensor auto``'s scene scale < 1: ``io.ring_geometry.RingGeometry.scale_sets``) turns it
off too. On the Hilti XT32 folder (a handheld sensor whose reference steps change by 1.8-2.6 deg a
frame, and by 19 deg at one frame) the car's gate refused 15 of 29 steps.
"""

from __future__ import annotations

import logging

import numpy as np

from caelo_graph import se3
from caelo_graph.config import MatchingConfig

log = logging.getLogger("caelo_graph.pipeline")

#: After this many steps refused in a row the next RANSAC step is taken as it is (the prediction
#: follows the one-step keyframe ICP edges of the refused frames meanwhile).
MAX_REFUSED_IN_A_ROW = 10


class MotionGate:
    """The gate of one odometry run (see the module docstring); ``cfg``: the matching section."""

    def __init__(self, cfg: MatchingConfig) -> None:
        self.cfg = cfg
        self.accepted = 0  # RANSAC steps accepted so far
        self.refused_in_a_row = 0
        self.stamps_known = True

    def adopt(self, scans: object) -> None:
        """Off for a sequence that declares its stamps made up (``stamp_source == "index"``)."""
        if getattr(scans, "stamp_source", None) == "index":
            self.stamps_known = False

    @property
    def off(self) -> bool:
        mc = self.cfg
        return not self.stamps_known or (mc.max_step_change_m <= 0 and mc.max_step_change_deg <= 0)

    def summary(self) -> str:
        """For metrics.json: the gate as it ran."""
        if not self.stamps_known:
            return "off: no stamps in the data"
        mc = self.cfg
        return (f"{mc.max_step_change_m:g} m / {mc.max_step_change_deg:g} deg per {mc.step_change_period_s:g} s"
                if not self.off else "off (matching.max_step_change_m and _deg are 0)")

    def limits(self, dt_s: float) -> tuple[float, float]:
        """The gate (m, deg; 0: that part off) for a step over ``dt_s`` seconds."""
        from caelo_graph.frontend.matching import step_gate_scale

        mc = self.cfg
        scale = step_gate_scale(dt_s, mc.step_change_period_s)
        return mc.max_step_change_m * scale, mc.max_step_change_deg * scale

    def refuses(self, prediction: np.ndarray, T: np.ndarray, j: int, dt_s: float) -> bool:
        """Whether RANSAC step ``T`` (frame j, ``dt_s`` after j - 1) is refused against
        ``prediction`` (the last accepted step); counts the refusal. Never before a first step
        has been accepted, nor after :data:`MAX_REFUSED_IN_A_ROW` refusals in a row."""
        if self.off or self.accepted == 0 or self.refused_in_a_row >= MAX_REFUSED_IN_A_ROW:
            return False
        moved, turned = change(prediction, T)
        m, deg = self.limits(dt_s)
        if (0 < m < moved) or (0 < deg < turned):
            log.warning("frame %d: RANSAC step %.2f m / %.2f deg off the prediction (gate %.2f m / %.2f deg); "
                        "constant-velocity prediction instead", j, moved, turned, m, deg)
            self.refused_in_a_row += 1
            return True
        return False

    def accept(self) -> None:
        """A RANSAC step was taken."""
        self.accepted += 1
        self.refused_in_a_row = 0


def change(prediction: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """How far step ``T`` is off ``prediction``: (m, deg) of ``prediction^-1 T``."""
    d = se3.relative(prediction, T)
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(se3.rotation_angle(d[:3, :3])))
