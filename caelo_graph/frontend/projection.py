"""Spherical ring projection of a LiDAR scan (CAE-LO eq. 1-2, sections 3.2 and 4.1.1).

The ring is an (H, W) = (69, 1800) image of the HDL-64E sweep (64 beam rows, 5 safety rows, 0.2 deg
columns); a pixel keeps the (x, y, z) of its point, a validity mask and the point's index.

Conventions (all angles in the LiDAR frame: x forward, y left, z up):

* Elevation ``phi = atan2(z, hypot(x, y))``; step ``d_v = (fov_up - fov_down) / (beams - 1)`` ~0.4254 deg.
  Row ``u = floor((fov_up - phi) / d_v + 1/2)``: rows are centred on the beam elevations, row 0 is
  +2 deg, row 63 is -24.8 deg, each row covers +-d_v / 2 about its centre (eq. 1).
* Safety rows 64..68 continue the grid below -24.8 deg (to about -27.14 deg) for points the
  platform's motion pushes below the lowest beam; the CAE input crop [0:64, 0:1792] discards
  them. Points below the last safety row are dropped.
* Points above the top row (phi > fov_up + d_v / 2, about +2.21 deg; 0.3-3 % of a KITTI scan)
  are **dropped** by default (``above_fov="drop"``); ``"clamp"`` puts them into row 0.
* Azimuth ``theta = atan2(y, x)`` in (-pi, pi]; column ``v = floor((pi - theta) / d_h) mod W``
  with ``d_h = 360 / W`` = 0.2 deg (eq. 2). Column 0 starts straight behind the sensor
  (theta = +pi), clockwise seen from above: left (+y) is column 450, forward (+x) 900, right
  (-y) 1350; the 8 columns the crop discards (1792..1799) lie just left of straight behind.
* Points at the origin (range 0), non-finite points and points farther than
  :data:`MAX_RANGE_M` (1 km) from the sensor are dropped (:func:`in_range`): no returns come from
  there, and one such point would dominate the 2D CAE's input and its scores (eq. 3-4).
* Several points in one pixel: the **last** one (highest index in ``Scan.points``) wins
  (section 4.1.1), by ``np.maximum.at`` on the point indices (order-independent, unlike fancy
  assignment with repeated indices).
* Per-point ring ids (``Scan.ring``, passed as ``ring=``): a point's row is its beam's row
  instead of eq. 1's (one beam fills one row even where the beams are unevenly spaced);
  :func:`ring_rows` orders the ids by mean elevation (docs/design/projection.md). Ids that do not
  fit the ring fall back to eq. 1 with one warning. Without ``ring``: eq. 1-2 exactly as above.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from types import ModuleType
from typing import Any, Literal

import numpy as np

from caelo_graph.config import ProjectionConfig
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.types import SphericalRing

logger = logging.getLogger(__name__)

AboveFov = Literal["drop", "clamp"]


#: Sanity range (metres) of a LiDAR-frame point: farther points are measurement garbage (a driver's
#: sentinel, a corrupt file), not returns; no automotive LiDAR reaches 1 km (the HDL-64E: 120 m).
#: The projection drops them, and the stages that take LiDAR-frame clouds directly (ground
#: extraction, EIP ICP, frame matching) drop them too, so an absurd point never reaches a voxel grid,
#: a k-d tree or a least-squares fit.
MAX_RANGE_M = 1000.0


def in_range(points: np.ndarray, max_range_m: float = MAX_RANGE_M) -> np.ndarray:
    """(N,) bool: the points of (N, 3) ``points`` (LiDAR frame, metres) that are finite and at most
    ``max_range_m`` from the sensor (origin included). Never overflows: ``|p|^2`` of a point beyond
    ~1e154 m is inf, hence out of range, and NaN compares False."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"in_range: points must have shape (N, 3), got {p.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        r2 = np.einsum("ij,ij->i", p, p)
        return r2 <= float(max_range_m) ** 2



def _check_config(cfg: ProjectionConfig) -> None:
    if cfg.rows < cfg.beams or cfg.beams < 2 or cfg.cols < 1:
        raise ConfigError(
            f"projection: need rows >= beams >= 2 and cols >= 1, got rows={cfg.rows}, "
            f"beams={cfg.beams}, cols={cfg.cols}"
        )
    if not cfg.fov_up_deg > cfg.fov_down_deg:
        raise ConfigError(
            f"projection: fov_up_deg ({cfg.fov_up_deg}) must exceed "
            f"fov_down_deg ({cfg.fov_down_deg})"
        )
    if not (0 < cfg.crop_rows <= cfg.rows and 0 < cfg.crop_cols <= cfg.cols):
        raise ConfigError(
            f"projection: crop {cfg.crop_rows}x{cfg.crop_cols} does not fit "
            f"the ring {cfg.rows}x{cfg.cols}"
        )


def _scan_points(points: np.ndarray, cfg: ProjectionConfig, above_fov: AboveFov) -> np.ndarray:
    """``points`` as an (N, 3) float64 array, after checking ``cfg`` and ``above_fov`` (ConfigError)
    and the shape (GeometryError): the input of both projection paths."""
    _check_config(cfg)
    if above_fov not in ("drop", "clamp"):
        raise ConfigError(f"projection: above_fov must be 'drop' or 'clamp', got {above_fov!r}")
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"project_scan: points must have shape (N, 3), got {p.shape}")
    return p


