"""Per-point time and motion compensation ("deskewing") of spinning-LiDAR scans.

A spinning LiDAR takes a turn (~0.1 s) to sweep a scan while the vehicle moves; each point is
measured from the pose the sensor had at that point's time. :func:`deskew_points` moves every
point into the sensor frame at one reference time with a constant-velocity motion, as KISS-ICP's
``DeSkewScan`` does: with ``xi = Log(T_{j-1,j})`` the motion over one scan period ``dt`` and
``s_i = (t_i - t_ref) / dt``, the point becomes ``Exp(s_i xi) p_i`` (Barfoot, *State Estimation
for Robotics*, eq. 7.85-7.86 for the closed form of ``Exp``). The reference time is the middle of
the scan's time span (:data:`REFERENCE`): a deskewed scan's pose is the sensor pose at mid-scan.

Per-point time (``Scan.time``, float32 seconds from the scan's first point) comes from:

- a time field of the file or message (:data:`TIME_FIELDS`, or ``time_sec`` + ``time_nsec``);
  :func:`seconds_from_start` tells seconds, milliseconds, microseconds and nanoseconds apart by
  the span of the values (a scan lasts well under 2 s);
- else, for a spinning ring stored in firing order, the azimuth (:func:`azimuth_time`): the
  direction of the turn and its start are taken from the order of the points;
- else none (``"none"``: the scan is left as it is).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np

from caelo_graph import se3
from caelo_graph.types import Edge, Keypoints, Scan

#: Per-point time field names, in order of preference (drivers' spellings: Ouster ``t``, Velodyne
#: ``time``, Hesai ``timestamp``, Nebula ``time_stamp``, Livox ``offset_time``).
TIME_FIELDS = ("t", "time", "time_stamp", "timestamp", "offset_time", "time_offset", "timeOffset")
#: Split seconds / nanoseconds fields (Luminar).
SPLIT_TIME_FIELDS = ("time_sec", "time_nsec")
#: The time a deskewed scan (and its pose) refers to.
REFERENCE = "mid-scan"
#: Sweep period (s) assumed for azimuth time: a 10 Hz spinning LiDAR.
DEFAULT_PERIOD_S = 0.1
#: Rounds of :meth:`Deskewer.refine_edges` (keypoints deskewed with the edge's motion, refit): on
#: the benchmark's drive 2 rounds give steps closer to the truth but no better trajectory.
REFIT_ROUNDS = 1

TimeSource = Literal["field", "azimuth", "none"]


def seconds_from_start(values: np.ndarray) -> np.ndarray:
    """(N,) times of any unit -> (N,) float32 seconds from the scan's start.

    Values already relative to the scan (the smallest in [0, span]: a driver's offsets, some of
    whose first points may have been dropped) keep their origin; absolute stamps (an epoch time,
    far beyond the span) are taken from the earliest. Integer fields are nanoseconds (Ouster ``t``,
    Livox ``offset_time``, Nebula ``time_stamp``), subtracted in int64 so that absolute stamps lose
    nothing; for float fields the unit is told by the span: < 2 -> s, < 2e3 -> ms, < 2e6 -> us, else
    ns (a 0.1 s sweep spans 0.1, 100, 1e5 or 1e8). Non-finite values read 0."""
    v = np.asarray(values)
    if len(v) == 0:
        return np.zeros(0, np.float32)
    if v.dtype.kind in "iu":
        lo, hi = int(v.min()), int(v.max())
        origin = lo if lo < 0 or lo > hi - lo else 0
        rel = (v.astype(np.int64) - origin).astype(np.float64)
    else:
        v = np.where(np.isfinite(v), v.astype(np.float64), np.nan)
        lo, hi = (float(np.nanmin(v)), float(np.nanmax(v))) if np.isfinite(v).any() else (0.0, 0.0)
        rel = np.nan_to_num(v - (lo if lo < 0 or lo > hi - lo else 0.0), nan=0.0)
    span = float(rel.max() - rel.min())
    scale = 1e-9 if v.dtype.kind in "iu" else 1.0 if span < 2.0 else 1e-3 if span < 2e3 else 1e-6 if span < 2e6 else 1e-9
    return (rel * scale).astype(np.float32)


def split_seconds(sec: np.ndarray, nsec: np.ndarray) -> np.ndarray:
    """``time_sec`` + ``time_nsec`` fields -> (N,) float32 seconds from the earliest."""
    total = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
    return ((total - total.min()) * 1e-9).astype(np.float32) if len(total) else np.zeros(0, np.float32)


def time_from_fields(get, names) -> np.ndarray | None:  # noqa: ANN001 - a column getter, a name set
    """Per-point seconds from a record's fields: ``get(name)`` is field ``name``'s (N,) values,
    ``names`` the field names. The first of :data:`TIME_FIELDS`, else ``time_sec`` + ``time_nsec``,
    else None."""
    name = next((n for n in TIME_FIELDS if n in names), None)
    if name is not None:
        return seconds_from_start(get(name))
    if all(n in names for n in SPLIT_TIME_FIELDS):
        return split_seconds(get(SPLIT_TIME_FIELDS[0]), get(SPLIT_TIME_FIELDS[1]))
    return None


def azimuth_time(points: np.ndarray, period_s: float = DEFAULT_PERIOD_S) -> np.ndarray | None:
    """(N,) float32 seconds from the azimuth of a spinning ring stored in firing order, or None.

    Consecutive points of a ring stored in firing order (beam by beam, or column by column) lie
    close in azimuth: the mean wrapped step must be under 3 deg, else (shuffled, sorted, or not a
    ring) None. The direction of the turn is the sign of the summed wrapped steps (which must
    cover at least half a turn), its start the first point's azimuth; a point's time is its angle
    turned from the start, ``period_s`` a full turn."""
    if len(points) < 16:
        return None
    az = np.arctan2(points[:, 1], points[:, 0])
    step = np.angle(np.exp(1j * np.diff(az)))  # wrapped to (-pi, pi]
    if float(np.mean(np.abs(step))) > np.deg2rad(3.0):
        return None
    total = float(step.sum())
    if abs(total) < np.pi:
        return None
    turned = np.mod((az - az[0]) * np.sign(total), 2 * np.pi)
    return (turned * (period_s / (2 * np.pi))).astype(np.float32)


def scan_time(points: np.ndarray, time: np.ndarray | None,
              period_s: float = DEFAULT_PERIOD_S) -> tuple[np.ndarray | None, TimeSource]:
    """The per-point time to deskew a scan with, and where it came from.

    The scan's time field (``"field"``) where it spans at least a fifth of ``period_s``; a field
    spanning less while the points cover a whole turn holds offsets within each packet (Nebula's
    ``time_stamp`` of a VLP-16: 1.3 ms, restarting every ~100 points), and then, as without a
    field, the azimuth (``"azimuth"``, :func:`azimuth_time`); else ``(None, "none")``."""
    if time is not None and len(time) and float(time.max() - time.min()) >= 0.2 * period_s:
        return time, "field"
    az = azimuth_time(points, period_s)
    if az is not None:
        return az, "azimuth"
    if time is not None and len(time) and float(time.max() - time.min()) > 0:
        return time, "field"
    return None, "none"


def reference_time(time: np.ndarray) -> float:
    """The reference time (s from the scan start) of :data:`REFERENCE`: the middle of the span."""
    return 0.5 * (float(time.min()) + float(time.max())) if len(time) else 0.0


def _deskew_loop(points: np.ndarray, time: np.ndarray, t_ref: float, dt: float, k: np.ndarray, v: np.ndarray,
                 theta: float, out: np.ndarray) -> None:
    """:func:`deskew_points`' closed form, point by point, with ``s_i = (t_i - t_ref) / dt`` taken
    here, for ``|s theta| < 0.2`` (the caller's check; compiled by numba where it runs)."""
    k0, k1, k2, v0, v1, v2 = k[0], k[1], k[2], v[0], v[1], v[2]
    kv0, kv1, kv2 = k1 * v2 - k2 * v1, k2 * v0 - k0 * v2, k0 * v1 - k1 * v0
    kkv0, kkv1, kkv2 = k1 * kv2 - k2 * kv1, k2 * kv0 - k0 * kv2, k0 * kv1 - k1 * kv0
    inv, inv_dt = (1.0 / theta if theta > 1e-12 else 0.0), 1.0 / dt
    for i in range(points.shape[0]):
        s = (np.float64(time[i]) - t_ref) * inv_dt
        a = s * theta
        a2 = a * a
        # |a| < 0.2 rad: Taylor series, relative error < a^8 / 9! < 7e-12 (no branch: the loop vectorises)
        sa = a * (1.0 - a2 * (1.0 / 6.0) * (1.0 - a2 * (1.0 / 20.0) * (1.0 - a2 * (1.0 / 42.0))))
        c1 = a2 * 0.5 * (1.0 - a2 * (1.0 / 12.0) * (1.0 - a2 * (1.0 / 30.0) * (1.0 - a2 * (1.0 / 56.0))))
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        kp0, kp1, kp2 = k1 * p2 - k2 * p1, k2 * p0 - k0 * p2, k0 * p1 - k1 * p0
        kkp0, kkp1, kkp2 = k1 * kp2 - k2 * kp1, k2 * kp0 - k0 * kp2, k0 * kp1 - k1 * kp0
        ct, st = c1 * inv, (a - sa) * inv
        out[i, 0] = p0 + sa * kp0 + c1 * kkp0 + s * v0 + ct * kv0 + st * kkv0
        out[i, 1] = p1 + sa * kp1 + c1 * kkp1 + s * v1 + ct * kv1 + st * kkv1
        out[i, 2] = p2 + sa * kp2 + c1 * kkp2 + s * v2 + ct * kv2 + st * kkv2


@functools.cache
def _compiled() -> Callable[..., None]:
    """:func:`_deskew_loop` compiled by numba with fused multiply-adds (``CAELO_GRAPH_NUMBA``
    honoured; its series has no numpy bits to keep), else the loop vectorised by :func:`_deskew_numpy`."""
    from caelo_graph.kernels import enabled, kernel

    return kernel(_deskew_loop, fma=True) if enabled() else _deskew_numpy


def _deskew_numpy(points: np.ndarray, time: np.ndarray, t_ref: float, dt: float, k: np.ndarray, v: np.ndarray,
                  theta: float, out: np.ndarray) -> None:
    """:func:`_deskew_loop` in numpy (~90 ms for 120k points instead of ~1.3)."""
    s = (time.astype(np.float64) - t_ref) * (1.0 / dt)
    a = s * theta
    sa, c1 = np.sin(a), 1.0 - np.cos(a)
    kp = np.cross(k, points)
    kv = np.cross(k, v)
    ct, st = (c1 / theta, (a - sa) / theta) if theta > 1e-12 else (0.0 * s, 0.0 * s)
    out[:] = points + sa[:, None] * kp + c1[:, None] * np.cross(k, kp) + s[:, None] * v
    out += ct[:, None] * kv + st[:, None] * np.cross(k, kv)


def deskew_points(points: np.ndarray, time: np.ndarray, T_step: np.ndarray, dt: float,
                  t_ref: float | None = None) -> np.ndarray:
    """Points into the sensor frame at ``t_ref`` (default :func:`reference_time`) with the
    constant-velocity motion ``T_step`` (``T_{j-1,j}``, 4x4) over ``dt`` seconds.

    With ``xi = [w, v] = Log(T_step)``, ``theta = |w|``, ``k = w / theta`` and
    ``s = (t - t_ref) / dt``: ``Exp(s xi) p = R(s) p + t(s)`` where
    ``R(s) p = p + sin(s theta) k x p + (1 - cos(s theta)) k x (k x p)`` and
    ``t(s) = s v + (1 - cos(s theta)) / theta k x v + (s theta - sin(s theta)) / theta k x (k x v)``
    (the closed-form SE(3) exponential). points: (N, 3) float64; time: (N,) seconds (float32 as
    ``Scan.time``, or float64); returns (N, 3) float64."""
    if len(points) == 0:
        return points
    xi = se3.log(T_step)
    w, v = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    k = w / theta if theta > 1e-12 else np.zeros(3)
    out = np.empty((len(points), 3), np.float64)
    lo, hi = float(time.min()), float(time.max())
    t_ref = 0.5 * (lo + hi) if t_ref is None else float(t_ref)
    small = theta * max(hi - t_ref, t_ref - lo) / dt < 0.2  # the kernel's series holds
    (_compiled() if small else _deskew_numpy)(np.ascontiguousarray(points, dtype=np.float64),
                                              np.ascontiguousarray(time), t_ref, float(dt), k, v, theta, out)
    return out


def _direction_grid(points: np.ndarray, bins: tuple[int, int] = (720, 64)) -> np.ndarray:
    """(M,) int64 cell of each point's direction on an azimuth x elevation grid (0.5 x ~2.8 deg)."""
    az = np.arctan2(points[:, 1], points[:, 0])
    el = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    a = np.clip(((az + np.pi) / (2 * np.pi) * bins[0]).astype(np.int64), 0, bins[0] - 1)
    e = np.clip(((el + np.pi / 2) / np.pi * bins[1]).astype(np.int64), 0, bins[1] - 1)
    return a * bins[1] + e


class DirectionTimes:
    """The time at which a scan swept each direction: the mean time of its points in each cell of
    an azimuth x elevation grid (:func:`_direction_grid` with ``bins``; a spinning ring and a
    raster scan alike sweep each direction at one time). Built once a frame, looked up for any
    points (:meth:`__call__`)."""

    def __init__(self, points: np.ndarray, time: np.ndarray, bins: tuple[int, int] = (720, 64)) -> None:
        self.bins, self.reference = bins, reference_time(time)
        n = bins[0] * bins[1]
        cells = _direction_grid(points, bins)
        self.count = np.bincount(cells, minlength=n)
        self.mean = np.bincount(cells, weights=time.astype(np.float64), minlength=n) / np.maximum(self.count, 1)

    def __call__(self, queries: np.ndarray) -> np.ndarray:
        """(Q,) float64 time of each query point; the scan's reference time where its cell is empty."""
        q = _direction_grid(queries, self.bins)
        return np.where(self.count[q] > 0, self.mean[q], self.reference)


def time_by_direction(points: np.ndarray, time: np.ndarray, queries: np.ndarray,
                      bins: tuple[int, int] = (720, 64)) -> np.ndarray:
    """(Q,) float64 time of each query point from the scan's points in the same direction cell
    (:class:`DirectionTimes`)."""
    return DirectionTimes(points, time, bins)(queries)


#: :class:`Deskewer`'s direction grid (1 x 5.6 deg) and the scan points it is built from (every
#: n-th, ~32k): ~2 points a cell, ~1 ms a frame; a 1 deg cell spans 0.3 ms of a 10 Hz turn.
FRAME_GRID_BINS, FRAME_GRID_POINTS = (360, 32), 32768


class Deskewer:
    """The odometry's deskewing (``data.deskew``): one per run, frames in order.

    :meth:`first_pass` deskews scan j with the constant-velocity motion (the last step,
    ``T_{j-2,j-1}``) before its front end; :meth:`refine_edges` redoes it on the keypoints of
    frames j-1 and j with the motion edge (j-1, j) measured and refits the edges;
    :meth:`second_pass` / :meth:`redo` redo it on the frame's EIPs and ground points with a refined
    motion before the keyframe ICP (undo ``Exp(s xi)``, apply ``Exp(s xi')``). Poses then refer to each scan's :data:`REFERENCE` time.
    mode: ``on``, ``off`` or ``auto``: on unless ``compensated`` (the input is deskewed already);
    with ``compensated`` None (not known) only scans with a time field are deskewed, not those
    whose time would come from the azimuth. :meth:`adopt_first` lets the first scan decide for
    the run: without a time to deskew by, deskewing is off and the front ends may run in parallel.
    """

    def __init__(self, mode: str = "auto", compensated: bool | None = False,
                 period_s: float = DEFAULT_PERIOD_S) -> None:
        self.mode, self.period_s = mode, float(period_s)
        self.compensated = None if compensated is None else bool(compensated)
        self.sources: dict[str, int] = {"field": 0, "azimuth": 0, "none": 0}
        self.frames = 0
        self.ms: list[float] = []
        self._prev_stamp: float | None = None
        self._kept: dict[int, tuple[np.ndarray, np.ndarray, float, float, np.ndarray]] = {}
        self._kp_motion: dict[int, np.ndarray] = {}  # the motion frame j's keypoints carry
        self._kp_time: dict[int, np.ndarray] = {}  # frame j's keypoints' times
        self.refine_ms: list[float] = []
        self.redo_ms = 0.0  # summed: the keyframe ICP's frames
        self._grid: dict[int, DirectionTimes] = {}
        self.untimed = False  # auto, and the run's first scan had no time to deskew by (adopt_first)

    @property
    def enabled(self) -> bool:
        return self.mode == "on" or (self.mode == "auto" and self.compensated is not True and not self.untimed)

    def adopt(self, scans: object) -> None:
        """Take ``scans.motion_compensated`` (a sequence's) where this deskewer does not know it."""
        if self.compensated is None and hasattr(scans, "motion_compensated"):
            self.compensated = bool(getattr(scans, "motion_compensated"))

    def adopt_first(self, first: Scan | None) -> None:
        """Where deskewing is ``auto``, the run's first scan decides whether there is a time to
        deskew by: its time field, or (input known to be distorted) the azimuth time of its points
        in firing order. Without one, deskewing is off for the run, and the frames' front ends need
        not wait for the motion of the frames before them. The scans of one run come from one
        sensor: a later scan with a time the first lacked is not deskewed."""
        if self.mode != "auto" or self.compensated is True or first is None or first.is_empty:
            return
        if self.compensated is None:
            self.untimed = first.time is None  # azimuth time only for input known to be distorted
        else:
            self.untimed = scan_time(first.points, first.time, self.period_s)[0] is None

    def _dt(self, stamp: float) -> float:
        prev, self._prev_stamp = self._prev_stamp, float(stamp)
        dt = float(stamp) - prev if prev is not None else self.period_s
        return dt if 0 < dt <= 10 * self.period_s else self.period_s

    def first_pass(self, j: int, scan: Scan, T_step: np.ndarray) -> Scan:
        """Scan j deskewed with ``T_step`` (the motion over one scan period); as it is where
        deskewing is off, its points carry no time, or no motion is known (frame 0)."""
        import time as clock

        if not self.enabled or scan.is_empty:
            return scan
        t0 = clock.perf_counter()
        dt = self._dt(scan.stamp)
        if self.mode == "auto" and self.compensated is None and scan.time is None:
            time, source = None, "none"  # not known to be distorted: no azimuth time
        else:
            time, source = scan_time(scan.points, scan.time, self.period_s)
        self.sources[source] += 1
        if time is None:
            return scan
        t_ref = reference_time(time)
        points = deskew_points(scan.points, time, T_step, dt, t_ref) if j > 0 else scan.points
        self._kept[j] = (points, time, t_ref, dt, T_step)
        if j > 0:
            self._kp_motion[j] = T_step
        self.frames += j > 0
        self.ms.append((clock.perf_counter() - t0) * 1e3)
        return dataclasses.replace(scan, points=points, time=time)

    def directions(self, j: int) -> DirectionTimes:
        """Frame j's :class:`DirectionTimes` (:data:`FRAME_GRID_BINS`, from every n-th point of
        its first pass), built at the first call."""
        if j not in self._grid:
            scan_pts, time = self._kept[j][:2]
            n = max(1, len(scan_pts) // FRAME_GRID_POINTS)
            self._grid[j] = DirectionTimes(scan_pts[::n], time[::n], FRAME_GRID_BINS)
        return self._grid[j]

    def second_pass(self, j: int, points: np.ndarray | None, T_step: np.ndarray,
                    time: np.ndarray | None = None) -> np.ndarray | None:
        """Frame j's points (its EIPs or ground, deskewed by :meth:`first_pass`) deskewed again with
        the refined motion ``T_step``, each at ``time`` (its point's time, (M,)) where given, else
        at its direction's (:meth:`directions`); None and frames without a first pass as they are."""
        kept = self._kept.get(j)
        if kept is None or points is None or len(points) == 0 or j == 0:
            return points
        t_ref, dt, T_used = kept[2:]
        t = time if time is not None and len(time) == len(points) else self.directions(j)(points).astype(np.float32)
        undone = deskew_points(points, t, se3.inverse(T_used), dt, t_ref)
        return deskew_points(undone, t, T_step, dt, t_ref)

    def redo(self, j: int, arrays: list[np.ndarray | None], T_step: np.ndarray,
             times: list[np.ndarray | None] | None = None) -> list[np.ndarray | None]:
        """:meth:`second_pass` of each of frame j's arrays (EIPs, ground), with ``times`` (each
        array's per-point time, or None); ``T_step`` then counts as the motion they carry, so that a
        later call with a better motion replaces it."""
        import time as clock

        t0 = clock.perf_counter()
        times = times if times is not None else [None] * len(arrays)
        out = [self.second_pass(j, a, T_step, t) for a, t in zip(arrays, times)]
        if j in self._kept:
            self._kept[j] = (*self._kept[j][:4], T_step)
            self.redo_ms += (clock.perf_counter() - t0) * 1e3
        return out

    def redo_front_end(self, f: int, fe: Any, poses: list[np.ndarray]) -> None:
        """Frame f's front end (a :class:`~caelo_graph.frontend.parallel.FrontEnd`: its ``eips``,
        each at its point's time by ``eip_index``, and ``ground``) deskewed again with
        :meth:`scan_motion`, in place: the keyframe ICP's second pass."""
        kept, index = self._kept.get(f), fe.eip_index
        eip_time = kept[1][index] if kept is not None and index is not None else None
        fe.eips, fe.ground = self.redo(f, [fe.eips, fe.ground], self.scan_motion(poses, f), [eip_time, None])

    def keypoints_at(self, j: int, kp: Keypoints, T_step: np.ndarray) -> Keypoints:
        """Frame j's keypoints deskewed again with ``T_step`` (undo the motion they carry, apply
        ``T_step``), each at its point's time (``kp.point_index``), else at the time of its
        direction (:meth:`directions`)."""
        kept = self._kept.get(j)
        if kept is None or len(kp.xyz) == 0:
            return kp
        _, time, t_ref, dt, _ = kept
        if j not in self._kp_time:
            if kp.point_index is not None and len(kp.point_index) == len(kp.xyz):
                self._kp_time[j] = time[kp.point_index]
            else:
                self._kp_time[j] = self.directions(j)(kp.xyz).astype(np.float32)
        t, carried = self._kp_time[j], self._kp_motion.get(j)
        xyz = kp.xyz if carried is None else deskew_points(kp.xyz, t, se3.inverse(carried), dt, t_ref)
        self._kp_motion[j] = T_step
        return dataclasses.replace(kp, xyz=deskew_points(xyz, t, T_step, dt, t_ref))

    def refine_edges(self, j: int, window: Mapping[int, Any], edges: list[Edge], poses: list[np.ndarray],
                     edge: Edge, cfg: Any) -> Edge:
        """The RANSAC edge (j-1, j) once more, with the motion it measured: frame j-1's keypoints
        deskewed with the motion centred on it, ``Exp(Log(T_{j-2,j}) / 2)``, frame j's with
        ``T_{j-1,j}`` (the first pass took ``T_{j-2,j-1}``), then the edge refit on its inlier
        pairs (:func:`refit_edge`). Edge (j-2, j-1), ``edges[-1]``, is refit too (frame j-1's
        keypoints moved), and pose j-1, ``poses[-1]``, follows it (both lists are the odometry's,
        updated in place). ``window``: the frames' front ends (their ``keypoints`` replaced);
        ``cfg``: the matching section. Returns edge (j-1, j) refit."""
        import time as clock

        before = edges[-1] if edges else None
        a, b = window.get(j - 1), window.get(j)
        if (not edge.success or len(edge.inlier_pairs) == 0 or a is None or b is None
                or j not in self._kept or j - 1 not in self._kept):
            return edge
        t0 = clock.perf_counter()
        for _ in range(REFIT_ROUNDS):
            T = edge.T_i_j
            centred = se3.exp(0.5 * se3.log(before.T_i_j @ T)) if before is not None else T
            a.keypoints = self.keypoints_at(j - 1, a.keypoints, centred)
            b.keypoints = self.keypoints_at(j, b.keypoints, T)
            edge = refit_edge(edge, a.keypoints.xyz, b.keypoints.xyz, cfg)
        c = window.get(j - 2)
        if before is not None and c is not None and before.success and len(before.inlier_pairs):
            edges[-1] = refit_edge(before, c.keypoints.xyz, a.keypoints.xyz, cfg)
            poses[-1] = se3.orthonormalise(poses[-2] @ edges[-1].T_i_j)
        self.refine_ms.append((clock.perf_counter() - t0) * 1e3)
        return edge

    def scan_motion(self, poses: list[np.ndarray], f: int) -> np.ndarray:
        """Frame f's motion over a scan: ``Exp(Log(T_{f-1,f+1}) / 2)`` once f + 1 is registered,
        else ``T_{f-1,f}``."""
        if f + 1 < len(poses):
            return se3.exp(0.5 * se3.log(se3.relative(poses[f - 1], poses[f + 1])))
        return se3.relative(poses[f - 1], poses[f])

    def forget_before(self, k: int) -> None:
        for store in (self._kept, self._kp_motion, self._kp_time, self._grid):
            for f in [f for f in store if f < k]:
                del store[f]

    def summary(self) -> dict:
        """For metrics.json: the mode, whether it ran, the time sources, the cost (ms a frame: the
        first pass's and the edge refit's medians, the keyframe ICP's redo spread over the frames,
        and their sum, ``ms_per_frame_total``)."""
        return {"mode": self.mode, "input_motion_compensated": self.compensated, "deskewed": self.frames > 0,
                "frames_deskewed": self.frames, "time_source": dict(self.sources), "untimed_input": self.untimed,
                "pose_time": REFERENCE
                if self.frames else "scan (no per-point time used)",
                "ms_per_frame_median": float(np.median(self.ms)) if self.ms else 0.0,
                "refit_ms_per_frame_median": float(np.median(self.refine_ms)) if self.refine_ms else 0.0,
                "redo_ms_per_frame_mean": self.redo_ms / max(self.frames, 1),
                "ms_per_frame_total": (float(np.median(self.ms)) if self.ms else 0.0)
                + (float(np.median(self.refine_ms)) if self.refine_ms else 0.0) + self.redo_ms / max(self.frames, 1)}


def refit_edge(edge: Edge, xyz_i: np.ndarray, xyz_j: np.ndarray, cfg: Any) -> Edge:
    """``edge`` (i, j) refit on its inlier pairs between keypoints ``xyz_i`` and ``xyz_j``, from
    its transform: least squares with the Cauchy weights of the RANSAC's final refit
    (``cfg.refine_scale_m``, ``cfg.refine_iterations``; a plain fit where the scale is 0), and
    the information of the pairs at the new transform."""
    from caelo_graph.frontend.information import information_from_correspondences

    p = edge.inlier_pairs
    src, tgt = xyz_j[p[:, 1]], xyz_i[p[:, 0]]
    T = _cauchy_refit_path()(src, tgt, edge.T_i_j, float(cfg.refine_scale_m), int(cfg.refine_iterations))
    info = information_from_correspondences(src, tgt, T, cfg.point_sigma_floor_m, f"edge ({edge.i}, {edge.j})")
    return dataclasses.replace(edge, T_i_j=T, information=info)


#: :func:`refit_edge`'s convergence: no entry of ``[R | t]`` moves by 10 um (or 1e-5 rad) more.
REFIT_TOL = 1e-5


def _cauchy_refit_numpy(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, scale: float, iterations: int) -> np.ndarray:
    """IRLS with Cauchy weights from ``T`` (the numpy path of
    :func:`caelo_graph.kernels.rigid.cauchy_refit`, which documents it)."""
    for _ in range(max(iterations, 1) if scale > 0 else 1):
        r = np.linalg.norm(se3.transform_points(T, src) - tgt, axis=1)
        T_new = se3.kabsch(src, tgt, 1.0 / (1.0 + (r / scale) ** 2) if scale > 0 else None)
        step = np.abs(T_new[:3] - T[:3]).max()
        T = T_new
        if step < REFIT_TOL:
            break
    return T


@functools.cache
def _cauchy_refit_path() -> Callable[..., np.ndarray]:
    """The compiled refit (one call, ~20 us for 700 pairs instead of ~0.6 ms) where the kernels
    run (``CAELO_GRAPH_NUMBA`` honoured), else :func:`_cauchy_refit_numpy`."""
    from caelo_graph.kernels import enabled

    if not enabled():
        return _cauchy_refit_numpy
    from caelo_graph.kernels.rigid import cauchy_refit

    def compiled(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, scale: float, iterations: int) -> np.ndarray:
        out = np.empty((4, 4))
        cauchy_refit(np.ascontiguousarray(src, np.float64), np.ascontiguousarray(tgt, np.float64),
                     np.ascontiguousarray(T, np.float64), scale, iterations, REFIT_TOL, out)
        return out

    return compiled
