"""The simulated drives' roads: the centre line, the speed along it, and the three routes.

- ``open`` (default): straights and curves laid so that the road keeps 30 m away from itself
  (:func:`build_path`); it never comes back.
- ``loop``: a closed circuit, a rounded rectangle (:func:`_loop_lap`) driven round and round;
  laps repeat exactly, so a drive longer than a lap passes its start again the same way.
- ``reverse``: a street driven out on its right lane, a turnaround at its end, back along the
  opposite lane (:data:`LANE_HALF_M` either side of the centre line), a turnaround at the start
  end, and out again (:func:`_reverse_plan`).

Every route is driven at 3-12 m/s, slower in curves (lateral acceleration <= 3 m/s^2:
:func:`speed_profile`). Sizes, lap lengths and frame counts per route:
``docs/design/simulation.md``.

Frames: the *map* frame (ground plane ``z = 0``, x/y horizontal), metres and radians; s = 0 is
frame 0's position, heading +x.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from caelo_graph.errors import ConfigError

PATH_DS_M = 0.25  # dense path sampling
LEAD_IN_M = 80.0  # straight road behind frame 0, so frame 0 sees structure all around
_LEAD_OUT_M = 120.0

@dataclass(frozen=True)
class Path2D:
    """The road centre line, densely sampled in arc length (map frame, metres / radians).

    s: (M,) arc length, starting at ``-LEAD_IN_M`` (s = 0 is frame 0's position).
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
    segs: list[tuple[float, float]] = [(LEAD_IN_M + rng.uniform(20.0, 50.0), 0.0)]
    pts0, x, y, yaw = _trace(0.0, 0.0, 0.0, segs)
    laid = _LaidRoad()
    laid.extend(pts0)
    total = segs[0][0]
    first = True
    sign = float(rng.choice([-1.0, 1.0]))
    while total < LEAD_IN_M + length_m + _LEAD_OUT_M:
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
    n = int(np.ceil(total / PATH_DS_M)) + 1
    s = np.arange(n) * PATH_DS_M
    bounds = np.cumsum([0.0] + [L for L, _ in segs])
    seg = np.clip(np.searchsorted(bounds, s, "right") - 1, 0, len(segs) - 1)
    kappa = np.array([k for _, k in segs])[seg]
    kappa = _moving_average(kappa, int(round(8.0 / PATH_DS_M)))
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * PATH_DS_M)])
    mid = 0.5 * (yaw[1:] + yaw[:-1])
    step = PATH_DS_M * np.stack([np.cos(mid), np.sin(mid)], axis=-1)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    # Shift so that s = 0 (frame 0) sits at the origin heading along +x (the lead-in is straight).
    i0 = int(round(LEAD_IN_M / PATH_DS_M))
    xy = xy - xy[i0]
    yaw = yaw - yaw[i0]
    return Path2D(s=s - s[i0], xy=xy, yaw=yaw, curvature=kappa)


def speed_profile(
    rng: np.random.Generator, path: Path2D, frames: int, dt: float, *, start_m: float = 0.0,
    sign: float = 1.0, speed_mps: float = 0.0,
) -> np.ndarray:
    """Arc length (frames,) of every frame: smooth speed in [3, 12] m/s, slower in tight curves;
    with ``speed_mps`` > 0 a speed of ``speed_mps`` +- 15 % instead, through the curves too (a fast
    drive whose turns distort its scans).

    The drive starts at ``start_m`` along ``path`` and runs towards larger arc lengths
    (``sign = 1``) or smaller ones (``sign = -1``, the route driven the other way)."""
    t1, t2 = rng.uniform(25.0, 45.0), rng.uniform(8.0, 15.0)
    p1, p2 = rng.uniform(0.0, 2 * np.pi, size=2)
    # Lateral acceleration limit (3 m/s^2) before and through the curves, smoothed along the path.
    v_lim = np.sqrt(3.0 / np.maximum(np.abs(path.curvature), 1e-6))
    v_lim = _moving_min(v_lim, int(15.0 / PATH_DS_M), int(30.0 / PATH_DS_M))
    v_lim = _moving_average(v_lim, int(20.0 / PATH_DS_M))
    s = np.zeros(frames)
    s[0] = start_m
    for k in range(1, frames):
        t = (k - 1) * dt
        wave = 0.6 * np.sin(2 * np.pi * t / t1 + p1) + 0.4 * np.sin(2 * np.pi * t / t2 + p2)
        if speed_mps > 0:
            s[k] = s[k - 1] + sign * speed_mps * (1.0 + 0.15 * wave) * dt
            continue
        v = 8.0 + 4.0 * wave
        v = min(v, float(np.interp(s[k - 1], path.s, v_lim)))
        s[k] = s[k - 1] + sign * float(np.clip(v, 3.0, 12.0)) * dt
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
class Street:
    """A stretch of road that the scene lines with objects (:func:`caelo_graph.sim.scene.furnish`;
    map frame, metres).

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


@dataclass(frozen=True)
class RoutePlan:
    """A drive's road and what to furnish (map frame, metres; s = 0 at frame 0's position).

    path: the driven centre line, frame 0 at the origin heading +x; for a closed route it repeats
        with period ``lap_m`` (positions exactly; the heading grows by 2 pi a lap).
    lap_m: length of one lap (None for the open route).
    streets: the stretches :func:`caelo_graph.sim.scene.build_route_scene` lines with objects,
        each once.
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


def _fine_piece(segs: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """An open piece of segments (length m, curvature 1/m), sampled ~``_FINE_DS_M`` apart with
    smoothed curvature: (xy (n, 2), yaw (n,), curvature (n,), ds) from the origin heading +x."""
    total = sum(length for length, _ in segs)
    n = int(round(total / _FINE_DS_M))
    ds = total / n
    kappa = _smooth(_cell_curvature(segs, n + 1, ds, periodic=False), ds, periodic=False)
    yaw, xy = _integrate(kappa, ds)
    return xy, yaw, kappa, ds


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
        m = int(round(total / PATH_DS_M))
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
        return _fine_piece([(_TURN_STRAIGHT_M, 0.0), flare, (rt * (np.pi + 2 * alpha), 1.0 / rt), flare,
                            (_TURN_STRAIGHT_M, 0.0)])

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
    return _fine_piece(segs)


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
    m = int(round(lap / PATH_DS_M))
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


