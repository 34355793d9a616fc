"""The simulated Velodyne HDL-64E: its beams, and exact first hits cast into a :class:`Scene`.

Sensor model (simplified): 64 beams with elevations evenly spread over [-24.8, +2.0] degrees,
2000 azimuth columns (0.18 degrees), 10 Hz, returns kept in [2, 80] m, no motion distortion; the
sensor sits ``SENSOR_HEIGHT_M`` above the ground. Range noise and reflectance are added by
:class:`~caelo_graph.sim.synthetic.SyntheticSequence`.

Ray casting is vectorised numpy: objects are culled by distance to the sensor, and each object is
only tested against the beams and azimuth columns its bounding angles cover (slab method for
yaw-rotated boxes, analytic cylinders and spheres, the ground plane for every ray). Its cost:
``docs/design/simulation.md``.

Frames: the *lidar* frame (x forward, y left, z up) for ray directions, the map frame (ground
``z = 0``) for the scene and the sensor pose; metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caelo_graph.sim.scene import KINDS, Scene

N_BEAMS = 64
N_COLUMNS = 2000
ELEVATION_MIN_DEG = -24.8
ELEVATION_MAX_DEG = 2.0
AZIMUTH_STEP_DEG = 360.0 / N_COLUMNS  # 0.18
FRAME_RATE_HZ = 10.0
MIN_RANGE_M = 2.0
MAX_RANGE_M = 80.0
SENSOR_HEIGHT_M = 1.73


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

@dataclass
class _Rays:
    """One cast in progress: the sensor pose (R (3, 3), o (3,)), the ray directions D (64, 2000,
    3) in the map frame, the sensor's tilt and the angular margin it gives, whether to cull, and
    the nearest hit so far per ray (range ``t_best``, surface id ``sid``)."""

    R: np.ndarray
    o: np.ndarray
    D: np.ndarray
    tilt: float
    margin: float
    cull: bool
    t_best: np.ndarray
    sid: np.ndarray

    def update(self, bs: slice, cs: slice, t: np.ndarray, ident: int) -> None:
        """Keep the hits ``t`` (ranges over beams ``bs`` x columns ``cs``) nearer than the best."""
        cur = self.t_best[bs, cs]
        better = t < cur
        cur[better] = t[better]
        self.sid[bs, cs][better] = ident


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
        # Ground plane z = 0.
        with np.errstate(divide="ignore"):
            t_best = np.where(D[..., 2] < 0.0, -o[2] / D[..., 2], np.inf)
        sid = np.zeros((N_BEAMS, N_COLUMNS), dtype=np.int64)
        rays = _Rays(R, o, D, tilt, tilt + 1e-3, cull, t_best, sid)
        self._boxes(rays)
        self._cylinders(rays)
        self._spheres(rays)
        return t_best, sid

    def _boxes(self, rays: _Rays) -> None:
        """Boxes: the slab method in each box's frame."""
        R, o, D, margin, cull, update = rays.R, rays.o, rays.D, rays.margin, rays.cull, rays.update
        rmax, sc = self.max_range, self.scene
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

    def _cylinders(self, rays: _Rays) -> None:
        """Vertical cylinders: side and top cap."""
        R, o, D, margin, cull, update = rays.R, rays.o, rays.D, rays.margin, rays.cull, rays.update
        tilt, rmax, sc = rays.tilt, self.max_range, self.scene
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

    def _spheres(self, rays: _Rays) -> None:
        """Spheres."""
        R, o, D, cull, update = rays.R, rays.o, rays.D, rays.cull, rays.update
        rmax, sc = self.max_range, self.scene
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
