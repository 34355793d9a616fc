"""The back end's own noise models, from its config section (GTSAM tangent order, rotation first).

The information of measured edges (RANSAC inliers, ICP correspondences) is the front end's, built
in :mod:`caelo_graph.frontend.information`; what the back end adds to the graph by itself is here.
"""

from __future__ import annotations

import numpy as np

from caelo_graph.config import BackendConfig
from caelo_graph.frontend.information import information_from_sigmas


def prediction_information(cfg: BackendConfig) -> np.ndarray:
    """(6, 6) float64 information of the weak factor that stands in for a failed frame pair.

    Where RANSAC fails, the chain carries a constant-velocity prediction (kind "prediction"); the
    factor graph keeps it with ``diag(1/sigma^2)`` of ``cfg.prediction_sigma_rot_rad`` (rad, each
    of rx, ry, rz) and ``cfg.prediction_sigma_trans_m`` (m, each of tx, ty, tz), so that it holds
    the frame in place without pulling against the measured edges around it.
    """
    return information_from_sigmas(cfg.prediction_sigma_rot_rad, cfg.prediction_sigma_trans_m)
