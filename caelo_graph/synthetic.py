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

Scene
-----
Generated along the trajectory (both sides of the road): building facades with gaps, setbacks,
varying depths and heights, low walls in some gaps, parked cars (body + cabin boxes), poles, traffic
signs, trees (trunk cylinder + crown sphere), bins and bollards. Every object keeps a clearance from
the whole driven path (also where the path comes back near itself), so nothing sits on the road.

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
    s0, s1 = s_range

    def frame_at(s: float, side: float, offset: float) -> tuple[float, float, float]:
        xy, yaw = path.at(np.array([s]))
        n = np.array([-np.sin(yaw[0]), np.cos(yaw[0])])
        p = xy[0] + side * offset * n
        return float(p[0]), float(p[1]), float(yaw[0])

    for side in (1.0, -1.0):
        # Building facades: blocks with setbacks, depths, heights; gaps and low walls in some gaps.
        s = s0
        while s < s1:
            if rng.random() < 0.18:
                gap = rng.uniform(4.0, 16.0)
                if rng.random() < 0.5:  # a low wall or fence along the gap
                    sc = s + gap / 2
                    off = _FACADE_M + rng.uniform(0.0, 1.0)
                    x, y, yaw = frame_at(sc, side, off + 0.15)
                    h = rng.uniform(0.7, 2.0)
                    b.add([b.box("wall", x, y, 0.0, (gap * 0.9, 0.3, h), yaw)], _SIDEWALK_M[0])
                s += gap
                continue
            length = rng.uniform(7.0, 28.0)
            setback = rng.uniform(0.0, 4.0) if rng.random() < 0.75 else rng.uniform(4.0, 11.0)
            depth = rng.uniform(7.0, 18.0)
            height = rng.uniform(4.0, 22.0)
            x, y, yaw = frame_at(s + length / 2, side, _FACADE_M + setback + depth / 2)
            yaw += rng.normal(0.0, np.deg2rad(1.5))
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
            b.add([b.box("car", x, y, 0.15, (L, W, body_h - 0.15), yaw),
                   b.box("car", cx2, cy2, body_h, (cabin_l, W * 0.9, H - body_h), yaw)],
                  _ROAD_HALF_M)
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
            b.add(parts, _ROAD_HALF_M + 1.0)
            s += rng.uniform(15.0, 35.0)

        # Trees on the sidewalk: trunk + crown.
        s = s0 + rng.uniform(0.0, 10.0)
        while s < s1:
            if rng.random() < 0.6:
                x, y, _ = frame_at(s, side, rng.uniform(6.6, _SIDEWALK_M[1]))
                rt, ht = rng.uniform(0.12, 0.3), rng.uniform(2.2, 3.6)
                rc = rng.uniform(1.2, 2.4)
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
                b.add([b.box("bin", x, y, 0.0, size, yaw + rng.uniform(-0.5, 0.5))], _ROAD_HALF_M)
            elif u < 0.75:
                b.add([b.cyl("bin", x, y, rng.uniform(0.25, 0.45), 0.0, rng.uniform(0.8, 1.2))],
                      _ROAD_HALF_M)
            else:
                parts = []
                for k in range(int(rng.integers(3, 7))):
                    xb, yb, _ = frame_at(s + 1.5 * k, side, _SIDEWALK_M[0] - 0.2)
                    parts.append(b.cyl("bin", xb, yb, 0.1, 0.0, 0.9))
                b.add(parts, _ROAD_HALF_M)
            s += rng.uniform(6.0, 25.0)

    keep = (path.s >= s0 - 20.0) & (path.s <= s1 + 20.0)
    return b.finish(path.xy[keep])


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
    ) -> None:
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
        dt = 1.0 / FRAME_RATE_HZ
        rng = np.random.default_rng([self.seed, 0x5CE2E])
        self.path = build_path(rng, length_m=self.frames * dt * 12.0 + 10.0)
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
        self.scene = build_scene(rng, self.path, (-_LEAD_IN_M, float(self._s[-1]) + 90.0))
        self._caster = RayCaster(self.scene)
        logger.debug(
            "synthetic seed=%d frames=%d path=%.1f m objects=%s",
            self.seed, self.frames, self.path_length_m, self.scene.counts,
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
