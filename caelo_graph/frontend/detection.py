"""Interest points from the 2D CAE's response layer (CAE-LO eq. 3-5, section 3.2) and EIPs.

Stages, each a plain function:

1. :func:`compute_response`: the response layer of Table 1 (Conv 3x3/32 + Conv 1x1/8, both ReLU)
   on the (x, y, z) ring crop gives an 8-D response vector per pixel (eq. 3).
2. :func:`score_map`: the score of a valid pixel is the smallest L2 distance between its response
   and that of any valid neighbour in its (2h+1)^2 window (eq. 4). A pixel whose response differs
   from all its neighbours is distinctive.
3. :func:`select_keypoints`: scores below delta = 0.2 and points nearer than sigma = 10 m are
   dropped, and the N_delta = 1024 highest scores are kept (eq. 5).
4. :func:`extended_interest_points`: the valid ring pixels within h_E = 7 of each interest point
   (section 4.3), for the EIP ICP.

The border, the window and h_E are the HDL-64E's; on a ring of B beams their extents along the
rows scale by B / 64 (:func:`ring_extents`), so that a 16-beam ring keeps rows to detect on.

:class:`Detector` chains them (batched through the CNN); :func:`detect` / :func:`detect_batch`
are the library entry points and load the shipped ``cae2d.pt`` weights when no model is given.

Absurd points never reach these stages: :func:`~caelo_graph.frontend.projection.project_scan` drops the
points that are not finite, at the origin or beyond
:data:`~caelo_graph.frontend.projection.MAX_RANGE_M` (1 km), so every ring pixel, keypoint and EIP (taken
from ring pixels, or the scan points those pixels index) is a point within range.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType

from typing import TYPE_CHECKING, Union

import numpy as np

from caelo_graph.config import DetectionConfig, ProjectionConfig
from caelo_graph.frontend.compiled import ComputePath, select
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.models.numpy_inference import ResponseLayer
from caelo_graph.frontend.projection import cae_inputs, project_scan
from caelo_graph.types import ExtendedInterestPoints, Keypoints, Scan, SphericalRing

logger = logging.getLogger(__name__)

#: Score of pixels that are not candidates (empty, on the border, or with too few valid neighbours).
SKIPPED = -np.inf

if TYPE_CHECKING:
    from caelo_graph.models.cae2d import CAE2D

#: What computes the response: the torch module (any device), or its response layer in numpy
#: (:class:`~caelo_graph.models.numpy_inference.ResponseLayer`, the CPU default: no torch).
ResponseModel = Union["CAE2D", ResponseLayer]

_MODEL_CACHE: dict[str, ResponseModel] = {}

#: The ring the detection defaults are tuned on (KITTI's HDL-64E): on a ring of other beams the
#: border, window and EIP extents along the rows scale by beams / 64 (a row of a 16-beam ring
#: spans four of its rows); along the columns (azimuth) they stay.
REFERENCE_BEAMS = 64


@dataclass(frozen=True)
class RingExtents:
    """Half-extents in ring pixels (rows, columns) of eq. 4's border and window and of the EIP
    windows of section 4.3, for one ring; :func:`ring_extents` makes them."""

    border_rows: int
    border_cols: int
    window_rows: int
    window_cols: int
    eip_rows: int
    eip_cols: int


def _scaled(value: int, beams: int, least: int) -> int:
    """``value`` rows of the 64-beam ring on a ring of ``beams`` rows, rounded half up, >= ``least``."""
    return max(least, int(value * beams / REFERENCE_BEAMS + 0.5)) if value > 0 else value


def ring_extents(cfg: DetectionConfig, beams: int = REFERENCE_BEAMS) -> RingExtents:
    """``cfg``'s border, window and EIP half-sizes on a ring of ``beams`` rows: the rows scaled
    by ``beams / 64`` (the window keeps >= 1 row), the columns as given; at 64 beams exactly ``cfg``'s.
    A 16-beam ring gets a 2-row border (8 would leave none of its 16 rows) and 2-row EIP windows."""
    if beams < 1:
        raise ConfigError(f"detection: the ring needs >= 1 beam, got {beams}")
    return RingExtents(
        border_rows=_scaled(cfg.border, beams, 0), border_cols=cfg.border,
        window_rows=_scaled(cfg.window_half, beams, 1), window_cols=cfg.window_half,
        eip_rows=_scaled(cfg.eip_half, beams, 0), eip_cols=cfg.eip_half,
    )



# --------------------------------------------------------------------------------------------------
# eq. 3: response
# --------------------------------------------------------------------------------------------------
def compute_response(
    model: ResponseModel, inputs: np.ndarray, device: str = "cpu", batch_size: int = 8
) -> np.ndarray:
    """Response vectors of the 2D CAE (eq. 3, Table 1 layers 1-2) for a batch of ring crops.

    model: a :class:`CAE2D` (only ``model.response`` runs, not the decoder), or its response
        layer in numpy (:class:`~caelo_graph.models.numpy_inference.ResponseLayer`, CPU only; the
        same responses within float32 tolerance).
    inputs: (B, 3, H, W) float32, the (x, y, z) crops of :func:`caelo_graph.frontend.projection.cae_inputs`,
        LiDAR frame metres; (64, 1792) by default.
    device: torch device to run on; the result always comes back to the CPU.
    batch_size: scans per forward pass.
    Returns (B, H, W, 8) float32, channels last, C-contiguous.
    """
    x = np.asarray(inputs)
    if x.ndim != 4 or x.shape[1] != 3:
        raise GeometryError(f"compute_response: inputs must have shape (B, 3, H, W), got {x.shape}")
    if batch_size < 1:
        raise ConfigError(f"compute_response: batch_size must be >= 1, got {batch_size}")
    x = np.ascontiguousarray(x, dtype=np.float32)
    if isinstance(model, ResponseLayer):
        if device != "cpu":
            raise ConfigError(f"compute_response: the numpy response layer runs on the CPU, not {device}")
        return model.response_channels_last(x)
    import torch

    b, _, h, w = x.shape
    out = np.empty((b, h, w, 8), dtype=np.float32)
    with torch.inference_mode():
        for s in range(0, b, batch_size):
            t = torch.from_numpy(x[s : s + batch_size]).to(device)
            out[s : s + batch_size] = model.response_channels_last(t).to("cpu").numpy()
    return out


# --------------------------------------------------------------------------------------------------
# eq. 4: score map
# --------------------------------------------------------------------------------------------------
def _half_offsets(hy: int, hx: int) -> list[tuple[int, int]]:
    """Offsets (dy, dx) of the (2 hy + 1) x (2 hx + 1) window without the centre, one of each
    +-pair."""
    return [(dy, dx) for dy in range(hy + 1) for dx in range(-hx, hx + 1) if dy > 0 or dx > 0]


def _distance(diff: np.ndarray) -> np.ndarray:
    """||diff||_2 over the last axis of an (h, w, C) float32 array -> (h, w) float32.

    For C = 8 the squares are summed in a fixed order, ((0 + 4) + (1 + 5)) + ((2 + 6) + (3 + 7))
    (numpy's einsum order on AVX machines, so the scores are the earlier einsum's there), so that
    the compiled :func:`caelo_graph.kernels.score_map8` gives the same bits on every machine.
    """
    if diff.shape[-1] != 8:
        return np.sqrt(np.einsum("ijc,ijc->ij", diff, diff))
    sq = diff * diff
    return np.sqrt(
        ((sq[..., 0] + sq[..., 4]) + (sq[..., 1] + sq[..., 5]))
        + ((sq[..., 2] + sq[..., 6]) + (sq[..., 3] + sq[..., 7]))
    )


def score_map(
    response: np.ndarray,
    mask: np.ndarray,
    cfg: DetectionConfig = DetectionConfig(),
    *,
    beams: int = REFERENCE_BEAMS,
    kernels: ModuleType | None = None,
) -> np.ndarray:
    """Interest score of every pixel (eq. 4).

    response: (H, W, C) float32 response vectors (C = 8), channels last.
    mask: (H, W) bool, valid pixels of the crop (``ring.mask[:64, :1792]``).
    Returns (H, W) float32: for a valid pixel p with at least ``cfg.min_valid_neighbours`` valid
    neighbours q in its window (half-size ``cfg.window_half``), outside a ``cfg.border``-pixel
    frame, ``min_q ||R(p) - R(q)||_2``; every other pixel holds :data:`SKIPPED` (-inf). Neighbours
    outside the image count as invalid (no azimuth wrap: the crop is not the full circle).
    beams: the ring's beam rows; window and border rows scale with them (:func:`ring_extents`).

    kernels: the compute path: the kernels package runs :func:`caelo_graph.kernels.score_map8`
        for 8-D responses (the same scores bit for bit, GIL-free); None the numpy path below.
    """
    r = np.asarray(response)
    m = np.asarray(mask, dtype=bool)
    if r.ndim != 3 or m.shape != r.shape[:2]:
        raise GeometryError(
            f"score_map: response must be (H, W, C) and mask (H, W), got {r.shape} and {m.shape}"
        )
    h, bd = cfg.window_half, cfg.border
    if h < 1 or bd < 0:
        raise ConfigError(f"detection: window_half must be >= 1 and border >= 0, got {h} and {bd}")
    ext = ring_extents(cfg, beams)
    hy, hx, by, bx = ext.window_rows, ext.window_cols, ext.border_rows, ext.border_cols
    if kernels is not None and r.shape[2] == 8:
        return kernels.score_map8(
            np.ascontiguousarray(r, dtype=np.float32), np.ascontiguousarray(m), hy, hx, by, bx,
            int(cfg.min_valid_neighbours),
        )
    return _score_map_numpy(r, m, hy, hx, by, bx, cfg.min_valid_neighbours)


def _score_map_numpy(
    r: np.ndarray, m: np.ndarray, hy: int, hx: int, by: int, bx: int, min_valid: int
) -> np.ndarray:
    """:func:`score_map` in numpy: vectorised over shifted arrays, each +-offset pair once (the
    distance is symmetric)."""
    H, W = m.shape
    score = np.full((H, W), SKIPPED, dtype=np.float32)
    if H - 2 * by <= 0 or W - 2 * bx <= 0 or not m.any():
        return score
    # Work on the interior plus a window margin (the neighbours of interior pixels), padded by a
    # window more with invalid pixels so that every shift stays in bounds.
    y0, y1 = max(by - hy, 0), min(H - by + hy, H)
    x0, x1 = max(bx - hx, 0), min(W - bx + hx, W)
    sh, sw = y1 - y0, x1 - x0
    rp = np.zeros((sh + 2 * hy, sw + 2 * hx, r.shape[2]), dtype=np.float32)
    mp = np.zeros((sh + 2 * hy, sw + 2 * hx), dtype=bool)
    rp[hy : hy + sh, hx : hx + sw] = r[y0:y1, x0:x1]
    mp[hy : hy + sh, hx : hx + sw] = m[y0:y1, x0:x1]
    best = np.full(mp.shape, np.inf, dtype=np.float32)
    count = np.zeros(mp.shape, dtype=np.int16)
    # Every pair (p, p + o) with both ends inside the padded frame, once per +-offset pair.
    P0, P1 = mp.shape
    for dy, dx in _half_offsets(hy, hx):
        # p ranges over the padded array where p + (dy, dx) is also inside it.
        ya, yb = 0, P0 - dy
        xa, xb = max(0, -dx), P1 - max(0, dx)
        a = rp[ya:yb, xa:xb]
        b = rp[ya + dy : yb + dy, xa + dx : xb + dx]
        both = mp[ya:yb, xa:xb] & mp[ya + dy : yb + dy, xa + dx : xb + dx]
        d = _distance(a - b)
        d = np.where(both, d, np.float32(np.inf))
        np.minimum(best[ya:yb, xa:xb], d, out=best[ya:yb, xa:xb])
        np.minimum(
            best[ya + dy : yb + dy, xa + dx : xb + dx],
            d,
            out=best[ya + dy : yb + dy, xa + dx : xb + dx],
        )
        count[ya:yb, xa:xb] += both
        count[ya + dy : yb + dy, xa + dx : xb + dx] += both
    ok = mp & (count >= min_valid)
    inner = np.where(ok, best, np.float32(SKIPPED))[hy : hy + sh, hx : hx + sw]
    score[y0:y1, x0:x1] = inner
    # The border frame itself is excluded.
    score[:by] = SKIPPED
    score[H - by :] = SKIPPED
    score[:, :bx] = SKIPPED
    score[:, W - bx :] = SKIPPED
    return score


# --------------------------------------------------------------------------------------------------
# eq. 5: selection
# --------------------------------------------------------------------------------------------------
def _pixel_xyz(ring: SphericalRing, flat: np.ndarray, points: np.ndarray | None) -> np.ndarray:
    """(K, 3) float64 LiDAR-frame xyz of flat ring pixels, from the scan's points when given."""
    if points is not None and len(flat):
        return np.asarray(points, dtype=np.float64)[ring.point_index.reshape(-1)[flat]]
    return ring.xyz.reshape(-1, 3)[flat].astype(np.float64)


