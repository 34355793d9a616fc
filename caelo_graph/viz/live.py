"""The live viewer (``odom --viz``): each frame's scan, keypoints and matches, the trajectory and
the keyframes, logged to Rerun (``pip install 'caelo-graph[viz]'``, the ``rerun-sdk`` package).

Entities, all in the world frame (frame 0's LiDAR frame), on the timeline ``frame``:

- ``world/scan``: every 4th point of the current scan;
- ``world/keypoints``: the current frame's interest points (eq. 5);
- ``world/matches``: the RANSAC inliers of the edge (j-1, j), as segments between the two frames'
  keypoints (while the edge still holds them: edges before a closed keyframe drop their pairs);
- ``world/trajectory`` and ``world/keyframes``: the frame-to-frame poses so far (every 10 frames
  and at the end), the keyframes as larger points.

``target`` ``"spawn"`` opens a Rerun viewer (the ``rerun`` command, which must be on PATH); a
path ending in ``.rrd`` saves a recording, for machines without a display (``rerun FILE.rrd``
opens it later). The recording is a new file, or replaces one with ``overwrite``, and never lies
inside the data (:func:`check_viz_target`, before the run); it is written beside the target
under a hidden name and takes the target's name when the viewer closes.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from caelo_graph.errors import ConfigError, OutputError
from caelo_graph.io.files import file_mode

SCAN_STRIDE = 4
TRAJECTORY_EVERY = 10


def _world(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def check_viz_target(target: str, overwrite: bool = False, data: Iterable[str | os.PathLike] = ()) -> str:
    """``--viz``: Rerun importable; ``spawn`` with the ``rerun`` viewer on PATH, or a FILE.rrd that
    :func:`caelo_graph.io.results.check_output_file` accepts. One-line errors, before any work."""
    from caelo_graph.io.results import check_output_file

    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ConfigError("--viz needs Rerun: pip install 'caelo-graph[viz]' (or pip install rerun-sdk)") from None
    if target == "spawn":
        if shutil.which("rerun") is None:
            raise ConfigError("--viz: no Rerun viewer on PATH (the 'rerun' command of rerun-sdk); "
                              "pass --viz FILE.rrd to save a recording instead")
        return target
    if not target.endswith(".rrd"):
        raise ConfigError(f"--viz {target}: give a FILE.rrd to save a recording, or no value to open a viewer")
    check_output_file(target, "--viz", overwrite, data)
    return target


class RerunViewer:
    """Logs an odometry run to Rerun, frame by frame (:meth:`log_frame`, then :meth:`close`)."""

    def __init__(self, target: str, name: str = "caelo-graph", overwrite: bool = False) -> None:
        try:
            import rerun as rr
        except ImportError:
            raise ConfigError("--viz needs Rerun: pip install 'caelo-graph[viz]' (or pip install rerun-sdk)") from None
        if target != "spawn" and not target.endswith(".rrd"):
            raise ConfigError(f"--viz {target}: give a FILE.rrd to save a recording, or no value to open a viewer")
        self.rr = rr
        self.target = target
        self.overwrite = overwrite
        self._partial: Path | None = None
        rr.init(name, spawn=False)
        if target == "spawn":
            try:
                rr.spawn()
            except RuntimeError as err:
                raise ConfigError(f"--viz: cannot start the Rerun viewer ({str(err).strip().splitlines()[0]})") from None
            return
        dest = Path(target).expanduser()
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{dest.name[:64]}.", suffix=".partial", dir=dest.parent)
        except OSError as err:
            raise OutputError(f"--viz {target}: cannot write there ({err.strerror or err})") from None
        os.close(fd)
        self._partial = Path(tmp)
        rr.save(str(self._partial))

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
        """Log the last trajectory and close; a recording then takes its name (replacing a file
        there only with ``overwrite``)."""
        try:
            if odometry is not None and odometry.poses:
                self.log_trajectory(odometry)
        finally:
            self.rr.disconnect()
            self._finish_recording()

    def _finish_recording(self) -> None:
        if self._partial is None:
            return
        partial, self._partial = self._partial, None
        dest = Path(self.target).expanduser()
        try:
            os.chmod(partial, file_mode())
            if self.overwrite:
                os.replace(partial, dest)
            else:
                os.link(partial, dest)
                partial.unlink()
        except FileExistsError:
            raise OutputError(f"--viz {dest}: exists now (made while this ran); the recording is {partial}") from None
        except OSError as err:
            raise OutputError(f"--viz {dest}: cannot write ({err.strerror or err}); the recording is {partial}") from None

