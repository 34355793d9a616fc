"""A simulated Velodyne HDL-64E driving through a procedural street scene (``--seq synthetic``).

The simulation is deterministic from its seed and has exact ground truth, so it serves the
known-answer tests and the long drives (>= 500 frames, >= 300 m) that the short real KITTI
snippets can't give.

Frames
------
- *map* frame (internal): ground plane ``z = 0``, x/y horizontal; the scene is built in it.
- *lidar* frame: x forward, y left, z up; the sensor sits ``SENSOR_HEIGHT_M`` above the ground.
- *world* frame of ``gt_poses``: frame 0's lidar pose is the identity, so the ground is
  ``z = -1.73`` there (frame 0 has no pitch or roll).

Sensor model (HDL-64E, simplified)
----------------------------------
64 beams with elevations evenly spread over [-24.8, +2.0] degrees, 2000 azimuth columns
(0.18 degrees), 10 Hz, range noise ``N(0, range_noise_m)`` along the ray, returns kept in
[2, 80] m, no motion distortion (each scan is taken at ``gt_poses[i]``). Reflectance is a value per
surface (kind plus a per-object offset) plus small noise, float32 in [0, 1].

Routes (``route``, config ``synthetic.route``)
---------------------------------------------
- ``open`` (default): straights and curves (radius 15-40 m) laid so that the road keeps 30 m
  away from itself (:func:`build_path`): it never comes back. Its length follows ``frames``.
- ``loop``: a closed circuit, a rounded rectangle (long sides 75-110 m, short sides from 15 m,
  corner radii 15-30 m, left or right round; 330-555 m a lap) with smoothed curvature; frame 0
  is in the middle of a long side. The drive goes round and round: laps repeat exactly (same
  road, same objects), so a drive longer than a lap passes its start again in the same direction
  and goes on over the first part of the lap. A lap takes 500-670 frames (seeds 0-39; 8 m/s on
  average, slower in the corners); fewer frames than a lap never get back to the start.
- ``reverse``: a street (110-320 m, 2-3 curves of radius 30-60 m) driven out on its right lane, a
  left turnaround at its end (a circle of radius 10 m with 12 m flares, 92 m), back along the
  opposite lane (2.5 m from the first: :data:`LANE_HALF_M` either side of the street's centre
  line), then a turnaround at the start end and out again: that lap repeats exactly. Frame 0 is
  30 m into the outbound lane. A lap is 400-820 m; back past frame 0 after 480-760 frames
  (seeds 0-39); fewer frames end on the way out or back.

``frames`` decides how far every route drives, at 3-12 m/s (slower in curves: lateral acceleration
<= 3 m/s^2); ``SyntheticSequence.lap_length_m`` is a closed route's lap, ``arc_length_m`` each
frame's distance along the road.

Scene
-----
Generated along the trajectory (both sides of the road): building facades with gaps, setbacks,
varying depths and heights, low walls in some gaps, parked cars (body + cabin boxes), poles, traffic
signs, trees (trunk cylinder + crown sphere), bins and bollards. Every object keeps a clearance from
the whole driven path (also where the path comes back near itself), so nothing sits on the road.
The closed routes are furnished once, along one lap (the loop) or along the street and the
outsides of the turnarounds (reverse; a tree on each turnaround's island), and every object lies
within its stretch: where the road is driven again, the same objects are seen again, none twice.

Ray casting is vectorised numpy: objects are culled by distance to the sensor, and each object is
only tested against the beams and azimuth columns its bounding angles cover (slab method for
yaw-rotated boxes, analytic cylinders and spheres, the ground plane for every ray). About 10-25 ms
of casting per 128k-ray frame on one core.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from caelo_graph.errors import ConfigError
from caelo_graph.se3 import inverse, matrix_from_euler_xyz
from caelo_graph.types import Scan

logger = logging.getLogger(__name__)

N_BEAMS = 64
N_COLUMNS = 2000
ELEVATION_MIN_DEG = -24.8
ELEVATION_MAX_DEG = 2.0
AZIMUTH_STEP_DEG = 360.0 / N_COLUMNS  # 0.18
FRAME_RATE_HZ = 10.0
MIN_RANGE_M = 2.0
MAX_RANGE_M = 80.0
SENSOR_HEIGHT_M = 1.73

#: Surface kinds: index -> (name, base reflectance).
KINDS: tuple[tuple[str, float], ...] = (
    ("ground", 0.22),
    ("building", 0.45),
    ("wall", 0.38),
    ("car", 0.70),
    ("pole", 0.60),
    ("sign", 0.90),
    ("trunk", 0.30),
    ("crown", 0.35),
    ("bin", 0.50),
)
KIND_INDEX = {name: k for k, (name, _) in enumerate(KINDS)}

# Lateral layout from the path's centre line (metres).
_ROAD_HALF_M = 3.3  # driving lanes: nothing comes closer to the centre line than this
_CAR_OFFSET_M = 4.8  # parking lane
_SIDEWALK_M = (5.9, 8.3)
_FACADE_M = 8.8  # nearest facade line (plus a random setback)

_PATH_DS_M = 0.25  # dense path sampling
_LEAD_IN_M = 80.0  # straight road behind frame 0, so frame 0 sees structure all around
_LEAD_OUT_M = 120.0


def beam_elevations_deg() -> np.ndarray:
    """(64,) float64 beam elevations in degrees, evenly spread over [-24.8, 2.0], ascending."""
    return np.linspace(ELEVATION_MIN_DEG, ELEVATION_MAX_DEG, N_BEAMS)


def column_azimuths_rad() -> np.ndarray:
    """(2000,) float64 column azimuths in radians in (-pi, pi), ascending, 0.18 degrees apart."""
    step = np.deg2rad(AZIMUTH_STEP_DEG)
    return -np.pi + (np.arange(N_COLUMNS) + 0.5) * step


def _ray_directions() -> np.ndarray:
    """(64, 2000, 3) float64 unit ray directions in the lidar frame (beam-major)."""
    el = np.deg2rad(beam_elevations_deg())[:, None]
    az = column_azimuths_rad()[None, :]
    return np.stack(
        np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1
    )


@dataclass(frozen=True)
class Path2D:
    """The road centre line, densely sampled in arc length (map frame, metres / radians).

    s: (M,) arc length, starting at ``-_LEAD_IN_M`` (s = 0 is frame 0's position).
    xy: (M, 2) positions; yaw: (M,) unwrapped heading; curvature: (M,) 1/m (signed, left positive).
    """

    s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    curvature: np.ndarray

    @functools.cached_property
    def _columns(self) -> tuple[np.ndarray, np.ndarray]:
        """Contiguous copies of ``xy[:, 0]`` and ``xy[:, 1]``: ``np.interp`` would copy the strided
        columns on every call, O(M) per query (quadratic over a scene's objects)."""
        return np.ascontiguousarray(self.xy[:, 0]), np.ascontiguousarray(self.xy[:, 1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 2) and headings (K,) at arc lengths ``s`` (K,), linearly interpolated."""
        s = np.asarray(s, dtype=np.float64)
        xs, ys = self._columns
        x = np.interp(s, self.s, xs)
        y = np.interp(s, self.s, ys)
        return np.stack([x, y], axis=-1), np.interp(s, self.s, self.yaw)


@dataclass(frozen=True)
class Scene:
    """Procedural street scene in the map frame (ground plane z = 0), metres.

    Boxes (yaw-rotated about z): box_center (B, 3), box_half (B, 3) half extents in the box frame,
    box_yaw (B,) radians, box_kind (B,) int64 index into ``KINDS``, box_reflectance (B,) in [0, 1].
    Vertical cylinders: cyl_xy (C, 2) axis position, cyl_radius (C,), cyl_z (C, 2) bottom and top,
    cyl_kind (C,), cyl_reflectance (C,). Spheres: sph_center (S, 3), sph_radius (S,), sph_kind (S,),
    sph_reflectance (S,).
    """

    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    box_kind: np.ndarray
    box_reflectance: np.ndarray
    cyl_xy: np.ndarray
    cyl_radius: np.ndarray
    cyl_z: np.ndarray
    cyl_kind: np.ndarray
    cyl_reflectance: np.ndarray
    sph_center: np.ndarray
    sph_radius: np.ndarray
    sph_kind: np.ndarray
    sph_reflectance: np.ndarray

    @property
    def counts(self) -> dict[str, int]:
        """Number of objects per kind name (for logs and tests)."""
        kinds = np.concatenate([self.box_kind, self.cyl_kind, self.sph_kind])
        return {name: int(np.sum(kinds == k)) for k, (name, _) in enumerate(KINDS) if k > 0}


# --------------------------------------------------------------------------------------------------
# Trajectory
# --------------------------------------------------------------------------------------------------


def _moving_average(x: np.ndarray, width: int) -> np.ndarray:
    if width <= 1:
        return x
    pad = width // 2
    xp = np.pad(x, (pad, width - 1 - pad), mode="edge")
    c = np.cumsum(np.concatenate([[0.0], xp]))
    return (c[width:] - c[:-width]) / width


def _moving_min(x: np.ndarray, before: int, after: int) -> np.ndarray:
    xp = np.pad(x, (before, after), mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(xp, before + after + 1)
    return win.min(axis=1)


def _trace(x: float, y: float, yaw: float, segs: list[tuple[float, float]], ds: float = 1.0
           ) -> tuple[np.ndarray, float, float, float]:
    """Coarse (K, 2) samples of segments (length, curvature) from a start pose, and the end pose."""
    pts = []
    for length, kappa in segs:
        n = max(1, int(np.ceil(length / ds)))
        h = length / n
        yaws = yaw + kappa * h * (np.arange(n) + 0.5)
        steps = h * np.stack([np.cos(yaws), np.sin(yaws)], axis=-1)
        xy = np.array([x, y]) + np.cumsum(steps, axis=0)
        pts.append(xy)
        x, y, yaw = float(xy[-1, 0]), float(xy[-1, 1]), yaw + kappa * length
    return np.concatenate(pts), x, y, yaw


#: A candidate road piece should keep this far (metres) from the road already laid.
_KEEP_AWAY_M = 30.0
#: The newest coarse samples of the laid road that a candidate may come near (it starts there).
_RECENT_SAMPLES = 40


class _LaidRoad:
    """The coarse samples of the road laid so far, for :func:`build_path`'s keep-away score.

    Of the samples ``laid[k]`` (1 m apart, in laying order) only the even-indexed ones older than
    the newest :data:`_RECENT_SAMPLES` count. They are binned in a grid of square cells a bit
    wider than :data:`_KEEP_AWAY_M`, so a query looks at its own and the 8 neighbouring cells only:
    laying a road of length L costs O(L), not O(L^2) as a scan of every laid sample per
    candidate did (that scan is kept as the test oracle in ``tests/test_synthetic.py``). The
    score is the same to the bit: the same squared distances are compared with the same bound.
    """

    CELL_M = 32.0  # > _KEEP_AWAY_M, with margin for rounding in floor(xy / cell)

    def __init__(self) -> None:
        self._pending: list[np.ndarray] = []  # laid samples from index _binned on, (K_i, 2) each
        self._n = 0  # samples laid
        self._binned = 0  # samples [0, _binned) are dealt with (the even ones are in the grid)
        self._cells: dict[tuple[int, int], list[np.ndarray]] = {}  # binned samples per cell

    def extend(self, pts: np.ndarray) -> None:
        """Append the (K, 2) coarse samples of the piece just laid (map frame, metres)."""
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        self._pending.append(pts)
        self._n += len(pts)

    def _sync(self) -> None:
        """Bin the even-indexed samples that have become older than the newest _RECENT_SAMPLES."""
        stop = max(self._n - _RECENT_SAMPLES, 0)
        if stop <= self._binned:
            return
        tail = np.concatenate(self._pending)  # samples _binned .. _n - 1
        first_even = self._binned % 2  # offset in ``tail`` of the first even global index
        new = tail[first_even : stop - self._binned : 2]
        self._pending = [tail[stop - self._binned :]]
        self._binned = stop
        keys = np.floor(new / self.CELL_M).astype(np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        uniq, first, count = np.unique(keys[order], axis=0, return_index=True, return_counts=True)
        for k, a, c in zip(uniq, first, count):
            self._cells.setdefault((int(k[0]), int(k[1])), []).append(new[order[a : a + c]])

    def near_fraction(self, pts: np.ndarray) -> float:
        """Fraction of ``pts[::2]`` ((K, 2) metres) nearer than _KEEP_AWAY_M to an old sample."""
        self._sync()
        if not self._cells:
            return 0.0
        q = pts[::2]
        near = np.zeros(len(q), dtype=bool)
        keys = np.floor(q / self.CELL_M).astype(np.int64)
        for i, j in {(int(a), int(b)) for a, b in keys}:
            cand = [
                part
                for di in (-1, 0, 1)
                for dj in (-1, 0, 1)
                for part in self._cells.get((i + di, j + dj), ())
            ]
            if not cand:
                continue
            rows = np.flatnonzero((keys[:, 0] == i) & (keys[:, 1] == j))
            old = np.concatenate(cand)
            d2 = np.min(np.sum((q[rows, None, :] - old[None, :, :]) ** 2, -1), axis=1)
            near[rows] = d2 < _KEEP_AWAY_M**2
        return float(np.mean(near))


def build_path(rng: np.random.Generator, length_m: float) -> Path2D:
    """Straights and curves (radius 15-40 m) with smoothed curvature (clothoid-like transitions).

    The first curve turns by more than 95 degrees: a drive past it changes heading by > 90 degrees.
    Each next curve + straight is the best of a few random candidates (both turn directions) at
    keeping 30 m away from the road already laid (:class:`_LaidRoad`), so the drive does not run
    alongside itself. Cost: linear in ``length_m``.
    """
    # (length m, curvature 1/m); the lead-in is straight.
    segs: list[tuple[float, float]] = [(_LEAD_IN_M + rng.uniform(20.0, 50.0), 0.0)]
    pts0, x, y, yaw = _trace(0.0, 0.0, 0.0, segs)
    laid = _LaidRoad()
    laid.extend(pts0)
    total = segs[0][0]
    first = True
    sign = float(rng.choice([-1.0, 1.0]))
    while total < _LEAD_IN_M + length_m + _LEAD_OUT_M:
        best = None
        for _ in range(3):
            radius = rng.uniform(15.0, 40.0)
            angle = np.deg2rad(rng.uniform(95.0, 120.0) if first else rng.uniform(35.0, 120.0))
            straight = rng.uniform(25.0, 90.0)
            # Prefer alternating turn directions; try the other one as well.
            for sgn in ((-sign, sign) if rng.random() < 0.7 else (sign, -sign)):
                cand = [(radius * angle, sgn / radius), (straight, 0.0)]
                pts, *end = _trace(x, y, yaw, cand)
                score = laid.near_fraction(pts)
                if best is None or score < best[0]:
                    best = (score, cand, pts, end)
        _, cand, pts, (x, y, yaw) = best
        sign = float(np.sign(cand[0][1]))
        first = False
        segs.extend(cand)
        laid.extend(pts)
        total += cand[0][0] + cand[1][0]
    n = int(np.ceil(total / _PATH_DS_M)) + 1
    s = np.arange(n) * _PATH_DS_M
    bounds = np.cumsum([0.0] + [L for L, _ in segs])
    seg = np.clip(np.searchsorted(bounds, s, "right") - 1, 0, len(segs) - 1)
    kappa = np.array([k for _, k in segs])[seg]
    kappa = _moving_average(kappa, int(round(8.0 / _PATH_DS_M)))
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * _PATH_DS_M)])
    mid = 0.5 * (yaw[1:] + yaw[:-1])
    step = _PATH_DS_M * np.stack([np.cos(mid), np.sin(mid)], axis=-1)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    # Shift so that s = 0 (frame 0) sits at the origin heading along +x (the lead-in is straight).
    i0 = int(round(_LEAD_IN_M / _PATH_DS_M))
    xy = xy - xy[i0]
    yaw = yaw - yaw[i0]
    return Path2D(s=s - s[i0], xy=xy, yaw=yaw, curvature=kappa)


def _speed_profile(
    rng: np.random.Generator, path: Path2D, frames: int, dt: float
) -> np.ndarray:
    """Arc length (frames,) of every frame: smooth speed in [3, 12] m/s, slower in tight curves."""
    t1, t2 = rng.uniform(25.0, 45.0), rng.uniform(8.0, 15.0)
    p1, p2 = rng.uniform(0.0, 2 * np.pi, size=2)
    # Lateral acceleration limit (3 m/s^2) before and through the curves, smoothed along the path.
    v_lim = np.sqrt(3.0 / np.maximum(np.abs(path.curvature), 1e-6))
    v_lim = _moving_min(v_lim, int(15.0 / _PATH_DS_M), int(30.0 / _PATH_DS_M))
    v_lim = _moving_average(v_lim, int(20.0 / _PATH_DS_M))
    s = np.zeros(frames)
    for k in range(1, frames):
        t = (k - 1) * dt
        wave = 0.6 * np.sin(2 * np.pi * t / t1 + p1) + 0.4 * np.sin(2 * np.pi * t / t2 + p2)
        v = 8.0 + 4.0 * wave
        v = min(v, float(np.interp(s[k - 1], path.s, v_lim)))
        s[k] = s[k - 1] + float(np.clip(v, 3.0, 12.0)) * dt
    return s


# --------------------------------------------------------------------------------------------------
# Routes that come back: a closed circuit (loop) and a street driven out and back (reverse)
# --------------------------------------------------------------------------------------------------

Route = Literal["open", "loop", "reverse"]
ROUTES: tuple[str, ...] = get_args(Route)

_SMOOTH_M = 8.0  # curvature smoothing (clothoid-like transitions), as build_path's
_FINE_DS_M = 0.05  # the reverse route's pieces are built this finely, then resampled
#: Reverse route: the two lanes lie this far either side of the street's centre line, so the two
#: passes are 2.5 m apart (a narrow two-lane street; a revisit stays within 3 m).
LANE_HALF_M = 1.25
_TURN_RADIUS_M = 10.0  # reverse route: radius of the turnaround's circle
_FLARE_RADIUS_M = 12.0  # ... of the right-hand flares into and out of it
_TURN_STRAIGHT_M = 10.0  # ... straight past the street's end before and after it
_REVERSE_START_M = 30.0  # frame 0 this far along the outbound lane (street behind it too)


@dataclass(frozen=True)
class RoutePlan:
    """A drive's road and what to furnish (map frame, metres; s = 0 at frame 0's position).

    path: the driven centre line, frame 0 at the origin heading +x; for a closed route it repeats
        with period ``lap_m`` (positions exactly; the heading grows by 2 pi a lap).
    lap_m: length of one lap (None for the open route).
    streets: the stretches :func:`build_route_scene` lines with objects, each once.
    clearance_xy: (K, 2) the whole road (one lap), from which every object keeps its clearance.
    islands: (I, 2) centres of the reverse route's turnaround circles (a tree stands on each).
    """

    path: Path2D
    lap_m: float | None
    streets: tuple[Street, ...]
    clearance_xy: np.ndarray
    islands: np.ndarray


def _cell_curvature(segs: list[tuple[float, float]], n: int, ds: float, periodic: bool
                    ) -> np.ndarray:
    """Mean curvature (1/m) of segments (length m, curvature 1/m) over the cells
    ``[k ds - ds/2, k ds + ds/2]``, k = 0..n-1: each curve turns by exactly its angle in total.
    ``periodic``: the segments form one lap, cells wrap around; else the ends are extended flat."""
    bounds = np.cumsum([0.0] + [length for length, _ in segs])
    theta = np.cumsum([0.0] + [length * k for length, k in segs])
    edges = (np.arange(n + 1) - 0.5) * ds
    if periodic:
        laps = np.floor(edges / bounds[-1])
        turning = np.interp(edges - laps * bounds[-1], bounds, theta) + laps * theta[-1]
    else:
        turning = np.interp(edges, bounds, theta)
    return np.diff(turning) / ds


def _smooth(x: np.ndarray, ds: float, periodic: bool) -> np.ndarray:
    """Centred moving average over ~``_SMOOTH_M`` (an odd number of samples, so symmetric)."""
    width = int(round(_SMOOTH_M / ds)) | 1
    pad = width // 2
    xp = np.pad(x, pad, mode="wrap" if periodic else "edge")
    c = np.cumsum(np.concatenate([[0.0], xp]))
    return (c[width:] - c[:-width]) / width


def _integrate(kappa: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """Heading (n,) and positions (n, 2) of samples ``ds`` apart with curvature ``kappa`` (n,),
    from the origin heading +x (trapezoidal heading, midpoint positions, as build_path)."""
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = 0.5 * (yaw[1:] + yaw[:-1])
    step = ds * np.stack([np.cos(mid), np.sin(mid)], -1)
    return yaw, np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])


def _place(xy: np.ndarray, yaw: np.ndarray, x0: np.ndarray, yaw0: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """A piece built from the origin heading +x, moved to start at ``x0`` heading ``yaw0``."""
    c, s = np.cos(yaw0), np.sin(yaw0)
    return xy @ np.array([[c, s], [-s, c]]) + x0, yaw + yaw0


def _tile(lap_xy: np.ndarray, lap_yaw: np.ndarray, lap_kappa: np.ndarray, ds: float, turn: float,
          length_m: float) -> Path2D:
    """A Path2D of whole laps (samples ``ds`` apart, sample 0 at s = 0), one lap behind s = 0 and
    on to beyond ``length_m``: positions repeat exactly, the heading grows by ``turn`` a lap."""
    m = len(lap_xy)
    k = np.arange(-m, int(np.ceil(length_m / ds)) + 2 * m)
    lap, idx = np.divmod(k, m)
    return Path2D(s=k * ds, xy=lap_xy[idx], yaw=lap_yaw[idx] + lap * turn, curvature=lap_kappa[idx])


def _loop_lap(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """One lap of a rounded rectangle: (xy (M, 2), yaw (M,), curvature (M,), ds, turn).

    Long sides 75-110 m, short sides from 15 m, four 90-degree corners of radius 15-30 m each,
    turning left or right; starts (origin, heading +x) in the middle of a long side. The two sides
    after the first corners are sized so that the lap closes; the closing error of the smoothed
    curvature is then iterated away, and what is left (sub-millimetre) spread along the lap.
    """
    sign = float(rng.choice([-1.0, 1.0]))
    r = rng.uniform(15.0, 30.0, size=4)
    a1, b1 = rng.uniform(75.0, 110.0), rng.uniform(45.0, 70.0)
    # Closure with sharp corners: each corner moves (r, r) in its own frame.
    a2 = a1 + r[0] - r[1] - r[2] + r[3]
    b2 = b1 + r[0] + r[1] - r[2] - r[3]
    quarter = np.pi / 2
    for _ in range(4):
        corner = [(quarter * radius, sign / radius) for radius in r]
        segs = [(a1 / 2, 0.0), corner[0], (b1, 0.0), corner[1], (a2, 0.0), corner[2], (b2, 0.0),
                corner[3], (a1 / 2, 0.0)]
        total = sum(length for length, _ in segs)
        m = int(round(total / _PATH_DS_M))
        ds = total / m
        kappa = _smooth(_cell_curvature(segs, m, ds, periodic=True), ds, periodic=True)
        yaw, xy = _integrate(np.append(kappa, kappa[0]), ds)
        err = xy[-1] - xy[0]
        # a2 runs along -x; b2 along -y (left circuit) or +y (right): lengthen them to close.
        a2 += err[0]
        b2 += sign * err[1]
    xy = xy[:-1] - np.outer(np.arange(m) / m, err)
    return xy, yaw[:-1], kappa, ds, float(2 * np.pi * sign)


def _turnaround(gap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A left turnaround from the right lane into the opposite one ``gap`` m to its left.

    ``_TURN_STRAIGHT_M`` straight on, a right flare (radius ``_FLARE_RADIUS_M``) of angle alpha, a
    left circle (radius ``_TURN_RADIUS_M``) of pi + 2 alpha, a right flare of alpha, the straight
    again; alpha solved (bisection) so that it ends ``gap`` to the left heading back (about 54
    degrees for 2.5 m: a 92 m piece reaching 38 m past its start, 20 m wide). Returns
    (xy (n, 2), yaw (n,), curvature (n,), ds) from the origin heading +x; the curvature profile is
    symmetric, so the end lies at x = 0 (to rounding).
    """

    def build(alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        rf, rt = _FLARE_RADIUS_M, _TURN_RADIUS_M
        flare = (rf * alpha, -1.0 / rf)
        segs = [(_TURN_STRAIGHT_M, 0.0), flare, (rt * (np.pi + 2 * alpha), 1.0 / rt), flare,
                (_TURN_STRAIGHT_M, 0.0)]
        total = sum(length for length, _ in segs)
        n = int(round(total / _FINE_DS_M))
        ds = total / n
        kappa = _smooth(_cell_curvature(segs, n + 1, ds, periodic=False), ds, periodic=False)
        yaw, xy = _integrate(kappa, ds)
        return xy, yaw, kappa, ds

    lo, hi = 0.0, np.pi / 2  # the end's lateral offset falls from ~2 radii (alpha 0) to below 0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if build(mid)[0][-1, 1] > gap else (lo, mid)
    return build(0.5 * (lo + hi))


def _street(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The reverse route's street centre line: (xy (n, 2), yaw (n,), curvature (n,), ds).

    A straight of 40-55 m, then 2-3 curves (radius 30-60 m, 20-45 degrees, alternating) each
    followed by a straight of 25-50 m: 110-320 m, starting and ending straight."""
    segs: list[tuple[float, float]] = [(rng.uniform(40.0, 55.0), 0.0)]
    sign = float(rng.choice([-1.0, 1.0]))
    for _ in range(int(rng.integers(2, 4))):
        radius, angle = rng.uniform(30.0, 60.0), np.deg2rad(rng.uniform(20.0, 45.0))
        segs += [(radius * angle, sign / radius), (rng.uniform(25.0, 50.0), 0.0)]
        sign = -sign
    total = sum(length for length, _ in segs)
    n = int(round(total / _FINE_DS_M))
    ds = total / n
    kappa = _smooth(_cell_curvature(segs, n + 1, ds, periodic=False), ds, periodic=False)
    yaw, xy = _integrate(kappa, ds)
    return xy, yaw, kappa, ds


def _loop_plan(rng: np.random.Generator, length_m: float) -> RoutePlan:
    """The closed circuit of :func:`_loop_lap`, furnished once along one lap."""
    xy, yaw, kappa, ds, turn = _loop_lap(rng)
    path = _tile(xy, yaw, kappa, ds, turn, length_m)
    lap = len(xy) * ds
    return RoutePlan(path=path, lap_m=lap, streets=(Street(path, (0.0, lap)),), clearance_xy=xy,
                     islands=np.zeros((0, 2)))


def _reverse_plan(rng: np.random.Generator, length_m: float) -> RoutePlan:
    """Out along a street (:func:`_street`) on its right lane, a left turnaround at its end
    (:func:`_turnaround`), back along the other lane, a turnaround at its start, and so on (one
    lap: twice the street and two turnarounds). Frame 0 is ``_REVERSE_START_M`` into the outbound
    lane. The street is furnished once (its objects ``LANE_HALF_M`` further out than on the open
    drive, so each lane sees them as near as there), each turnaround on its outside, with a tree
    on its island."""
    d = LANE_HALF_M
    cxy, cyaw, ckap, du = _street(rng)
    normal = np.stack([-np.sin(cyaw), np.cos(cyaw)], -1)
    # Outbound: right of the centre line. Back: left of it, driven the other way.
    out_xy, out_kap = cxy - d * normal, ckap / (1.0 + d * ckap)
    back_xy, back_yaw = (cxy + d * normal)[::-1], (cyaw + np.pi)[::-1]
    back_kap = (-ckap / (1.0 - d * ckap))[::-1]
    txy, tyaw, tkap, dv = _turnaround(2 * d)
    a_xy, a_yaw = _place(txy, tyaw, out_xy[-1], float(cyaw[-1]))
    b_xy, b_yaw = _place(txy, tyaw, back_xy[-1], float(back_yaw[-1]))
    i0 = int(round(_REVERSE_START_M / du))
    # One lap from frame 0 round to it again, without the junctions' duplicate samples.
    pieces = [
        (out_xy[i0:], cyaw[i0:], out_kap[i0:]),
        (a_xy[1:], a_yaw[1:], tkap[1:]),
        (back_xy[1:], back_yaw[1:], back_kap[1:]),
        (b_xy[1:], b_yaw[1:], tkap[1:]),
        (out_xy[1:i0], cyaw[1:i0] + 2 * np.pi, out_kap[1:i0]),
    ]
    xy = np.concatenate([p[0] for p in pieces] + [out_xy[i0 : i0 + 1]])
    yaw = np.concatenate([p[1] for p in pieces] + [cyaw[i0 : i0 + 1] + 2 * np.pi])
    kap = np.concatenate([p[2] for p in pieces] + [out_kap[i0 : i0 + 1]])
    s_fine = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    lap = float(s_fine[-1])
    m = int(round(lap / _PATH_DS_M))
    ds = lap / m
    sq = np.arange(m) * ds
    lap_xy = np.stack([np.interp(sq, s_fine, xy[:, 0]), np.interp(sq, s_fine, xy[:, 1])], -1)
    lap_yaw, lap_kap = np.interp(sq, s_fine, yaw), np.interp(sq, s_fine, kap)
    # Frame 0 at the origin heading +x.
    x0, yaw0 = lap_xy[0].copy(), float(lap_yaw[0])
    c, s = np.cos(yaw0), np.sin(yaw0)
    rot = np.array([[c, -s], [s, c]])  # (p - x0) @ rot: into the frame of frame 0

    def to_map(p: np.ndarray) -> np.ndarray:
        return (p - x0) @ rot

    path = _tile(to_map(lap_xy), lap_yaw - yaw0, lap_kap, ds, 2 * np.pi, length_m)
    street_len = (len(cxy) - 1) * du
    centre = _path2d(to_map(cxy), cyaw - yaw0, ckap, np.arange(len(cxy)) * du)
    turn_len = (len(txy) - 1) * dv
    v = np.arange(len(txy)) * dv
    margin = _TURN_STRAIGHT_M + 2.0
    streets = [Street(centre, (0.0, street_len), widen_m=d)]
    islands = []
    for pxy, pyaw in ((a_xy, a_yaw), (b_xy, b_yaw)):
        piece = _path2d(to_map(pxy), pyaw - yaw0, tkap, v)
        streets.append(Street(piece, (margin, turn_len - margin), sides=(-1.0,)))
        mid_xy, mid_yaw = piece.at(np.array([turn_len / 2]))
        left = np.array([-np.sin(mid_yaw[0]), np.cos(mid_yaw[0])])
        islands.append(mid_xy[0] + _TURN_RADIUS_M * left)
    return RoutePlan(path=path, lap_m=lap, streets=tuple(streets), clearance_xy=to_map(lap_xy),
                     islands=np.array(islands))


def _path2d(xy: np.ndarray, yaw: np.ndarray, kappa: np.ndarray, s: np.ndarray) -> Path2D:
    return Path2D(s=np.asarray(s, np.float64), xy=np.ascontiguousarray(xy), yaw=yaw,
                  curvature=kappa)


def build_route(route: Route, rng: np.random.Generator, length_m: float) -> RoutePlan:
    """The road of a ``loop`` or ``reverse`` drive, long enough for ``length_m`` metres from frame 0
    (laps repeat); see the module docstring. The open drive is :func:`build_path`."""
    if route == "loop":
        return _loop_plan(rng, length_m)
    if route == "reverse":
        return _reverse_plan(rng, length_m)
    raise ConfigError(f"synthetic.route: {route!r} has no route plan (loop, reverse)")


def build_route_scene(rng: np.random.Generator, plan: RoutePlan) -> Scene:
    """The objects along each of ``plan.streets`` (once) and on its islands, clear of its road."""
    b = _SceneBuilder(rng)
    for street in plan.streets:
        _furnish(b, street)
    for x, y in plan.islands:
        b.add([b.cyl("trunk", x, y, 0.35, 0.0, 3.8), b.sph("crown", np.array([x, y, 5.0]), 2.6)],
              _ROAD_HALF_M + 0.5)
    return b.finish(plan.clearance_xy)


# --------------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------------


class _SceneBuilder:
    """Collects candidate objects with footprint samples; rejects those too close to the path."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.boxes: list[tuple[np.ndarray, np.ndarray, float, int, float]] = []
        self.cyls: list[tuple[np.ndarray, float, float, float, int, float]] = []
        self.sphs: list[tuple[np.ndarray, float, int, float]] = []
        # candidate groups: (footprint points (P, 2), clearance, [("box"|"cyl"|"sph", entry), ...])
        self.groups: list[tuple[np.ndarray, float, list[tuple[str, tuple]]]] = []

    def _refl(self, kind: str) -> float:
        base = KINDS[KIND_INDEX[kind]][1]
        return float(np.clip(base + self.rng.uniform(-0.08, 0.08), 0.02, 0.98))

    def box(self, kind: str, cx: float, cy: float, z0: float, size: tuple[float, float, float],
            yaw: float) -> tuple[str, tuple]:
        length, width, height = size
        entry = (np.array([cx, cy, z0 + height / 2]), np.array([length / 2, width / 2, height / 2]),
                 float(yaw), KIND_INDEX[kind], self._refl(kind))
        return ("box", entry)

    def cyl(self, kind: str, cx: float, cy: float, radius: float, z0: float, z1: float) -> tuple:
        return ("cyl", (np.array([cx, cy]), float(radius), float(z0), float(z1), KIND_INDEX[kind],
                        self._refl(kind)))

    def sph(self, kind: str, c: np.ndarray, radius: float) -> tuple:
        return ("sph", (np.asarray(c, dtype=np.float64), float(radius), KIND_INDEX[kind],
                        self._refl(kind)))

    def add(self, parts: list[tuple[str, tuple]], clearance: float) -> None:
        pts = []
        for typ, e in parts:
            if typ == "box":
                c, h, yaw = e[0], e[1], e[2]
                nx = max(2, int(np.ceil(2 * h[0] / 1.0)) + 1)
                ny = max(2, int(np.ceil(2 * h[1] / 1.0)) + 1)
                u = np.linspace(-h[0], h[0], nx)
                v = np.linspace(-h[1], h[1], ny)
                per = np.concatenate([
                    np.stack([u, np.full(nx, -h[1])], 1), np.stack([u, np.full(nx, h[1])], 1),
                    np.stack([np.full(ny, -h[0]), v], 1), np.stack([np.full(ny, h[0]), v], 1)])
                cz, sz = np.cos(yaw), np.sin(yaw)
                pts.append(per @ np.array([[cz, sz], [-sz, cz]]) + c[:2])
            elif typ == "cyl":
                a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
                pts.append(e[0] + e[1] * np.stack([np.cos(a), np.sin(a)], 1))
            else:
                a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
                pts.append(e[0][:2] + e[1] * np.stack([np.cos(a), np.sin(a)], 1))
        self.groups.append((np.concatenate(pts), clearance, parts))

    def finish(self, path_xy: np.ndarray) -> Scene:
        """Keep the groups whose footprints stay ``clearance`` away from every path sample."""
        step = max(1, int(round(1.0 / _PATH_DS_M)))
        q = path_xy[::step]
        cell = 10.0
        keys = np.floor(q / cell).astype(np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        uniq, start, cnt = np.unique(keys[order], axis=0, return_index=True, return_counts=True)
        grid = {(int(k[0]), int(k[1])): order[a : a + c] for k, a, c in zip(uniq, start, cnt)}
        gmin = np.full(len(self.groups), np.inf)
        for g, (pts, clearance, _) in enumerate(self.groups):
            lo = np.floor((pts.min(axis=0) - clearance) / cell).astype(int)
            hi = np.floor((pts.max(axis=0) + clearance) / cell).astype(int)
            idx = [grid[(i, j)] for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1)
                   if (i, j) in grid]
            if not idx:
                continue
            qq = q[np.concatenate(idx)]
            d2 = np.sum((pts[:, None, :] - qq[None, :, :]) ** 2, axis=-1)
            gmin[g] = float(np.sqrt(d2.min()))
        boxes, cyls, sphs = [], [], []
        rejected = 0
        for (_, clearance, parts), dist in zip(self.groups, gmin):
            if dist < clearance:
                rejected += 1
                continue
            for typ, e in parts:
                {"box": boxes, "cyl": cyls, "sph": sphs}[typ].append(e)

        logger.debug("scene: %d of %d object groups rejected near the road", rejected, len(gmin))

        def col(items: list, k: int, shape: tuple[int, ...], dtype: type = np.float64
                ) -> np.ndarray:
            if not items:
                return np.zeros((0, *shape), dtype=dtype)
            return np.array([it[k] for it in items], dtype=dtype).reshape(-1, *shape)

        return Scene(
            box_center=col(boxes, 0, (3,)), box_half=col(boxes, 1, (3,)), box_yaw=col(boxes, 2, ()),
            box_kind=col(boxes, 3, (), np.int64), box_reflectance=col(boxes, 4, ()),
            cyl_xy=col(cyls, 0, (2,)), cyl_radius=col(cyls, 1, ()),
            cyl_z=np.stack([col(cyls, 2, ()), col(cyls, 3, ())], axis=-1).reshape(-1, 2),
            cyl_kind=col(cyls, 4, (), np.int64), cyl_reflectance=col(cyls, 5, ()),
            sph_center=col(sphs, 0, (3,)), sph_radius=col(sphs, 1, ()),
            sph_kind=col(sphs, 2, (), np.int64), sph_reflectance=col(sphs, 3, ()),
        )


def build_scene(rng: np.random.Generator, path: Path2D, s_range: tuple[float, float]) -> Scene:
    """Place facades, walls, cars, poles, signs, trees and clutter along both sides of ``path``.

    s_range: arc-length interval (metres) to furnish; objects keep clear of the whole path.
    """
    b = _SceneBuilder(rng)
    _furnish(b, Street(path, s_range, clip=False))
    keep = (path.s >= s_range[0] - 20.0) & (path.s <= s_range[1] + 20.0)
    return b.finish(path.xy[keep])


@dataclass(frozen=True)
class Street:
    """A stretch of road that :func:`_furnish` lines with objects (map frame, metres).

    path: its centre line; s_range: the arc-length interval along ``path`` to furnish; sides: which
    sides (+1 left, -1 right of the direction of ``path``); widen_m: added to every lateral offset
    (a street whose two lanes lie ``widen_m`` either side of ``path``). clip: every object lies
    within ``s_range`` along the path (so that streets that meet, or the two ends of a closed
    circuit, do not get objects on top of each other); without it (the open drive) an object may
    start near ``s_range[1]`` and reach beyond it.
    """

    path: Path2D
    s_range: tuple[float, float]
    sides: tuple[float, ...] = (1.0, -1.0)
    widen_m: float = 0.0
    clip: bool = True


def _furnish(b: _SceneBuilder, street: Street) -> None:
    """Candidate objects along ``street`` into ``b`` (the draws of the open drive, unchanged)."""
    rng = b.rng
    path, widen, clip = street.path, street.widen_m, street.clip
    s0, s1 = street.s_range

    def frame_at(s: float, side: float, offset: float) -> tuple[float, float, float]:
        xy, yaw = path.at(np.array([s]))
        n = np.array([-np.sin(yaw[0]), np.cos(yaw[0])])
        p = xy[0] + side * (offset + widen) * n
        return float(p[0]), float(p[1]), float(yaw[0])

    def fits(a: float, z: float) -> bool:
        """Whether an object spanning arc lengths [a, z] may be placed (always, unless clip)."""
        return not clip or (a >= s0 and z <= s1)

    for side in street.sides:
        # Building facades: blocks with setbacks, depths, heights; gaps and low walls in some gaps.
        s = s0
        while s < s1:
            if rng.random() < 0.18:
                gap = rng.uniform(4.0, 16.0)
                if clip:
                    gap = min(gap, s1 - s)
                if rng.random() < 0.5:  # a low wall or fence along the gap
                    sc = s + gap / 2
                    off = _FACADE_M + rng.uniform(0.0, 1.0)
                    x, y, yaw = frame_at(sc, side, off + 0.15)
                    h = rng.uniform(0.7, 2.0)
                    if gap >= 1.0:
                        b.add([b.box("wall", x, y, 0.0, (gap * 0.9, 0.3, h), yaw)], _SIDEWALK_M[0])
                s += gap
                continue
            length = rng.uniform(7.0, 28.0)
            setback = rng.uniform(0.0, 4.0) if rng.random() < 0.75 else rng.uniform(4.0, 11.0)
            depth = rng.uniform(7.0, 18.0)
            height = rng.uniform(4.0, 22.0)
            if clip and s + length > s1:
                length = s1 - s  # the last block ends where the street does
            x, y, yaw = frame_at(s + length / 2, side, _FACADE_M + setback + depth / 2)
            yaw += rng.normal(0.0, np.deg2rad(1.5))
            if length >= 3.0:
                b.add([b.box("building", x, y, 0.0, (length, depth, height), yaw)], _SIDEWALK_M[0])
            s += length + (rng.uniform(0.0, 3.0) if rng.random() < 0.6 else 0.0)

        # Parked cars in the parking lane, in runs with empty stretches.
        s = s0 + rng.uniform(0.0, 10.0)
        while s < s1:
            if rng.random() < 0.35:
                s += rng.uniform(8.0, 30.0)
                continue
            L, W, H = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95), rng.uniform(1.35, 1.75)
            x, y, yaw = frame_at(s, side, _CAR_OFFSET_M + rng.uniform(-0.15, 0.25))
            yaw += rng.normal(0.0, np.deg2rad(1.5))
            body_h = 0.62 * H
            cabin_l = rng.uniform(0.45, 0.6) * L
            shift = rng.uniform(-0.1, 0.05) * L
            cx2, cy2 = x + shift * np.cos(yaw), y + shift * np.sin(yaw)
            parts = [b.box("car", x, y, 0.15, (L, W, body_h - 0.15), yaw),
                     b.box("car", cx2, cy2, body_h, (cabin_l, W * 0.9, H - body_h), yaw)]
            if fits(s - L / 2 - 0.4, s + L / 2 + 0.4):
                b.add(parts, _ROAD_HALF_M)
            s += L + rng.uniform(0.8, 4.0)

        # Street-light poles, some with a traffic sign.
        s = s0 + rng.uniform(0.0, 20.0)
        while s < s1:
            x, y, yaw = frame_at(s, side, _SIDEWALK_M[0] + rng.uniform(0.0, 0.4))
            r, h = rng.uniform(0.08, 0.2), rng.uniform(4.0, 9.0)
            parts = [b.cyl("pole", x, y, r, 0.0, h)]
            if rng.random() < 0.3:
                parts = [b.cyl("pole", x, y, 0.05, 0.0, 2.8)]
                parts.append(b.box("sign", x, y, 2.2, (0.05, 0.7, 0.7), yaw))
            if fits(s - 0.5, s + 0.5):
                b.add(parts, _ROAD_HALF_M + 1.0)
            s += rng.uniform(15.0, 35.0)

        # Trees on the sidewalk: trunk + crown.
        s = s0 + rng.uniform(0.0, 10.0)
        while s < s1:
            if rng.random() < 0.6:
                x, y, _ = frame_at(s, side, rng.uniform(6.6, _SIDEWALK_M[1]))
                rt, ht = rng.uniform(0.12, 0.3), rng.uniform(2.2, 3.6)
                rc = rng.uniform(1.2, 2.4)
                if fits(s - rc, s + rc):
                    b.add([b.cyl("trunk", x, y, rt, 0.0, ht + 0.3 * rc),
                           b.sph("crown", np.array([x, y, ht + 0.7 * rc]), rc)], _ROAD_HALF_M + 0.5)
            s += rng.uniform(7.0, 22.0)

        # Clutter: bins (boxes or cylinders) and rows of bollards.
        s = s0 + rng.uniform(0.0, 10.0)
        while s < s1:
            x, y, yaw = frame_at(s, side, rng.uniform(_SIDEWALK_M[0] + 0.3, _SIDEWALK_M[1]))
            u = rng.random()
            if u < 0.4:
                size = (rng.uniform(0.5, 1.2), rng.uniform(0.5, 0.9), rng.uniform(0.8, 1.3))
                parts = [b.box("bin", x, y, 0.0, size, yaw + rng.uniform(-0.5, 0.5))]
                extent = (s - 0.7, s + 0.7)
            elif u < 0.75:
                parts = [b.cyl("bin", x, y, rng.uniform(0.25, 0.45), 0.0, rng.uniform(0.8, 1.2))]
                extent = (s - 0.5, s + 0.5)
            else:
                parts = []
                for k in range(int(rng.integers(3, 7))):
                    xb, yb, _ = frame_at(s + 1.5 * k, side, _SIDEWALK_M[0] - 0.2)
                    parts.append(b.cyl("bin", xb, yb, 0.1, 0.0, 0.9))
                extent = (s - 0.2, s + 1.5 * (len(parts) - 1) + 0.2)
            if fits(*extent):
                b.add(parts, _ROAD_HALF_M)
            s += rng.uniform(6.0, 25.0)


# --------------------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------------------


def _col_slices(lo: float, hi: float) -> list[slice]:
    """Column slices covering azimuths [lo, hi] (radians, lo <= hi, hi - lo < 2 pi), with wrap."""
    step = 2 * np.pi / N_COLUMNS
    k0 = int(np.floor((lo + np.pi) / step - 0.5))
    k1 = int(np.ceil((hi + np.pi) / step - 0.5)) + 1
    if k1 - k0 >= N_COLUMNS:
        return [slice(0, N_COLUMNS)]
    k0m, k1m = k0 % N_COLUMNS, k1 - (k0 - k0 % N_COLUMNS)
    if k1m <= N_COLUMNS:
        return [slice(k0m, k1m)]
    return [slice(k0m, N_COLUMNS), slice(0, k1m - N_COLUMNS)]


def _beam_slice(el_lo: float, el_hi: float, el: np.ndarray) -> slice:
    return slice(int(np.searchsorted(el, el_lo, "left")), int(np.searchsorted(el, el_hi, "right")))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class RayCaster:
    """Casts the 64 x 2000 HDL-64E rays from a pose into a :class:`Scene` (map frame, metres)."""

    def __init__(self, scene: Scene, max_range_m: float = MAX_RANGE_M) -> None:
        self.scene = scene
        self.max_range = float(max_range_m)
        self.dirs = _ray_directions()
        self.el = np.deg2rad(beam_elevations_deg())
        sc = scene
        # Bounding circle in xy of every object, for distance culling.
        self.box_bound = np.hypot(sc.box_half[:, 0], sc.box_half[:, 1])
        c, s = np.cos(sc.box_yaw), np.sin(sc.box_yaw)
        self.box_rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (B, 2, 2)
        # Surface table: index 0 is the ground, then boxes, cylinders, spheres.
        self.surface_kind = np.concatenate(
            [[0], sc.box_kind, sc.cyl_kind, sc.sph_kind]).astype(np.int64)
        self.surface_refl = np.concatenate(
            [[KINDS[0][1]], sc.box_reflectance, sc.cyl_reflectance, sc.sph_reflectance])
        self._cyl0 = 1 + len(sc.box_kind)
        self._sph0 = self._cyl0 + len(sc.cyl_kind)

    def cast(
        self, T_map_lidar: np.ndarray, *, cull: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact first-hit ranges (64, 2000) float64 (inf: no hit) and surface ids (64, 2000) int64.

        T_map_lidar: (4, 4) sensor pose in the map frame. Surface id 0 is the ground; ids index
        ``surface_kind`` / ``surface_refl``. ``cull=False`` tests every ray against every object
        within range (slow; the reference for the angular culling).
        """
        R = T_map_lidar[:3, :3]
        o = T_map_lidar[:3, 3]
        D = self.dirs @ R.T  # (64, 2000, 3) ray directions in the map frame
        tilt = float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))
        margin = tilt + 1e-3
        # Ground plane z = 0.
        with np.errstate(divide="ignore"):
            t_best = np.where(D[..., 2] < 0.0, -o[2] / D[..., 2], np.inf)
        sid = np.zeros((N_BEAMS, N_COLUMNS), dtype=np.int64)
        rmax = self.max_range
        sc = self.scene

        def update(bs: slice, cs: slice, t: np.ndarray, ident: int) -> None:
            cur = t_best[bs, cs]
            better = t < cur
            cur[better] = t[better]
            sid[bs, cs][better] = ident

        # ---- boxes (slab method in each box's frame) ----
        rel = sc.box_center[:, :2] - o[:2]
        near = np.nonzero(np.hypot(rel[:, 0], rel[:, 1]) - self.box_bound < rmax)[0]
        for j in near:
            c, h, Rb = sc.box_center[j], sc.box_half[j], self.box_rot[j]
            ob = np.empty(3)
            ob[:2] = (o[:2] - c[:2]) @ Rb  # sensor in the box frame
            ob[2] = o[2] - c[2]
            corners = np.array([[sx * h[0], sy * h[1]] for sx in (-1, 1) for sy in (-1, 1)])
            cw = corners @ Rb.T + c[:2] - o[:2]  # corners relative to the sensor, map xy
            inside_xy = abs(ob[0]) <= h[0] and abs(ob[1]) <= h[1]
            # Elevation bounds (map vertical), widened by the sensor tilt.
            dx, dy = max(abs(ob[0]) - h[0], 0.0), max(abs(ob[1]) - h[1], 0.0)
            rho_min = max(np.hypot(dx, dy), 1e-3)
            rho_max = float(np.max(np.hypot(cw[:, 0], cw[:, 1])))
            if rho_min > rmax:
                continue
            z_lo, z_hi = -ob[2] - h[2], -ob[2] + h[2]  # box z range relative to the sensor
            el_hi = np.arctan2(z_hi, rho_min if z_hi > 0 else rho_max) + margin
            el_lo = np.arctan2(z_lo, rho_min if z_lo < 0 else rho_max) - margin
            bs = _beam_slice(el_lo, el_hi, self.el) if cull else slice(0, N_BEAMS)
            if bs.stop <= bs.start:
                continue
            if inside_xy or not cull:
                col_slices = [slice(0, N_COLUMNS)]
            else:
                pl = np.empty((8, 3))
                pl[:4, :2] = cw
                pl[4:, :2] = cw
                pl[:4, 2] = z_lo
                pl[4:, 2] = z_hi
                pl = pl @ R  # the 8 corners in the lidar frame
                az = np.arctan2(pl[:, 1], pl[:, 0])
                ac = float(np.arctan2(np.mean(pl[:, 1]), np.mean(pl[:, 0])))
                d = _wrap(az - ac)
                pad = margin + 1e-3
                col_slices = _col_slices(ac + d.min() - pad, ac + d.max() + pad)
            for cs in col_slices:
                Dj = D[bs, cs]
                dbx = Dj[..., 0] * Rb[0, 0] + Dj[..., 1] * Rb[1, 0]
                dby = Dj[..., 0] * Rb[0, 1] + Dj[..., 1] * Rb[1, 1]
                dbz = Dj[..., 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    ix, iy, iz = 1.0 / dbx, 1.0 / dby, 1.0 / dbz
                    tx1, tx2 = (-h[0] - ob[0]) * ix, (h[0] - ob[0]) * ix
                    ty1, ty2 = (-h[1] - ob[1]) * iy, (h[1] - ob[1]) * iy
                    tz1, tz2 = (-h[2] - ob[2]) * iz, (h[2] - ob[2]) * iz
                tmin = np.maximum(np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2)),
                                  np.minimum(tz1, tz2))
                tmax = np.minimum(np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2)),
                                  np.maximum(tz1, tz2))
                hit = (tmax >= tmin) & (tmin > 0.0)
                update(bs, cs, np.where(hit, tmin, np.inf), 1 + int(j))

        # ---- vertical cylinders (side and top cap) ----
        rel = sc.cyl_xy - o[:2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        near = np.nonzero(dist - sc.cyl_radius < rmax)[0]
        for j in near:
            r = float(sc.cyl_radius[j])
            z0, z1 = float(sc.cyl_z[j, 0]) - o[2], float(sc.cyl_z[j, 1]) - o[2]
            rho = float(dist[j])
            if rho <= r + 0.05:
                continue  # sensor inside a cylinder: cannot happen off the road
            r_eff = r + max(abs(z0), abs(z1)) * np.sin(tilt) + 0.02
            rho_min = max(rho - r, 1e-3)
            el_hi = np.arctan2(z1, rho_min if z1 > 0 else rho + r) + margin
            el_lo = np.arctan2(z0, rho_min if z0 < 0 else rho + r) - margin
            bs = _beam_slice(el_lo, el_hi, self.el) if cull else slice(0, N_BEAMS)
            if bs.stop <= bs.start:
                continue
            cl = np.array([rel[j, 0], rel[j, 1], 0.5 * (z0 + z1)]) @ R
            ac = float(np.arctan2(cl[1], cl[0]))
            half = float(np.arcsin(min(r_eff / rho, 1.0))) + 1e-3
            ex, ey = -rel[j, 0], -rel[j, 1]  # sensor relative to the axis
            if not cull:
                half = np.pi
            for cs in _col_slices(ac - half, ac + half):
                Dj = D[bs, cs]
                dx, dy, dz = Dj[..., 0], Dj[..., 1], Dj[..., 2]
                a = dx * dx + dy * dy
                bq = dx * ex + dy * ey
                cq = ex * ex + ey * ey - r * r
                disc = bq * bq - a * cq
                with np.errstate(invalid="ignore", divide="ignore"):
                    t = (-bq - np.sqrt(disc)) / a
                    z = dz * t
                    t_side = np.where((disc >= 0) & (t > 0) & (z >= z0) & (z <= z1), t, np.inf)
                    tc = z1 / dz
                    px, py = ex + tc * dx, ey + tc * dy
                    t_cap = np.where((tc > 0) & (px * px + py * py <= r * r), tc, np.inf)
                update(bs, cs, np.minimum(t_side, t_cap), self._cyl0 + int(j))

        # ---- spheres ----
        rel3 = sc.sph_center - o
        dist3 = np.linalg.norm(rel3, axis=1)
        near = np.nonzero(dist3 - sc.sph_radius < rmax)[0]
        for j in near:
            r = float(sc.sph_radius[j])
            d3 = float(dist3[j])
            if d3 <= r + 0.05:
                continue
            cl = rel3[j] @ R
            half = float(np.arcsin(min(r / d3, 1.0)))
            el_c = float(np.arcsin(cl[2] / d3))
            bs = _beam_slice(el_c - half - 1e-3, el_c + half + 1e-3, self.el)
            if not cull:
                bs = slice(0, N_BEAMS)
            if bs.stop <= bs.start:
                continue
            rho = float(np.hypot(cl[0], cl[1]))
            ac = float(np.arctan2(cl[1], cl[0]))
            haz = np.pi if (rho <= r or not cull) else float(np.arcsin(r / rho)) + 1e-3
            for cs in _col_slices(ac - haz, ac + haz):
                Dj = D[bs, cs]
                bq = Dj @ rel3[j]
                disc = bq * bq - (d3 * d3 - r * r)
                with np.errstate(invalid="ignore"):
                    t = bq - np.sqrt(disc)
                update(bs, cs, np.where((disc >= 0) & (t > 0), t, np.inf), self._sph0 + int(j))

        return t_best, sid


# --------------------------------------------------------------------------------------------------
# The sequence
# --------------------------------------------------------------------------------------------------


class SyntheticSequence:
    """A dataset like a KITTI sequence: ``len()``, ``[i] -> Scan``, lazily generated, deterministic.

    frames: number of scans (10 Hz). seed: scene, trajectory and noise seed.
    range_noise_m: standard deviation of the range noise (metres, along the ray).
    tilt_deg: amplitude of the smooth pitch and roll (degrees; both are 0 at frame 0).
    reflectance_noise: standard deviation of the per-point reflectance noise.
    route: ``open``, ``loop`` or ``reverse`` (see the module docstring); ``open`` is the drive of
    earlier versions, to the bit.

    The trajectory and scene are built at construction, in time linear in ``frames`` (measured
    0.1 s for 1,000 frames, 1.3 s for 16,000, 8 s for 100,000); scans are ray cast on access,
    frame ``i`` with noise from ``np.random.default_rng([seed, i])``, so ``seq[i]`` does not depend
    on which frames were generated before.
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
        self.frames = int(frames)
        self.seed = int(seed)
        self.range_noise_m = float(range_noise_m)
        self.reflectance_noise = float(reflectance_noise)
        self.route: Route = route
        dt = 1.0 / FRAME_RATE_HZ
        rng = np.random.default_rng([self.seed, 0x5CE2E])
        plan = None
        if route == "open":
            self.path = build_path(rng, length_m=self.frames * dt * 12.0 + 10.0)
        else:
            plan = build_route(route, rng, length_m=self.frames * dt * 12.0 + 10.0)
            self.path = plan.path
        #: Length of one lap (metres) of a closed route; None for the open one.
        self.lap_length_m: float | None = None if plan is None else plan.lap_m
        self._s = _speed_profile(rng, self.path, self.frames, dt)
        xy, yaw = self.path.at(self._s)
        t = np.arange(self.frames) * dt
        w = rng.uniform(0.3, 1.2, size=4)  # rad/s; zero phase so frame 0 is level
        tilt = np.deg2rad(tilt_deg)
        pitch = tilt * (0.7 * np.sin(w[0] * t) + 0.3 * np.sin(w[1] * t))
        roll = 0.8 * tilt * (0.6 * np.sin(w[2] * t) + 0.4 * np.sin(w[3] * t))
        T = np.tile(np.eye(4), (self.frames, 1, 1))
        for k in range(self.frames):
            T[k, :3, :3] = matrix_from_euler_xyz(np.array([roll[k], pitch[k], yaw[k]]))
        T[:, :2, 3] = xy
        T[:, 2, 3] = SENSOR_HEIGHT_M
        self._T_map_lidar = T
        self._T_world_map = inverse(T[0])
        self._gt = self._T_world_map @ T
        if plan is None:
            self.scene = build_scene(rng, self.path, (-_LEAD_IN_M, float(self._s[-1]) + 90.0))
        else:
            self.scene = build_route_scene(rng, plan)
        self._caster = RayCaster(self.scene)
        logger.debug(
            "synthetic route=%s seed=%d frames=%d path=%.1f m objects=%s",
            self.route, self.seed, self.frames, self.path_length_m, self.scene.counts,
        )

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
        rng = np.random.default_rng([self.seed, i])
        t, sid = self._caster.cast(self._T_map_lidar[i])
        noise = rng.standard_normal(t.shape) * self.range_noise_m
        r = t + noise
        valid = np.isfinite(t) & (r >= MIN_RANGE_M) & (r <= MAX_RANGE_M)
        pts = self._caster.dirs[valid] * r[valid][:, None]
        surf = sid[valid]
        refl = self._caster.surface_refl[surf]
        refl = refl + rng.standard_normal(len(refl)) * self.reflectance_noise
        intensity = np.clip(refl, 0.0, 1.0).astype(np.float32)
        scan = Scan(index=i, stamp=i / FRAME_RATE_HZ, points=pts.astype(np.float64),
                    intensity=intensity)
        return scan, self._caster.surface_kind[surf]

    def __getitem__(self, i: int) -> Scan:
        """Scan ``i``: points (N, 3) float64, lidar frame at ``gt_poses[i]``; intensity (N,) f32."""
        return self.scan_with_labels(i)[0]