def vertical_step_deg(cfg: ProjectionConfig = ProjectionConfig()) -> float:
    """Row height d_v in degrees: (fov_up - fov_down) / (beams - 1), ~0.4254 for the HDL-64E."""
    return (cfg.fov_up_deg - cfg.fov_down_deg) / (cfg.beams - 1)


def horizontal_step_deg(cfg: ProjectionConfig = ProjectionConfig()) -> float:
    """Column width d_h in degrees: 360 / cols (0.2 for 1800 columns)."""
    return 360.0 / cfg.cols


_RING_WARNED: set[str] = set()  # the ring fall-backs already warned about (once a process)


def _warn_ring_once(kind: str, message: str) -> None:
    if kind not in _RING_WARNED:
        _RING_WARNED.add(kind)
        logger.warning("%s; rows from elevation (eq. 1) instead (said once)", message)


def ring_rows(
    ring: np.ndarray, elevation: np.ndarray, valid: np.ndarray, cfg: ProjectionConfig = ProjectionConfig()
) -> np.ndarray | None:
    """The ring row of every point from its beam id (see the module docstring), or None where the
    ids do not fit the configured ring (then eq. 1 applies; warned once).

    ring: (N,) integer beam ids (``Scan.ring``); elevation: (N,) float64 ``atan2(z, hypot(x, y))``,
    radians; valid: (N,) bool, the points that count (in range, not at the origin).
    Returns (N,) float64 rows in 0..beams - 1 (0 where not ``valid``).
    """
    r = np.asarray(ring)
    if r.shape != valid.shape or r.dtype.kind not in "iu":
        _warn_ring_once("shape", f"project_scan: ring of {r.dtype} {r.shape} does not fit {valid.shape[0]} points")
        return None
    ids = r[valid].astype(np.int64)
    if len(ids) == 0:
        return np.zeros(len(r), np.float64)
    lo, hi = int(ids.min()), int(ids.max())
    if lo < 0 or hi >= cfg.beams:
        _warn_ring_once("range", f"project_scan: ring ids {lo}..{hi} are outside 0..{cfg.beams - 1} "
                        f"of the configured {cfg.beams}-beam ring")
        return None
    count = np.bincount(ids, minlength=cfg.beams)
    mean = np.bincount(ids, weights=elevation[valid], minlength=cfg.beams) / np.maximum(count, 1)
    present = np.flatnonzero(count)
    order = present[np.lexsort((present, -mean[present]))]  # highest mean elevation first, ties by id
    k = np.arange(len(order))
    if len(order) == cfg.beams:
        rows = k.astype(np.float64)
    else:  # beams without returns: eq. 1's row of each mean, strictly increasing, in 0..beams - 1
        dv = np.deg2rad(vertical_step_deg(cfg))
        target = np.floor((np.deg2rad(cfg.fov_up_deg) - mean[order]) / dv + 0.5)
        slack = np.clip(target - k, 0, cfg.beams - len(order))  # row - k, non-decreasing below
        rows = np.maximum.accumulate(slack) + k
    row_of_id = np.zeros(cfg.beams, np.float64)
    row_of_id[order] = rows
    return np.where(valid, row_of_id[np.where(valid, r, 0)], 0.0)


