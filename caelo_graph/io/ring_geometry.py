"""A spinning LiDAR's ring geometry from its scans: beams, their elevations, columns a sweep.

:func:`estimate_ring_geometry` reads the first scans of an input (``--sensor auto``):

- **Beams from a ring field** (``Scan.ring``, the driver's beam ids): ``beams = max id + 1`` (ids
  count from 0, so a beam without returns below the highest id still counts), each beam's
  elevation the median ``phi = atan2(z, hypot(x, y))`` of its points. A file stored beam by beam
  (KITTI's ``.bin``: one turn of azimuth per laser) gets its ids from the unwrapped azimuth
  (:func:`kitti_laser_ids`, source ``"azimuth turns"``).
- **Beams from the elevation histogram** otherwise: ``phi`` in 0.02 deg bins; a beam is a run of
  bins holding at least :data:`ROW_DENSITY` of the median well-filled bin count. A gap ``k`` times
  the even spacing on both of its sides (``k`` = 2, 3) holds ``k - 1`` beams without returns, which
  are inserted. Beams with no returns at the edge of the field of view cannot be seen.
- **Columns** from the azimuth resolution: within one beam, the median azimuth step between
  neighbouring points ``d_h``, and ``cols = round(360 / d_h)``.

A scan that does not fit a spinning ring (a MEMS or rosette pattern: Livox, Luminar) has no sharp
rows: fewer than :data:`MIN_RING_FRACTION` of its points lie in the rows, or 90% of them lie no
closer to their row's centre than :data:`MAX_ROW_SPREAD` of a row spacing; :class:`NotARingError` says so in one line, before the first frame.

The result, :class:`RingGeometry`, gives the projection section (:meth:`RingGeometry.projection_sets`):
beams, the field of view from the top beam to the bottom one, columns; the ring's rows are eq. 1's
even rows, so non-uniform elevation tables (``uniform`` False) are only approximated. Its
:meth:`RingGeometry.scale_sets` scale the metric thresholds to the scene (``scene_range_m``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from caelo_graph.errors import DatasetError
from caelo_graph.types import Scan

BIN_DEG = 0.02  # elevation histogram bin (the finest beam spacing of a spinning LiDAR: ~0.1 deg)
ROW_DENSITY = 0.005  # a row bin holds at least this share of the median row-bin count
MIN_RING_FRACTION = 0.6  # at least this share of the points lie in rows, for a ring
MAX_ROW_SPREAD = 0.5  # 90% of a ring's points lie within this share of a row spacing of their row
UNIFORM_TOLERANCE = 0.1  # beam spacings within this share of the mean are even (eq. 1's rows)
MIN_TURNS = 4  # whole azimuth turns along a file stored beam by beam
MAX_POINTS = 400_000  # points of the first scans used at most (a stride keeps every part of a scan)
SCENE_QUANTILE = 0.9  # the scene's range: this quantile of the first scans' point ranges
#: The scene range at and beyond which the HDL-64E street defaults hold (KITTI's developer scans:
#: 19.5-43 m; the indoor XT32 scans: 7.5-9.8 m).
STREET_RANGE_M = 18.0
MIN_SCENE_SCALE = 0.1


class NotARingError(DatasetError):
    """The scans are not those of a spinning LiDAR's ring of beams."""


