"""caelo-graph: CAE-LO LiDAR odometry (Yin et al., 2020) with a GTSAM factor-graph back end.

The public API is imported lazily, so ``import caelo_graph`` (and ``caelo-graph --help``) stays
instant; torch, open3d and gtsam load when a name that needs them is first used.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

__version__ = "0.1.0"
logging.getLogger(__name__).addHandler(logging.NullHandler())

_LAZY = {
    "backward_update": "caelo_graph.backend.backward",
    "apply_backward_updates": "caelo_graph.backend.backward",
    "PoseGraph": "caelo_graph.backend.graph",
    "smooth_trajectory": "caelo_graph.backend.trajectory",
    "information_from_sigmas": "caelo_graph.frontend.information",
    "information_from_point_pairs": "caelo_graph.frontend.information",
    "detect": "caelo_graph.frontend.detection",
    "Detector": "caelo_graph.frontend.detection",
    "describe": "caelo_graph.frontend.description",
    "Describer": "caelo_graph.frontend.description",
    "project_scan": "caelo_graph.frontend.projection",
    "match_frames": "caelo_graph.frontend.matching",
    "ransac_rigid": "caelo_graph.frontend.matching",
    "select_keyframes": "caelo_graph.frontend.keyframes",
    "refine_keyframe_edge": "caelo_graph.frontend.icp",
    "Odometry": "caelo_graph.pipeline",
    "run": "caelo_graph.pipeline",
    "evaluate": "caelo_graph.evaluation",
    "evaluate_files": "caelo_graph.evaluation",
    "KittiSequence": "caelo_graph.io.kitti",
    "SyntheticSequence": "caelo_graph.sim.synthetic",
    "open_sequence": "caelo_graph.io.datasets",
    "load_config": "caelo_graph.config",
    "PipelineConfig": "caelo_graph.config",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'caelo_graph' has no attribute {name!r}")
