"""The procedural street scene: facades, walls, parked cars, poles and signs, trees, clutter.

Objects are generated along a road's stretches (:class:`~caelo_graph.sim.routes.Street`), on both
sides: building facades with gaps, setbacks, varying depths and heights, low walls in some gaps,
parked cars (body + cabin boxes), street-light poles (some with a traffic sign), trees (trunk
cylinder + crown sphere), bins and bollards. Every object keeps a clearance from the whole
driven road (also where the road comes back near itself), so nothing sits on it. A closed route
is furnished once, so that where the road is driven again the same objects are seen again,
none twice. The primitives: yaw-rotated boxes, vertical cylinders, spheres (:class:`Scene`).

Frames: the map frame (ground plane ``z = 0``), metres and radians.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from caelo_graph.sim.routes import PATH_DS_M, Path2D, RoutePlan, Street

logger = logging.getLogger(__name__)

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
        step = max(1, int(round(1.0 / PATH_DS_M)))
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
    furnish(b, Street(path, s_range, clip=False))
    keep = (path.s >= s_range[0] - 20.0) & (path.s <= s_range[1] + 20.0)
    return b.finish(path.xy[keep])


def build_route_scene(rng: np.random.Generator, plan: RoutePlan) -> Scene:
    """The objects along each of ``plan.streets`` (once) and on its islands, clear of its road."""
    b = _SceneBuilder(rng)
    for street in plan.streets:
        furnish(b, street)
    for x, y in plan.islands:
        b.add([b.cyl("trunk", x, y, 0.35, 0.0, 3.8), b.sph("crown", np.array([x, y, 5.0]), 2.6)],
              _ROAD_HALF_M + 0.5)
    return b.finish(plan.clearance_xy)


class _Side:
    """One side of a street being furnished: places objects by arc length and lateral offset."""

    def __init__(self, b: _SceneBuilder, street: Street, side: float) -> None:
        self.b, self.rng, self.street, self.side = b, b.rng, street, side
        self.s0, self.s1 = street.s_range

    def frame_at(self, s: float, offset: float) -> tuple[float, float, float]:
        """(x, y, yaw) of the point ``offset`` (+ the street's ``widen_m``) to this side at ``s``."""
        xy, yaw = self.street.path.at(np.array([s]))
        n = np.array([-np.sin(yaw[0]), np.cos(yaw[0])])
        p = xy[0] + self.side * (offset + self.street.widen_m) * n
        return float(p[0]), float(p[1]), float(yaw[0])

    def fits(self, a: float, z: float) -> bool:
        """Whether an object spanning arc lengths [a, z] may be placed (always, unless clip)."""
        return not self.street.clip or (a >= self.s0 and z <= self.s1)


def furnish(b: _SceneBuilder, street: Street) -> None:
    """Candidate objects along ``street`` into ``b``: per side facades, cars, poles, trees,
    clutter, in that order (the order of the random draws)."""
    for side in street.sides:
        place = _Side(b, street, side)
        for kind in (_facades, _cars, _poles, _trees, _clutter):
            kind(place)


def _facades(f: _Side) -> None:
    """Building facades: blocks with setbacks, depths, heights; gaps and low walls in some gaps."""
    s = f.s0
    while s < f.s1:
        if f.rng.random() < 0.18:
            gap = f.rng.uniform(4.0, 16.0)
            if f.street.clip:
                gap = min(gap, f.s1 - s)
            if f.rng.random() < 0.5:  # a low wall or fence along the gap
                sc = s + gap / 2
                off = _FACADE_M + f.rng.uniform(0.0, 1.0)
                x, y, yaw = f.frame_at(sc, off + 0.15)
                h = f.rng.uniform(0.7, 2.0)
                if gap >= 1.0:
                    f.b.add([f.b.box("wall", x, y, 0.0, (gap * 0.9, 0.3, h), yaw)], _SIDEWALK_M[0])
            s += gap
            continue
        length = f.rng.uniform(7.0, 28.0)
        setback = f.rng.uniform(0.0, 4.0) if f.rng.random() < 0.75 else f.rng.uniform(4.0, 11.0)
        depth = f.rng.uniform(7.0, 18.0)
        height = f.rng.uniform(4.0, 22.0)
        if f.street.clip and s + length > f.s1:
            length = f.s1 - s  # the last block ends where the street does
        x, y, yaw = f.frame_at(s + length / 2, _FACADE_M + setback + depth / 2)
        yaw += f.rng.normal(0.0, np.deg2rad(1.5))
        if length >= 3.0:
            f.b.add([f.b.box("building", x, y, 0.0, (length, depth, height), yaw)], _SIDEWALK_M[0])
        s += length + (f.rng.uniform(0.0, 3.0) if f.rng.random() < 0.6 else 0.0)


def _cars(f: _Side) -> None:
    """Parked cars in the parking lane, in runs with empty stretches."""
    s = f.s0 + f.rng.uniform(0.0, 10.0)
    while s < f.s1:
        if f.rng.random() < 0.35:
            s += f.rng.uniform(8.0, 30.0)
            continue
        L, W, H = f.rng.uniform(3.8, 4.9), f.rng.uniform(1.7, 1.95), f.rng.uniform(1.35, 1.75)
        x, y, yaw = f.frame_at(s, _CAR_OFFSET_M + f.rng.uniform(-0.15, 0.25))
        yaw += f.rng.normal(0.0, np.deg2rad(1.5))
        body_h = 0.62 * H
        cabin_l = f.rng.uniform(0.45, 0.6) * L
        shift = f.rng.uniform(-0.1, 0.05) * L
        cx2, cy2 = x + shift * np.cos(yaw), y + shift * np.sin(yaw)
        parts = [f.b.box("car", x, y, 0.15, (L, W, body_h - 0.15), yaw),
                 f.b.box("car", cx2, cy2, body_h, (cabin_l, W * 0.9, H - body_h), yaw)]
        if f.fits(s - L / 2 - 0.4, s + L / 2 + 0.4):
            f.b.add(parts, _ROAD_HALF_M)
        s += L + f.rng.uniform(0.8, 4.0)


def _poles(f: _Side) -> None:
    """Street-light poles, some with a traffic sign."""
    s = f.s0 + f.rng.uniform(0.0, 20.0)
    while s < f.s1:
        x, y, yaw = f.frame_at(s, _SIDEWALK_M[0] + f.rng.uniform(0.0, 0.4))
        r, h = f.rng.uniform(0.08, 0.2), f.rng.uniform(4.0, 9.0)
        parts = [f.b.cyl("pole", x, y, r, 0.0, h)]
        if f.rng.random() < 0.3:
            parts = [f.b.cyl("pole", x, y, 0.05, 0.0, 2.8)]
            parts.append(f.b.box("sign", x, y, 2.2, (0.05, 0.7, 0.7), yaw))
        if f.fits(s - 0.5, s + 0.5):
            f.b.add(parts, _ROAD_HALF_M + 1.0)
        s += f.rng.uniform(15.0, 35.0)


def _trees(f: _Side) -> None:
    """Trees on the sidewalk: trunk + crown."""
    s = f.s0 + f.rng.uniform(0.0, 10.0)
    while s < f.s1:
        if f.rng.random() < 0.6:
            x, y, _ = f.frame_at(s, f.rng.uniform(6.6, _SIDEWALK_M[1]))
            rt, ht = f.rng.uniform(0.12, 0.3), f.rng.uniform(2.2, 3.6)
            rc = f.rng.uniform(1.2, 2.4)
            if f.fits(s - rc, s + rc):
                f.b.add([f.b.cyl("trunk", x, y, rt, 0.0, ht + 0.3 * rc),
                         f.b.sph("crown", np.array([x, y, ht + 0.7 * rc]), rc)], _ROAD_HALF_M + 0.5)
        s += f.rng.uniform(7.0, 22.0)


def _clutter(f: _Side) -> None:
    """Clutter: bins (boxes or cylinders) and rows of bollards."""
    s = f.s0 + f.rng.uniform(0.0, 10.0)
    while s < f.s1:
        x, y, yaw = f.frame_at(s, f.rng.uniform(_SIDEWALK_M[0] + 0.3, _SIDEWALK_M[1]))
        u = f.rng.random()
        if u < 0.4:
            size = (f.rng.uniform(0.5, 1.2), f.rng.uniform(0.5, 0.9), f.rng.uniform(0.8, 1.3))
            parts = [f.b.box("bin", x, y, 0.0, size, yaw + f.rng.uniform(-0.5, 0.5))]
            extent = (s - 0.7, s + 0.7)
        elif u < 0.75:
            parts = [f.b.cyl("bin", x, y, f.rng.uniform(0.25, 0.45), 0.0, f.rng.uniform(0.8, 1.2))]
            extent = (s - 0.5, s + 0.5)
        else:
            parts = []
            for k in range(int(f.rng.integers(3, 7))):
                xb, yb, _ = f.frame_at(s + 1.5 * k, _SIDEWALK_M[0] - 0.2)
                parts.append(f.b.cyl("bin", xb, yb, 0.1, 0.0, 0.9))
            extent = (s - 0.2, s + 1.5 * (len(parts) - 1) + 0.2)
        if f.fits(*extent):
            f.b.add(parts, _ROAD_HALF_M)
        s += f.rng.uniform(6.0, 25.0)