@dataclass(frozen=True)
class RingGeometry:
    """What :func:`estimate_ring_geometry` found.

    beams: number of beams (rows); elevations_deg: (beams,) each beam's elevation, top first;
    cols: columns a sweep; source: ``"ring field"`` or ``"elevation histogram"``;
    filled: beams inserted where a gap held no returns; scans / points: what was read;
    ring_fraction: the share of points in the rows.
    """

    beams: int
    elevations_deg: tuple[float, ...]
    cols: int
    source: str
    filled: int = 0
    scans: int = 0
    points: int = 0
    ring_fraction: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict)
    scene_range_m: float = STREET_RANGE_M

    @property
    def scene_scale(self) -> float:
        """``s = clip(scene_range_m / STREET_RANGE_M, MIN_SCENE_SCALE, 1)``: 1 in a street, < 1
        indoors (the thresholds shrink with the scene, as KISS-ICP's voxel follows its range)."""
        return float(np.clip(self.scene_range_m / STREET_RANGE_M, MIN_SCENE_SCALE, 1.0))

    def scale_sets(self) -> list[str]:
        """The metric defaults times :attr:`scene_scale` as ``--set`` items (none when it is 1): the
        minimum keypoint range (sigma of eq. 5), the RANSAC inlier threshold and the eq. 7 ICP
        threshold schedule (its start and floor); the motion gate off
        (``frontend/motion_gate.py``): its 0.3 m / 2 deg per 0.1 s are a car's, and a scene smaller
        than a street is no road (a handheld sensor's steps change by 2-3 deg a frame); and the
        Table 2 3D encoder (``cae3d.pt``) for the distilled one, which was distilled on streets
        and answers a room's patches less well (the XT32 room: 0.087 m ATE with Table 2, 0.095-0.124
        with distilled encoders; such scenes hold few keypoints, ~340 a frame, so it costs less)."""
        from caelo_graph.config import DetectionConfig, MatchingConfig, RegistrationConfig

        s = self.scene_scale
        if s >= 1.0:
            return []
        det, mat, reg = DetectionConfig(), MatchingConfig(), RegistrationConfig()
        return [
            f"detection.min_range_m={det.min_range_m * s:.4g}",
            f"matching.inlier_threshold_m={mat.inlier_threshold_m * s:.4g}",
            f"registration.initial_threshold_m={reg.initial_threshold_m * s:.4g}",
            f"registration.min_threshold_m={reg.min_threshold_m * s:.4g}",
            "matching.max_step_change_m=0", "matching.max_step_change_deg=0",
            "model.cae3d=cae3d.pt",
        ]

    @property
    def uniform(self) -> bool:
        """Whether the beams are evenly spaced (within :data:`UNIFORM_TOLERANCE` of the mean step)."""
        steps = -np.diff(np.asarray(self.elevations_deg))
        return bool(len(steps) == 0 or np.all(np.abs(steps - steps.mean()) <= UNIFORM_TOLERANCE * steps.mean()))

    def projection_sets(self) -> list[str]:
        """The ring as ``--set`` items of the projection section (before the user's ``--set``)."""
        beams = self.beams
        safety = max(1, math.ceil(beams * 5 / 64))
        crop_cols = max(4, (self.cols - 8) // 4 * 4)
        up, down = self.elevations_deg[0], self.elevations_deg[-1]
        return [
            f"projection.beams={beams}", f"projection.rows={beams + safety}",
            f"projection.fov_up_deg={up:.4f}", f"projection.fov_down_deg={down:.4f}",
            f"projection.cols={self.cols}", f"projection.crop_rows={beams}",
            f"projection.crop_cols={crop_cols}",
        ]

    def as_dict(self) -> dict[str, Any]:
        """For ``metrics.json`` and ``dump-config``."""
        return {
            "beams": self.beams, "cols": self.cols, "source": self.source, "uniform": self.uniform,
            "fov_up_deg": round(self.elevations_deg[0], 4), "fov_down_deg": round(self.elevations_deg[-1], 4),
            "elevations_deg": [round(e, 4) for e in self.elevations_deg], "filled_beams": self.filled,
            "scans": self.scans, "points": self.points, "ring_fraction": round(self.ring_fraction, 4),
            "scene_range_m": round(self.scene_range_m, 3), "scene_scale": round(self.scene_scale, 4),
            "scale_sets": self.scale_sets(),
        }


def _angles(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elevation and azimuth (deg) of the finite points off the origin."""
    p = np.asarray(points, np.float64)
    keep = np.isfinite(p).all(axis=1) & (np.abs(p).sum(axis=1) > 0)
    p = p[keep]
    rho = np.hypot(p[:, 0], p[:, 1])
    return np.degrees(np.arctan2(p[:, 2], rho)), np.degrees(np.arctan2(p[:, 1], p[:, 0]))


def histogram_rows(elevation_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The rows of an elevation histogram: ``(lo, hi, fraction)``, each row's bounds (deg,
    ascending) and the share of the points inside the rows (see the module docstring)."""
    e = np.asarray(elevation_deg, np.float64)
    start = math.floor(e.min() / BIN_DEG) - 1
    counts = np.bincount(np.floor(e / BIN_DEG).astype(np.int64) - start)
    counts = np.r_[counts, 0]
    occupied = counts[counts > 0]
    # the median of the well-filled bins: rows are dense, the bins between rows sparse
    typical = float(np.median(occupied[occupied >= np.quantile(occupied, 0.5)]))
    dense = counts >= max(2.0, ROW_DENSITY * typical)
    edges = np.diff(np.r_[0, dense.astype(np.int8), 0])
    first, last = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    inside = counts[dense].sum() / max(1, len(e))
    lo = (first + start) * BIN_DEG
    hi = (last + start + 1) * BIN_DEG
    return lo, hi, float(inside)


def _row_spread(elev: np.ndarray, row: np.ndarray, centres: np.ndarray) -> float:
    """The 90th percentile of the points' distance to their row's centre, in row spacings
    (median spacing of neighbouring rows): ~0 on a ring, ~1 or more on a raster or rosette."""
    if len(centres) < 2:
        return math.inf
    spacing = float(np.median(np.diff(centres)))
    return float(np.percentile(np.abs(elev - centres[row]), 90)) / max(spacing, 1e-9)


def fill_gaps(elevations: np.ndarray) -> tuple[np.ndarray, int]:
    """Beam elevations (ascending) with the beams of a gap ``k`` times the spacing on both of its
    sides inserted (``k`` = 2 or 3; see the module docstring); returns ``(elevations, inserted)``."""
    e = np.asarray(elevations, np.float64)
    if len(e) < 4:
        return e, 0
    steps = np.diff(e)
    out = [e[0]]
    inserted = 0
    for i, s in enumerate(steps):
        below = steps[i - 1] if i > 0 else None
        above = steps[i + 1] if i + 1 < len(steps) else None
        sides = [x for x in (below, above) if x is not None]
        ref = min(sides)
        k = round(s / ref)
        even = len(sides) == 2 and abs(below - above) <= UNIFORM_TOLERANCE * ref  # type: ignore[operator]
        if even and k in (2, 3) and abs(s - k * ref) <= UNIFORM_TOLERANCE * ref:
            out += [e[i] + j * s / k for j in range(1, k)]
            inserted += k - 1
        out.append(e[i + 1])
    return np.asarray(out), inserted


def azimuth_columns(azimuth_deg: np.ndarray, row: np.ndarray) -> int:
    """Columns a sweep, ``round(360 / d_h)``: ``d_h`` the median azimuth step between neighbouring
    points of one beam (``row``: each point's beam, -1 for none)."""
    order = np.lexsort((azimuth_deg, row))
    r, a = row[order], azimuth_deg[order]
    d = np.diff(a)[(np.diff(r) == 0) & (r[1:] >= 0)]
    d = d[d > 1e-4]
    if len(d) == 0:
        return 1800
    return int(min(16_384, max(4, round(360.0 / float(np.median(d))))))


def beam_ids(scan: Scan) -> tuple[np.ndarray | None, str]:
    """The beam id of every point of ``scan`` and where it comes from: the ring field
    (``Scan.ring``), or, for a scan stored beam by beam (a KITTI ``.bin``: 95% of the azimuth steps
    along the file under 2 deg, and at least :data:`MIN_TURNS` whole turns of it unwrapped),
    :func:`kitti_laser_ids`; else ``(None, "")``."""
    if scan.ring is not None and len(scan.ring) == len(scan.points):
        return np.asarray(scan.ring).astype(np.int64), "ring field"
    p = np.asarray(scan.points, np.float64)
    step = np.abs(np.diff(np.unwrap(np.arctan2(p[:, 1], p[:, 0]))))
    if len(step) == 0 or np.quantile(step, 0.95) > np.deg2rad(2.0):  # not a sweep along the file
        return None, ""
    ids = kitti_laser_ids(p)
    if ids.max() + 1 >= MIN_TURNS:
        return ids.astype(np.int64), "azimuth turns"
    return None, ""


def estimate_ring_geometry(scans: Iterable[Scan], max_scans: int = 3, name: str = "the input") -> RingGeometry:
    """The ring geometry of the first ``max_scans`` non-empty ``scans`` (see the module docstring).

    Raises :class:`NotARingError` (one line) for scans that do not fit a ring, and
    :class:`DatasetError` when the scans hold too few points to tell.
    """
    taken = [s for _, s in zip(range(max_scans), (s for s in scans if len(s.points)))]
    total = sum(len(s.points) for s in taken)
    if total < 1000:
        raise DatasetError(f"{name}: the first {len(taken)} scans hold {total} points, too few to infer the "
                           "sensor's ring; pass --sensor NAME (e.g. VLP-16, OS1-64)")
    labelled = [beam_ids(s) for s in taken]
    sources = {src for _, src in labelled}
    stride = max(1, total // MAX_POINTS)
    cloud = np.concatenate([np.asarray(s.points, np.float64) for s in taken])[::stride]
    ids = np.concatenate([i for i, _ in labelled])[::stride] if "" not in sources else None
    keep = np.isfinite(cloud).all(axis=1) & (np.abs(cloud).sum(axis=1) > 0)
    elev, azim = _angles(cloud[keep])
    scene = {"scene_range_m": float(np.quantile(np.linalg.norm(cloud[keep], axis=1), SCENE_QUANTILE))}
    lo, hi, fraction = histogram_rows(elev)
    first = int(keep[: -(-len(taken[0].points) // stride)].sum())  # the first scan's points
    if ids is not None:
        source = sources.pop() if len(sources) == 1 else "ring field"
        return replace(_from_ids(elev, azim, ids[keep], source, len(taken), len(elev), first), **scene)
    row = np.clip(np.searchsorted(hi, elev), 0, max(0, len(lo) - 1))
    centres = np.array([np.median(elev[row == r]) if np.any(row == r) else np.nan for r in range(len(lo))])
    spread = _row_spread(elev, row, centres)
    if fraction < MIN_RING_FRACTION or len(lo) < 2 or spread > MAX_ROW_SPREAD:
        raise NotARingError(
            f"{name}: not a spinning LiDAR ring: its points lie in no sharp rows of elevation (90% of them "
            f"within {spread:.2f} of a row spacing of their row's centre, a ring: within {MAX_ROW_SPREAD}); "
            "MEMS, raster and rosette scan patterns (Luminar, Livox) are not supported; convert the scans "
            "to a ring, or pass --sensor NAME if this is a spinning LiDAR"
        )
    centres = centres[np.isfinite(centres)]
    filled, inserted = fill_gaps(centres)
    cols = azimuth_columns(azim[:first], row[:first])
    return RingGeometry(len(filled), tuple(float(x) for x in filled[::-1]), cols, "elevation histogram",
                        inserted, len(taken), len(elev), fraction, **scene)


def _from_ids(elev: np.ndarray, azim: np.ndarray, ids: np.ndarray, source: str, n_scans: int,
              n_points: int, first_scan: int) -> RingGeometry:
    """Beams from per-point ids: ``max id + 1``; each beam's elevation the median of its points',
    a beam without points placed one median spacing below the lowest (drivers number beams from
    the bottom up or interleaved; either way the ring needs one row for it)."""
    ok = ids >= 0
    beams = int(ids[ok].max()) + 1
    med = np.array([np.median(elev[ids == b]) if np.any(ids == b) else np.nan for b in range(beams)])
    known = np.sort(med[np.isfinite(med)])
    missing = beams - len(known)
    if missing:
        spacing = float(np.median(np.diff(known))) if len(known) > 1 else 1.0
        known = np.sort(np.r_[known, known[0] - spacing * np.arange(1, missing + 1)])
    first = np.arange(len(ids)) < first_scan  # one sweep: the steps of several would interleave
    cols = azimuth_columns(azim[first], np.where(ok, ids, -1)[first])
    in_rows = float(np.mean(ok))
    return RingGeometry(beams, tuple(float(x) for x in known[::-1]), cols, source, missing, n_scans, n_points,
                        in_rows)


def kitti_laser_ids(points: np.ndarray) -> np.ndarray:
    """(N,) int32 laser ids of a KITTI (HDL-64E) scan as stored: laser by laser, one turn of azimuth
    each, so the id is the number of whole turns of the azimuth unwrapped along the file,
    ``floor((u - u_0) / 2 pi)``. Ids count from 0, the laser stored first."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros(0, np.int32)
    u = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
    return np.floor((u - u[0]) / (2 * np.pi)).astype(np.int32)