def select_keypoints(
    score: np.ndarray,
    ring: SphericalRing,
    cfg: DetectionConfig = DetectionConfig(),
    points: np.ndarray | None = None,
) -> Keypoints:
    """Interest points from a score map (eq. 5).

    score: (h, w) float32 score map of the crop (:func:`score_map`), h <= ring rows, w <= ring cols;
        pixel (row, col) of the score map is pixel (row, col) of the ring.
    ring: the scan's :class:`SphericalRing`.
    points: optional (N, 3) float64 ``Scan.points``; the keypoints' xyz are then the exact scan
        points (else the ring's float32 xyz).
    Keeps valid pixels with score >= delta (``cfg.score_threshold``) and range >= sigma
    (``cfg.min_range_m``, 3-D distance to the sensor), then the ``cfg.max_keypoints`` highest
    scores, sorted by descending score; equal scores keep raster (row-major pixel) order. Fewer
    candidates than ``max_keypoints``: all are returned and a warning is logged.
    Returns :class:`Keypoints` (xyz (K, 3) float64 LiDAR frame, pixel (K, 2) int64 (row, col),
    score (K,) float32), on unique pixels by construction.
    """
    s = np.asarray(score, dtype=np.float32)
    if s.ndim != 2 or s.shape[0] > ring.mask.shape[0] or s.shape[1] > ring.mask.shape[1]:
        raise GeometryError(
            f"select_keypoints: score map {s.shape} does not fit the ring {ring.mask.shape}"
        )
    h, w = s.shape
    flat_local = np.flatnonzero(ring.mask[:h, :w] & (s >= cfg.score_threshold))  # raster order
    rows, cols = np.divmod(flat_local, w)
    near = np.linalg.norm(ring.xyz[rows, cols].astype(np.float64), axis=1) < cfg.min_range_m
    flat_local = flat_local[~near]
    cs = s.reshape(-1)[flat_local]
    n, k = len(flat_local), cfg.max_keypoints
    if n > k > 0:
        kth = np.partition(cs, n - k)[n - k]  # the k-th largest score
        keep = cs >= kth
        flat_local, cs = flat_local[keep], cs[keep]
    order = np.argsort(-cs, kind="stable")[: max(k, 0)]
    flat_local, cs = flat_local[order], cs[order]
    if n < k:
        logger.warning(
            "select_keypoints: only %d candidate pixels (score >= %g, range >= %g m), "
            "fewer than %d",
            n,
            cfg.score_threshold,
            cfg.min_range_m,
            k,
        )
    rows, cols = np.divmod(flat_local, w)
    flat_ring = rows * ring.mask.shape[1] + cols
    return Keypoints(
        xyz=_pixel_xyz(ring, flat_ring, points).reshape(-1, 3),
        pixel=np.stack([rows, cols], axis=1).astype(np.int64).reshape(-1, 2),
        score=cs.astype(np.float32),
        point_index=ring.point_index.reshape(-1)[flat_ring].astype(np.int64),
    )


