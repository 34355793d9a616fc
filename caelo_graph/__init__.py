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
    "smooth_trajectory": "caelo_graph.backend.graph",
    "information_from_sigmas": "caelo_graph.information",
    "information_from_point_pairs": "caelo_graph.information",
    "detect": "caelo_graph.detection",
    "Detector": "caelo_graph.detection",
    "describe": "caelo_graph.description",
    "Describer": "caelo_graph.description",
    "project_scan": "caelo_graph.projection",
    "match_frames": "caelo_graph.matching",
    "ransac_rigid": "caelo_graph.matching",
    "select_keyframes": "caelo_graph.keyframes",
    "refine_keyframe_edge": "caelo_graph.registration",
    "Odometry": "caelo_graph.pipeline",
    "run": "caelo_graph.pipeline",
    "evaluate": "caelo_graph.evaluation",
    "evaluate_files": "caelo_graph.evaluation",
    "KittiSequence": "caelo_graph.io.kitti",
    "SyntheticSequence": "caelo_graph.synthetic",
    "open_sequence": "caelo_graph.io.datasets",
    "load_config": "caelo_graph.config",
    "PipelineConfig": "caelo_graph.config",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'caelo_graph' has no attribute {name!r}")
