"""The live viewer (``odom --viz``): each frame's scan, keypoints and matches, the trajectory and
the keyframes, logged to Rerun (``pip install 'caelo-graph[viz]'``, the ``rerun-sdk`` package).

Entities, all in the world frame (frame 0's LiDAR frame), on the timeline ``frame``:

- ``world/scan``: every 4th point of the current scan;
- ``world/keypoints``: the current frame's interest points (eq. 5);
- ``world/matches``: the RANSAC inliers of the edge (j-1, j), as segments between the two frames'
  keypoints (while the edge still holds them: edges before a closed keyframe drop their pairs);
- ``world/trajectory`` and ``world/keyframes``: the frame-to-frame poses so far (every 10 frames
  and at the end), the keyframes as larger points.

``target`` ``"spawn"`` opens a Rerun viewer; a path ending in ``.rrd`` saves a recording, for
machines without a display (``rerun FILE.rrd`` opens it later).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from caelo_graph.errors import ConfigError

SCAN_STRIDE = 4
TRAJECTORY_EVERY = 10


def _world(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


class RerunViewer:
    """Logs an odometry run to Rerun, frame by frame (:meth:`log_frame`, then :meth:`close`)."""

    def __init__(self, target: str, name: str = "caelo-graph") -> None:
        try:
            import rerun as rr
        except ImportError:
            raise ConfigError("--viz needs Rerun: pip install 'caelo-graph[viz]' (or pip install rerun-sdk)") from None
        if target != "spawn" and not target.endswith(".rrd"):
            raise ConfigError(f"--viz {target}: give a FILE.rrd to save a recording, or no value to open a viewer")
        self.rr = rr
        self.target = target
        rr.init(name, spawn=False)
        if target == "spawn":
            rr.spawn()
        else:
            rr.save(target)

    def log_frame(self, j: int, odometry: Any, scan: Any = None) -> None:
        """Log frame j of ``odometry`` (a :class:`caelo_graph.pipeline.Odometry` after frame j)."""
        rr = self.rr
        rr.set_time("frame", sequence=j)
        T = odometry.poses[j]
        if scan is not None and len(scan.points):
            rr.log("world/scan", rr.Points3D(_world(T, scan.points[::SCAN_STRIDE]), radii=0.03))
        fe = odometry.window.get(j)
        if fe is not None and len(fe.keypoints.xyz):
            rr.log("world/keypoints", rr.Points3D(_world(T, fe.keypoints.xyz), colors=[255, 96, 0], radii=0.12))
            prev = odometry.window.get(j - 1)
            edge = odometry.edges[j - 1] if j >= 1 and len(odometry.edges) >= j else None
            if prev is not None and edge is not None and len(edge.inlier_pairs):
                a = _world(odometry.poses[j - 1], prev.keypoints.xyz[edge.inlier_pairs[:, 0]])
                b = _world(T, fe.keypoints.xyz[edge.inlier_pairs[:, 1]])
                rr.log("world/matches", rr.LineStrips3D(np.stack([a, b], axis=1), colors=[0, 200, 80], radii=0.02))
        if j % TRAJECTORY_EVERY == 0:
            self.log_trajectory(odometry)

    def log_trajectory(self, odometry: Any) -> None:
        rr = self.rr
        xyz = np.stack(odometry.poses)[:, :3, 3]
        rr.log("world/trajectory", rr.LineStrips3D([xyz], colors=[220, 30, 30], radii=0.05))
        kf = [k for k in odometry.keyframes if k < len(xyz)]
        rr.log("world/keyframes", rr.Points3D(xyz[kf], colors=[30, 110, 255], radii=0.3))
        detector = getattr(odometry, "loops", None)
        loops = [e for e in detector.accepted if e.j < len(xyz)] if detector is not None else []
        if loops:  # the accepted loop closures, between the two keyframes' odometry poses
            rr.log("world/loops", rr.LineStrips3D([xyz[[e.i, e.j]] for e in loops], colors=[0, 170, 60], radii=0.15))

    def close(self, odometry: Any = None) -> None:
        if odometry is not None and odometry.poses:
            self.log_trajectory(odometry)
        self.rr.disconnect()