# --------------------------------------------------------------------------------------------------
# section 4.3: extended interest points
# --------------------------------------------------------------------------------------------------
def extended_interest_points(
    keypoints: Keypoints,
    ring: SphericalRing,
    cfg: DetectionConfig = DetectionConfig(),
    points: np.ndarray | None = None,
    *,
    beams: int = REFERENCE_BEAMS,
    kernels: ModuleType | None = None,
) -> ExtendedInterestPoints:
    """Extended interest points (section 4.3): valid ring pixels within h_E of each keypoint.

    keypoints: from :func:`select_keypoints` (sorted by descending score).
    ring: the scan's :class:`SphericalRing`; windows are clipped to the ring (no azimuth wrap).
    points: optional (N, 3) float64 ``Scan.points`` for exact xyz (else the ring's float32 xyz).
    Window: the pixels with |drow| <= h_E rows and |dcol| <= h_E (``cfg.eip_half``; the rows
    scaled by ``beams / 64``, :func:`ring_extents`), the keypoint's own pixel included. A pixel in several windows appears **once**, assigned to the
    first (highest-scoring) keypoint. Order: by keypoint, then raster order within the window.
    kernels: the compute path: the kernels package runs :func:`caelo_graph.kernels.eip_pixels`
        (the same EIPs); None the numpy path below.
    Returns :class:`ExtendedInterestPoints` (xyz (M, 3) float64 LiDAR frame, keypoint (M,) int64).
    """
    if cfg.eip_half < 0:
        raise ConfigError(f"detection: eip_half must be >= 0, got {cfg.eip_half}")
    ext = ring_extents(cfg, beams)
    hr, hc = ext.eip_rows, ext.eip_cols
    H, W = ring.mask.shape
    K = len(keypoints)
    if K == 0:
        return ExtendedInterestPoints(xyz=np.zeros((0, 3)), keypoint=np.zeros(0, dtype=np.int64))
    if kernels is not None:
        flat, kp = kernels.eip_pixels(
            np.ascontiguousarray(keypoints.pixel, dtype=np.int64), np.ascontiguousarray(ring.mask), hr, hc
        )
        return ExtendedInterestPoints(xyz=_pixel_xyz(ring, flat, points).reshape(-1, 3), keypoint=kp,
                                      point_index=ring.point_index.reshape(-1)[flat].astype(np.int64))
    rr = keypoints.pixel[:, 0, None, None] + np.arange(-hr, hr + 1)[None, :, None]  # (K, Sr, 1)
    cc = keypoints.pixel[:, 1, None, None] + np.arange(-hc, hc + 1)[None, None, :]  # (K, 1, Sc)
    rr, cc = np.broadcast_arrays(rr, cc)
    kp = np.broadcast_to(np.arange(K, dtype=np.int64)[:, None, None], rr.shape)
    inside = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
    flat = (rr * W + cc)[inside]
    kp = kp[inside]
    valid = ring.mask.reshape(-1)[flat]
    flat, kp = flat[valid], kp[valid]
    owner = np.full(H * W, K, dtype=np.int64)
    np.minimum.at(owner, flat, kp)  # the lowest keypoint index wins, order-independent
    first = owner[flat] == kp
    flat, kp = flat[first], kp[first]
    return ExtendedInterestPoints(xyz=_pixel_xyz(ring, flat, points).reshape(-1, 3), keypoint=kp,
                                      point_index=ring.point_index.reshape(-1)[flat].astype(np.int64))


