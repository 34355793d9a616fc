"""A simulated Velodyne HDL-64E driving through a procedural street scene (``--seq synthetic``).

The simulation is deterministic from its seed and has exact ground truth, so it serves the
known-answer tests and the long drives (>= 500 frames, >= 300 m) that the short real KITTI
snippets can't give. Its parts: the road and the speed along it (:mod:`.routes`: ``open``,
``loop``, ``reverse``), the scene along the road (:mod:`.scene`), the sensor and its ray casting
(:mod:`.raycast`). The routes, the scene and the figures: ``docs/design/simulation.md``.

Frames
------
- *map* frame (internal): ground plane ``z = 0``, x/y horizontal; the scene is built in it.
- *lidar* frame: x forward, y left, z up; the sensor sits ``SENSOR_HEIGHT_M`` above the ground.
- *world* frame of ``gt_poses``: frame 0's lidar pose is the identity, so the ground is
  ``z = -1.73`` there (frame 0 has no pitch or roll).

Noise: range ``N(0, range_noise_m)`` along the ray, returns kept in [2, 80] m; reflectance a
value per surface (kind plus a per-object offset) plus ``N(0, reflectance_noise)``, float32 in
[0, 1]; a smooth pitch and roll of ``tilt_deg`` amplitude. Each scan is taken at
``gt_poses[i]`` (no motion distortion), or with ``sweep_s`` > 0 over a turn of the sensor while
the car moves (each point at its own time, ``Scan.time``; ``gt_poses[i]`` at mid-scan).

Drives that come back: ``start_m`` (where along the route frame 0 is), ``direction``
(``backward`` drives the route the other way) and ``drive_seed`` (the sensor noise) change the
drive, not the scene, which ``seed`` and ``route`` set (a ``loop`` or ``reverse`` route: its lap
does not depend on ``frames``). ``origin_pose`` is frame 0 in the scene's frame: the lidar pose of
the default drive's frame 0 (``start_m = 0``, forward), so two drives of one scene compare as
``origin_a^-1 @ origin_b @ gt_b``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING, Literal

import numpy as np

from caelo_graph.errors import ConfigError
from caelo_graph.se3 import inverse, matrix_from_euler_xyz
from caelo_graph.sim.raycast import (
    FRAME_RATE_HZ, MAX_RANGE_M, MIN_RANGE_M, N_BEAMS, N_COLUMNS, SENSOR_HEIGHT_M, RayCaster,
)
from caelo_graph.sim.routes import (
    LEAD_IN_M, ROUTES, Route, RoutePlan, build_path, build_route, speed_profile,
)
from caelo_graph.sim.scene import build_route_scene, build_scene
from caelo_graph.types import Scan

if TYPE_CHECKING:
    from caelo_graph.config import SyntheticConfig

logger = logging.getLogger(__name__)

#: A swept scan (``sweep_s`` > 0) is cast in this many groups of azimuth columns, each from its own
#: pose (200 columns, 36 deg and 10 ms of a 0.1 s turn each).
SWEEP_STEPS = 10


class SyntheticSequence:
    """A dataset like a KITTI sequence: ``len()``, ``[i] -> Scan``, lazily generated, deterministic.

    frames: number of scans (10 Hz). seed: scene, trajectory and noise seed.
    range_noise_m: standard deviation of the range noise (metres, along the ray).
    tilt_deg: amplitude of the smooth pitch and roll (degrees; both are 0 at frame 0).
    reflectance_noise: standard deviation of the per-point reflectance noise.
    route: ``open`` (default), ``loop`` or ``reverse`` (:mod:`caelo_graph.sim.routes`).
    start_m: arc length (metres) along the route of frame 0 (a ``loop`` or ``reverse`` route).
    direction: ``forward`` or ``backward`` (the route driven the other way, heading turned by pi).
    drive_seed: the sensor noise's seed (default ``seed``); the scene stays ``seed``'s.
    sweep_s: 0 (default): each scan taken in one instant at ``gt_poses[i]``; > 0: the turn takes
        ``sweep_s`` seconds, centred on the frame's time, in :data:`SWEEP_STEPS` steps of the
        azimuth columns, each cast from the sensor pose at its own time (the drive's continuous
        path); ``Scan.time`` holds each point's time from the scan's start, and ``gt_poses[i]`` is
        the pose at mid-scan (the reference time of :mod:`caelo_graph.frontend.deskew`).
    speed_mps: 0 (default): the route's speed profile (3-12 m/s); > 0: this speed +- 15 %.

    The trajectory and scene are built at construction, in time linear in ``frames``; scans are
    ray cast on access, frame ``i`` with noise from ``np.random.default_rng([seed, i])``, so
    ``seq[i]`` does not depend on which frames were generated before.
    """

    name: str = "synthetic"

    def __init__(
        self,
        frames: int = 100,
        seed: int = 0,
        range_noise_m: float = 0.01,
        *,
        tilt_deg: float = 0.5,
        reflectance_noise: float = 0.02,
        route: Route = "open",
        start_m: float = 0.0,
        direction: Literal["forward", "backward"] = "forward",
        drive_seed: int | None = None,
        sweep_s: float = 0.0,
        speed_mps: float = 0.0,
    ) -> None:
        if route not in ROUTES:
            raise ConfigError(f"synthetic.route: {route!r} is not one of {', '.join(ROUTES)}")
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ConfigError(f"synthetic.frames must be a positive integer, got {frames!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"synthetic.seed must be a non-negative integer, got {seed!r}")
        if not np.isfinite(range_noise_m) or range_noise_m < 0:
            raise ConfigError(f"synthetic.range_noise_m must be >= 0, got {range_noise_m!r}")
        if not np.isfinite(tilt_deg) or abs(tilt_deg) > 10:
            raise ConfigError(f"synthetic tilt_deg must be within [-10, 10], got {tilt_deg!r}")
        _check_drive(route, start_m, direction, drive_seed)
        if not np.isfinite(sweep_s) or not 0 <= sweep_s <= 1:
            raise ConfigError(f"synthetic.sweep_s must be within [0, 1] s, got {sweep_s!r}")
        if not np.isfinite(speed_mps) or not 0 <= speed_mps <= 60:
            raise ConfigError(f"synthetic.speed_mps must be within [0, 60], got {speed_mps!r}")
        self.sweep_s, self.speed_mps = float(sweep_s), float(speed_mps)
        #: Whether the scans are free of motion distortion (each taken in one instant).
        self.motion_compensated = self.sweep_s == 0
        self.frames = int(frames)
        self.seed = int(seed)
        self.drive_seed = self.seed if drive_seed is None else int(drive_seed)
        self.start_m = float(start_m)
        self.direction = direction
        self.range_noise_m = float(range_noise_m)
        self.reflectance_noise = float(reflectance_noise)
        self.route: Route = route
        dt = 1.0 / FRAME_RATE_HZ
        rng = np.random.default_rng([self.seed, 0x5CE2E])
        plan = None
        reach = self.frames * dt * max(12.0, 1.2 * self.speed_mps) + 10.0
        s0 = 0.0
        if route == "open":
            self.path = build_path(rng, length_m=reach)
        else:
            plan, s0 = _drive_plan(route, rng, reach, self.start_m, direction)
            self.path = plan.path
        #: Length of one lap (metres) of a closed route; None for the open one.
        self.lap_length_m: float | None = None if plan is None else plan.lap_m
        sign = -1.0 if direction == "backward" else 1.0
        self._s = speed_profile(rng, self.path, self.frames, dt, start_m=s0, sign=sign,
                                speed_mps=self.speed_mps)
        self._w = rng.uniform(0.3, 1.2, size=4)  # rad/s; zero phase so frame 0 is level
        self._tilt = np.deg2rad(tilt_deg)
        T = self._poses_at(np.arange(self.frames) * dt)
        self._T_map_lidar = T
        level = np.eye(4)
        level[2, 3] = SENSOR_HEIGHT_M  # the default drive's frame 0: s = 0, heading +x, level
        self._origin = inverse(level) @ T[0]
        self._T_world_map = inverse(T[0])
        self._gt = self._T_world_map @ T
        if plan is None:
            self.scene = build_scene(rng, self.path, (-LEAD_IN_M, float(self._s[-1]) + 90.0))
        else:
            self.scene = build_route_scene(rng, plan)
        self._caster = RayCaster(self.scene)
        logger.debug(
            "synthetic route=%s seed=%d frames=%d path=%.1f m objects=%s",
            self.route, self.seed, self.frames, self.path_length_m, self.scene.counts,
        )

    def _poses_at(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 4, 4) T_map_lidar at times ``t`` (s; frame i at ``i / 10``): the arc length
        linear between frames (extended at the ends), the pitch and roll waves at ``t``."""
        dt = 1.0 / FRAME_RATE_HZ
        frame_t = np.arange(self.frames) * dt
        s = np.interp(t, frame_t, self._s)
        if self.frames > 1:
            v0, v1 = (self._s[1] - self._s[0]) / dt, (self._s[-1] - self._s[-2]) / dt
            s = np.where(t < 0, self._s[0] + v0 * t, np.where(t > frame_t[-1], self._s[-1] + v1 * (t - frame_t[-1]), s))
        xy, yaw = self.path.at(s)
        if self.direction == "backward":
            yaw = yaw + np.pi
        w, tilt = self._w, self._tilt
        pitch = tilt * (0.7 * np.sin(w[0] * t) + 0.3 * np.sin(w[1] * t))
        roll = 0.8 * tilt * (0.6 * np.sin(w[2] * t) + 0.4 * np.sin(w[3] * t))
        T = np.tile(np.eye(4), (len(t), 1, 1))
        for k in range(len(t)):
            T[k, :3, :3] = matrix_from_euler_xyz(np.array([roll[k], pitch[k], yaw[k]]))
        T[:, :2, 3] = xy
        T[:, 2, 3] = SENSOR_HEIGHT_M
        return T

    def _cast_swept(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ranges and surface ids (64, 2000) of scan i taken over ``sweep_s``, and the (2000,) time
        of each column from the scan's start: columns in :data:`SWEEP_STEPS` groups (the turn runs
        with the column index, azimuth -pi to pi), each group cast from the pose at its mid-time."""
        edges = np.linspace(0, N_COLUMNS, SWEEP_STEPS + 1).astype(int)
        mid = (np.arange(SWEEP_STEPS) + 0.5) / SWEEP_STEPS * self.sweep_s
        poses = self._poses_at(i / FRAME_RATE_HZ - 0.5 * self.sweep_s + mid)
        ranges = np.full((N_BEAMS, N_COLUMNS), np.inf)
        sid = np.zeros((N_BEAMS, N_COLUMNS), np.int64)
        col_time = np.zeros(N_COLUMNS)
        for g in range(SWEEP_STEPS):
            r, s = self._caster.cast(poses[g])
            cols = slice(edges[g], edges[g + 1])
            ranges[:, cols], sid[:, cols], col_time[cols] = r[:, cols], s[:, cols], mid[g]
        return ranges, sid, col_time

    def __len__(self) -> int:
        return self.frames

    def __iter__(self) -> Iterator[Scan]:
        for i in range(self.frames):
            yield self[i]

    @property
    def gt_poses(self) -> np.ndarray:
        """(N, 4, 4) float64 ``T_w_lidar_i``; the world frame is frame 0's lidar frame."""
        return self._gt.copy()

    @property
    def T_world_map(self) -> np.ndarray:
        """(4, 4) float64: the scene's map frame (ground z = 0) in the world frame of gt_poses."""
        return self._T_world_map.copy()

    @property
    def origin_pose(self) -> np.ndarray:
        """(4, 4) float64: frame 0's lidar pose in the scene's frame (the lidar frame of frame 0
        of the drive with ``start_m = 0``, ``forward``); the identity for that drive."""
        return self._origin.copy()

    @property
    def stamps(self) -> np.ndarray:
        """(N,) float64 seconds, ``i / 10``."""
        return np.arange(self.frames) / FRAME_RATE_HZ

    @property
    def arc_length_m(self) -> np.ndarray:
        """(N,) float64 distance (metres) of every frame along the road from frame 0 (``path.s``);
        for a closed route, ``arc_length_m % lap_length_m`` is the place on the lap."""
        return self._s.copy()

    @property
    def path_length_m(self) -> float:
        """Driven distance (metres) from frame 0 to the last frame along the GT positions."""
        p = self._gt[:, :3, 3]
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))

    def _index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"synthetic sequence indices must be integers, got {type(i).__name__}")
        j = int(i) + (self.frames if i < 0 else 0)
        if not 0 <= j < self.frames:
            raise IndexError(f"frame {i} out of range for a synthetic sequence of {self.frames}")
        return j

    def scan_with_labels(self, i: int) -> tuple[Scan, np.ndarray]:
        """Scan ``i`` and the (N,) int64 surface kind of every point (index into ``KINDS``)."""
        i = self._index(i)
        rng = np.random.default_rng([self.drive_seed, i])
        if self.sweep_s > 0:
            t, sid, col_time = self._cast_swept(i)
        else:
            t, sid = self._caster.cast(self._T_map_lidar[i])
        noise = rng.standard_normal(t.shape) * self.range_noise_m
        r = t + noise
        valid = np.isfinite(t) & (r >= MIN_RANGE_M) & (r <= MAX_RANGE_M)
        pts = self._caster.dirs[valid] * r[valid][:, None]
        point_time = None
        if self.sweep_s > 0:
            point_time = np.broadcast_to(col_time, t.shape)[valid].astype(np.float32)
        surf = sid[valid]
        refl = self._caster.surface_refl[surf]
        refl = refl + rng.standard_normal(len(refl)) * self.reflectance_noise
        intensity = np.clip(refl, 0.0, 1.0).astype(np.float32)
        scan = Scan(index=i, stamp=i / FRAME_RATE_HZ, points=pts.astype(np.float64),
                    intensity=intensity, time=point_time)
        return scan, self._caster.surface_kind[surf]

    def __getitem__(self, i: int) -> Scan:
        """Scan ``i``: points (N, 3) float64, lidar frame at ``gt_poses[i]``; intensity (N,) f32."""
        return self.scan_with_labels(i)[0]