def pixel_of(
    points: np.ndarray,
    cfg: ProjectionConfig = ProjectionConfig(),
    above_fov: AboveFov = "drop",
    max_range_m: float = MAX_RANGE_M,
    *,
    ring: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ring pixel of every point (eq. 1-2).

    points: (N, 3) float, LiDAR frame, metres.
    max_range_m: points farther from the sensor are dropped (default :data:`MAX_RANGE_M`).
    ring: (N,) beam ids (``Scan.ring``) or None: rows from :func:`ring_rows` instead of eq. 1
        where they fit the configured ring (see the module docstring).
    Returns ``(row, col, keep)``: (N,) int64 row and column (meaningful where ``keep``), and
    (N,) bool ``keep``, False for points the ring has no pixel for (see the module docstring).
    """
    p = _scan_points(points, cfg, above_fov)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    dv = np.deg2rad(vertical_step_deg(cfg))
    dh = np.deg2rad(horizontal_step_deg(cfg))
    up = np.deg2rad(cfg.fov_up_deg)
    # Points beyond ~1e154 m overflow hypot (and NaN rows are invalid): both are dropped below.
    with np.errstate(over="ignore", invalid="ignore"):
        rho = np.hypot(x, y)
        elev = np.arctan2(z, rho)
        # eq. 1: rows centred on the beam elevations; floor(t + 0.5) == round half up.
        row = np.floor((up - elev) / dv + 0.5)
        # eq. 2: column 0 at theta = +pi, clockwise.
        col = np.floor((np.pi - np.arctan2(y, x)) / dh)
        keep = in_range(p, max_range_m) & ((rho > 0) | (z != 0))
        beam_row = None if ring is None else ring_rows(ring, elev, keep, cfg)
        if beam_row is not None:
            row = beam_row  # every kept point has its beam's row: above_fov does not apply
        else:
            keep &= row < cfg.rows
            if above_fov == "clamp":
                row = np.maximum(row, 0.0)
            else:
                keep &= row >= 0
    row_i = np.where(keep, row, 0).astype(np.int64)
    col_i = np.where(keep, col, 0).astype(np.int64) % cfg.cols
    return row_i, col_i, keep


def project_scan(
    points: np.ndarray,
    cfg: ProjectionConfig = ProjectionConfig(),
    above_fov: AboveFov = "drop",
    max_range_m: float = MAX_RANGE_M,
    *,
    kernels: ModuleType | None = None,
    ring: np.ndarray | None = None,
) -> SphericalRing:
    """Project a scan onto the spherical ring (eq. 1-2); a pixel's last point wins (sec. 4.1.1).

    points: (N, 3) float64, LiDAR frame, metres (``Scan.points``); N may be 0.
    above_fov: points above the top row are dropped (``"drop"``, default) or put in row 0
        (``"clamp"``).
    max_range_m: points farther from the sensor are dropped (default :data:`MAX_RANGE_M`), as are
        points at the origin and non-finite ones; a scan of only such points gives an empty ring.
    kernels: the compute path (:mod:`caelo_graph.frontend.compiled`): the kernels package runs
        :func:`caelo_graph.kernels.ring_index` (the same ring bit for bit, ~4x faster, GIL-free),
        None the numpy path below.
    ring: (N,) per-point beam ids (``Scan.ring``), or None: see :func:`ring_rows`; without it the
        ring is eq. 1-2's, bit for bit.
    Returns a :class:`SphericalRing` with xyz (rows, cols, 3) float32 (zero where empty), mask
    (rows, cols) bool and point_index (rows, cols) int64 (-1 where empty), (69, 1800) by default.
    """
    if kernels is not None:
        return _project_compiled(kernels, points, cfg, above_fov, max_range_m, ring)
    row, col, keep = pixel_of(points, cfg, above_fov, max_range_m, ring=ring)
    n_pix = cfg.rows * cfg.cols
    index = np.full(n_pix, -1, dtype=np.int64)
    kept = np.flatnonzero(keep)
    if len(kept):
        np.maximum.at(index, row[kept] * cfg.cols + col[kept], kept)
    dropped = len(row) - len(kept)
    if dropped:
        logger.debug("project_scan: %d of %d points outside the ring", dropped, len(row))
    mask = index >= 0
    # A zero row appended at the end: index -1 (empty pixel) gathers it.
    # Only kept points are cast to float32 (a dropped one may not fit; its row is never gathered).
    table = np.zeros((len(row) + 1, 3), dtype=np.float32)
    table[kept] = np.asarray(points, dtype=np.float64)[kept]
    xyz = table[index]
    return SphericalRing(
        xyz=xyz.reshape(cfg.rows, cfg.cols, 3),
        mask=mask.reshape(cfg.rows, cfg.cols),
        point_index=index.reshape(cfg.rows, cfg.cols),
    )


def _project_compiled(
    kernels: Any, points: np.ndarray, cfg: ProjectionConfig, above_fov: AboveFov, max_range_m: float,
    ring: np.ndarray | None = None,
) -> SphericalRing:
    """:func:`project_scan` through :func:`caelo_graph.kernels.ring_index`: the angles by numpy
    (the same ufuncs as :func:`pixel_of`, so the same bits), the pixel rules in one compiled pass;
    with a ring that fits, the rows of :func:`ring_rows` through
    :func:`caelo_graph.kernels.ring_index_rows`."""
    p = np.ascontiguousarray(_scan_points(points, cfg, above_fov))
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    with np.errstate(over="ignore", invalid="ignore"):
        rho = np.hypot(x, y)
        elev = np.arctan2(z, rho)
        azim = np.arctan2(y, x)
        beam_row = None
        if ring is not None:
            valid = in_range(p, max_range_m) & ((rho > 0) | (z != 0))
            beam_row = ring_rows(ring, elev, valid, cfg)
    if beam_row is not None:
        rows_i = np.where(valid, beam_row, -1).astype(np.int64)
        index, xyz, kept = kernels.ring_index_rows(
            p, rows_i, azim, float(np.deg2rad(horizontal_step_deg(cfg))), int(cfg.rows), int(cfg.cols),
        )
    else:
        index, xyz, kept = kernels.ring_index(
            p, rho, elev, azim,
            float(np.deg2rad(cfg.fov_up_deg)),
            float(np.deg2rad(vertical_step_deg(cfg))),
            float(np.deg2rad(horizontal_step_deg(cfg))),
            int(cfg.rows), int(cfg.cols), float(max_range_m) ** 2, above_fov == "clamp",
        )
    if len(p) - kept:
        logger.debug("project_scan: %d of %d points outside the ring", len(p) - kept, len(p))
    return SphericalRing(
        xyz=xyz.reshape(cfg.rows, cfg.cols, 3),
        mask=(index >= 0).reshape(cfg.rows, cfg.cols),
        point_index=index.reshape(cfg.rows, cfg.cols),
    )


def crop_mask(ring: SphericalRing, cfg: ProjectionConfig = ProjectionConfig()) -> np.ndarray:
    """The mask of the CAE input crop: (crop_rows, crop_cols) bool, (64, 1792) by default."""
    return ring.mask[: cfg.crop_rows, : cfg.crop_cols]


def cae_input(ring: SphericalRing, cfg: ProjectionConfig = ProjectionConfig()) -> np.ndarray:
    """The 2D CAE's input (Table 1): the ring's (x, y, z) crop [0:64, 0:1792], channels first.

    Returns (3, crop_rows, crop_cols) float32, C-contiguous, LiDAR frame metres, zero where empty.
    """
    if ring.xyz.shape[0] < cfg.crop_rows or ring.xyz.shape[1] < cfg.crop_cols:
        raise GeometryError(
            f"cae_input: ring {ring.xyz.shape[:2]} is smaller than the crop "
            f"{cfg.crop_rows}x{cfg.crop_cols}"
        )
    crop = ring.xyz[: cfg.crop_rows, : cfg.crop_cols]
    return np.ascontiguousarray(crop.transpose(2, 0, 1), dtype=np.float32)


def cae_inputs(
    rings: Sequence[SphericalRing], cfg: ProjectionConfig = ProjectionConfig()
) -> np.ndarray:
    """Batched :func:`cae_input`: (B, 3, crop_rows, crop_cols) float32; B may be 0."""
    out = np.empty((len(rings), 3, cfg.crop_rows, cfg.crop_cols), dtype=np.float32)
    for b, ring in enumerate(rings):
        out[b] = cae_input(ring, cfg)
    return out