# --------------------------------------------------------------------------------------------------
# the detector
# --------------------------------------------------------------------------------------------------
@dataclass
class StageTimes:
    """Milliseconds per stage of the last :meth:`Detector.detect_batch` call, summed over scans."""

    projection: float = 0.0
    response: float = 0.0
    scoring: float = 0.0
    selection: float = 0.0
    eips: float = 0.0

    @property
    def total(self) -> float:
        return self.projection + self.response + self.scoring + self.selection + self.eips


@dataclass(eq=False)
class Detector:
    """Ring projection -> 2D CAE response -> scores -> keypoints and EIPs (eq. 1-5, section 4.3).

    model: a :class:`CAE2D` (moved to ``device`` and set to eval mode in place), or its response
        layer in numpy (:class:`~caelo_graph.models.numpy_inference.ResponseLayer`, CPU).
    batch_size: scans per CNN forward pass in :meth:`detect_batch` / :meth:`detect_rings`.
    use_numba: the compute path of projection, scores and EIPs, chosen here once
        (:func:`caelo_graph.frontend.compiled.select`; the same results either way): None
        (default) the kernels where numba is available, from the detector's second scan on, so
        that a one-scan run does not pay numba's start-up; False: numpy; True: the kernels.
    ``times`` holds the per-stage milliseconds of the last call.
    """

    model: ResponseModel
    cfg: DetectionConfig = field(default_factory=DetectionConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    device: str = "cpu"
    batch_size: int = 8
    times: StageTimes = field(default_factory=StageTimes)
    use_numba: bool | None = None
    path: ComputePath = field(init=False, repr=False)
    _scans: int = field(default=0, init=False, repr=False)

    def _kernels_now(self, n: int) -> ModuleType | None:
        """The kernels (or None) for a call on ``n`` more scans (counted; races harmlessly)."""
        first = self._scans == 0
        self._scans += n
        return self.path.kernels(first)

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ConfigError(f"Detector: batch_size must be >= 1, got {self.batch_size}")
        self.path = select(self.use_numba)
        if not isinstance(self.model, ResponseLayer):
            self.model = self.model.to(self.device).eval()
        elif self.device != "cpu":
            raise ConfigError(f"Detector: the numpy response layer runs on the CPU, not {self.device}")

    def detect(self, scan: Scan) -> tuple[Keypoints, ExtendedInterestPoints]:
        """One scan -> (keypoints, EIPs); see :func:`select_keypoints` and the EIP function."""
        return self.detect_batch([scan])[0]

    def detect_timed(self, scan: Scan) -> tuple[Keypoints, ExtendedInterestPoints, StageTimes]:
        """:meth:`detect` plus its stage times, without touching ``self.times`` (thread-safe:
        several threads may call it on one detector)."""
        times = StageTimes()
        use = self._kernels_now(1)
        t0 = time.perf_counter()
        ring = project_scan(scan.points, self.projection, kernels=use, ring=scan.ring)
        times.projection += (time.perf_counter() - t0) * 1e3
        kps, eips = self._detect_chunk([ring], [scan.points], times, use)[0]
        return kps, eips, times

    def detect_ring(
        self, ring: SphericalRing, points: np.ndarray | None = None
    ) -> tuple[Keypoints, ExtendedInterestPoints]:
        """A projected ring (and optionally its scan's (N, 3) points) -> (keypoints, EIPs)."""
        return self.detect_rings([ring], None if points is None else [points])[0]

    def detect_batch(self, scans: Sequence[Scan]) -> list[tuple[Keypoints, ExtendedInterestPoints]]:
        """Scans -> one (keypoints, EIPs) per scan, in order.

        Works in chunks of ``batch_size`` scans (one CNN pass each), so memory stays bounded.
        """
        times = StageTimes()
        out: list[tuple[Keypoints, ExtendedInterestPoints]] = []
        for s0 in range(0, len(scans), self.batch_size):
            chunk = scans[s0 : s0 + self.batch_size]
            use = self._kernels_now(len(chunk))
            t0 = time.perf_counter()
            rings = [project_scan(s.points, self.projection, kernels=use, ring=s.ring) for s in chunk]
            times.projection += (time.perf_counter() - t0) * 1e3
            out.extend(self._detect_chunk(rings, [s.points for s in chunk], times, use))
        self.times = times
        return out

    def detect_rings(
        self, rings: Sequence[SphericalRing], points: Sequence[np.ndarray] | None = None
    ) -> list[tuple[Keypoints, ExtendedInterestPoints]]:
        """Rings (and optionally their scans' (N, 3) points) -> one (keypoints, EIPs) per ring."""
        if points is not None and len(points) != len(rings):
            raise GeometryError(f"detect_rings: {len(rings)} rings but {len(points)} point arrays")
        times = StageTimes()
        out: list[tuple[Keypoints, ExtendedInterestPoints]] = []
        for s0 in range(0, len(rings), self.batch_size):
            pts = None if points is None else points[s0 : s0 + self.batch_size]
            chunk = rings[s0 : s0 + self.batch_size]
            out.extend(self._detect_chunk(chunk, pts, times, self._kernels_now(len(chunk))))
        self.times = times
        return out

    def _detect_chunk(
        self,
        rings: Sequence[SphericalRing],
        points: Sequence[np.ndarray] | None,
        times: StageTimes,
        kernels: ModuleType | None = None,
    ) -> list[tuple[Keypoints, ExtendedInterestPoints]]:
        pc = self.projection
        t = time.perf_counter()
        resp = compute_response(self.model, cae_inputs(rings, pc), self.device, self.batch_size)
        times.response += (time.perf_counter() - t) * 1e3
        results = []
        for b, ring in enumerate(rings):
            pts = None if points is None else points[b]
            t0 = time.perf_counter()
            score = score_map(
                resp[b], ring.mask[: pc.crop_rows, : pc.crop_cols], self.cfg, beams=pc.beams,
                kernels=kernels,
            )
            t1 = time.perf_counter()
            kps = select_keypoints(score, ring, self.cfg, pts)
            t2 = time.perf_counter()
            eips = extended_interest_points(kps, ring, self.cfg, pts, beams=pc.beams, kernels=kernels)
            t3 = time.perf_counter()
            times.scoring += (t1 - t0) * 1e3
            times.selection += (t2 - t1) * 1e3
            times.eips += (t3 - t2) * 1e3
            results.append((kps, eips))
        return results


def default_model(device: str = "cpu") -> ResponseModel:
    """The shipped ``cae2d.pt`` weights for ``device``, loaded once per device and cached: on the
    CPU its response layer in numpy (:func:`response_model`), elsewhere the torch module.

    Raises :class:`caelo_graph.errors.WeightsError` when the shipped file is missing or unfit.
    """
    if device not in _MODEL_CACHE:
        _MODEL_CACHE[device] = response_model("cae2d.pt", device)
    return _MODEL_CACHE[device]


def response_model(name_or_path: str, device: str = "cpu") -> ResponseModel:
    """The 2D CAE of a weights file for ``device``: on the CPU its response layer in numpy
    (torch is not imported), where the file reads without torch; else
    :func:`~caelo_graph.models.loading.load_cae2d` (which gives the one-line errors)."""
    if device == "cpu":
        from caelo_graph.errors import WeightsError
        from caelo_graph.models.numpy_inference import load_response_layer

        try:
            return load_response_layer(name_or_path)
        except WeightsError:
            pass  # torch's loader reads it or says why not
    from caelo_graph.models.loading import load_cae2d

    return load_cae2d(name_or_path, device=device)


def detect(
    scan: Scan,
    model: ResponseModel | None = None,
    cfg: DetectionConfig = DetectionConfig(),
    projection: ProjectionConfig = ProjectionConfig(),
    device: str = "cpu",
) -> tuple[Keypoints, ExtendedInterestPoints]:
    """Interest points and EIPs of one scan (eq. 1-5, section 4.3).

    scan: a :class:`Scan` (points (N, 3) float64, LiDAR frame).
    model: a :class:`CAE2D` or a response layer; None loads the shipped weights (cached per device).
    Returns (keypoints, eips); see :class:`Detector`.
    """
    return detect_batch([scan], model, cfg, projection, device)[0]


def detect_batch(
    scans: Sequence[Scan],
    model: ResponseModel | None = None,
    cfg: DetectionConfig = DetectionConfig(),
    projection: ProjectionConfig = ProjectionConfig(),
    device: str = "cpu",
    batch_size: int = 8,
) -> list[tuple[Keypoints, ExtendedInterestPoints]]:
    """Batched :func:`detect`: one (keypoints, eips) per scan, in order."""
    net = default_model(device) if model is None else model
    return Detector(net, cfg, projection, device, batch_size).detect_batch(scans)