def from_config(syn: "SyntheticConfig") -> SyntheticSequence:
    """The drive that a ``synthetic`` config section describes (``drive_seed = -1``: ``seed``)."""
    return SyntheticSequence(
        frames=syn.frames, seed=syn.seed, range_noise_m=syn.range_noise_m, route=syn.route,
        start_m=syn.start_m, direction=syn.direction,
        drive_seed=None if syn.drive_seed < 0 else syn.drive_seed,
        sweep_s=getattr(syn, "sweep_s", 0.0), speed_mps=getattr(syn, "speed_mps", 0.0),
    )


def _check_drive(route: Route, start_m: float, direction: str, drive_seed: int | None) -> None:
    """One-line :class:`ConfigError` for a drive the scene cannot take."""
    if direction not in ("forward", "backward"):
        raise ConfigError(f"synthetic.direction: {direction!r} is not one of forward, backward")
    if not np.isfinite(start_m) or start_m < 0:
        raise ConfigError(f"synthetic.start_m must be >= 0, got {start_m!r}")
    if drive_seed is not None and (isinstance(drive_seed, bool) or not isinstance(drive_seed, (int, np.integer))
                                   or drive_seed < 0):
        raise ConfigError(f"synthetic.drive_seed must be a non-negative integer, got {drive_seed!r}")
    if route == "open" and (start_m != 0 or direction != "forward"):
        raise ConfigError("synthetic.start_m and synthetic.direction need a route that comes back "
                          "(route: loop or reverse); the open road is laid as long as one drive needs")


def _drive_plan(route: Route, rng: np.random.Generator, reach: float, start_m: float, direction: str
                ) -> tuple[RoutePlan, float]:
    """The plan of a ``loop`` or ``reverse`` route and frame 0's arc length on its path.

    The plan's draws from ``rng`` do not depend on its length, so the plan is built once to learn
    the lap, then again from the same generator state as long as the drive needs (the path covers
    one lap behind s = 0): a backward drive starts whole laps further on, at the same place."""
    state = rng.bit_generator.state
    plan = build_route(route, rng, length_m=reach)
    if start_m == 0 and direction == "forward":
        return plan, 0.0
    lap = float(plan.lap_m)
    s0 = start_m % lap
    if direction == "backward":
        s0 += lap * np.ceil(reach / lap)
    after = rng.bit_generator.state
    rng.bit_generator.state = state
    plan = build_route(route, rng, length_m=s0 + reach)
    assert rng.bit_generator.state == after
    return plan, s0
