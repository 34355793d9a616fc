"""The odometry: a per-frame step that reads like the paper's Figure 1, and ``run`` over a sequence.

Per frame j (:meth:`Odometry.register_frame`):

1. detect interest points and EIPs on the spherical ring (eq. 1-5, section 4.3);
2. describe them with the 3D CAE at three scales (section 3.3);
3. match to frame j-1 and fit ``T_{j-1,j}`` by RANSAC (section 4.2); a failed or implausible pair
   gets a constant-velocity prediction and is marked;
4. push the edge into the keyframe selector (eq. 6); when a keyframe k is decided, refine the
   keyframe edge (k_prev, k) by EIP ICP with a decaying threshold (section 3.4, eq. 7), and with
   loop closure search the keyframe database and update the online keyframe graph
   (:mod:`caelo_graph.backend.online`).

:meth:`Odometry.finish` closes the last keyframe, then a back end
(:mod:`caelo_graph.backend.trajectory`: ``none``, ``backward`` or ``graph``) turns the chain and
the refined keyframe edges into the final trajectory.

Steps 1-2 depend on the scan alone (:meth:`Odometry.front_end`), so :meth:`Odometry.register_frames`
runs them for the next frames in worker threads (:mod:`caelo_graph.frontend.parallel`) while the
main thread does steps 3-4 in order. Deskewing (:mod:`caelo_graph.frontend.deskew`): each scan with
the last step's motion (front ends then in order), keypoints, keyframes' EIPs and ground again.

Memory is bounded: only the frames since the last keyframe keep their front ends and their edges'
inlier pairs; every earlier frame keeps only its pose and its edge (transform, information).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from caelo_graph import se3
from caelo_graph.backend.trajectory import apply_backend
from caelo_graph.config import PipelineConfig
from caelo_graph.errors import GeometryError
from caelo_graph.frontend.deskew import Deskewer
from caelo_graph.frontend.motion_gate import MAX_REFUSED_IN_A_ROW, MotionGate  # noqa: F401 - re-exported
from caelo_graph.frontend.parallel import FrontEnd, frame_workers, parallel_front_ends, peek, torch_threads
from caelo_graph.types import Edge, Scan

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """Outputs of a run. Poses are LiDAR poses ``T_w_lidar_i`` (N, 4, 4), world = frame 0's LiDAR.

    interrupted: the run stopped early (a signal, or ``error``); the result covers the frames done.
    error: ``"frame k: Type: message"`` when an unexpected error in frame k ended the run (the
    result then covers frames 0..k-1), else None.
    """

    poses: np.ndarray
    poses_f2f: np.ndarray
    keyframes: list[int]
    edges: list[Edge]
    keyframe_edges: list[Edge]
    failed_frames: list[int]
    flags: dict[int, list[str]]
    timings_ms: dict[str, float]
    frames_per_second: float
    interrupted: bool = False
    backend: str = "none"
    rejected_refinements: list[tuple[int, int]] = field(default_factory=list)
    descriptor_dtype: str = "float32"  # what description.dtype ("auto") resolved to
    loops: list[Any] = field(default_factory=list)  # loops.LoopClosure, accepted or not (--loops)
    loop_stats: dict[str, Any] | None = None  # None without --loops
    error: str | None = None
    deskew: dict[str, Any] = field(default_factory=dict)  # Deskewer.summary()
    motion_gate: str = ""  # MotionGate.summary()

    @property
    def loop_edges(self) -> list[Edge]:
        """The accepted loop edges (kind "loop", i < j)."""
        return [c.edge for c in self.loops if c.accepted and c.edge is not None]

    def f2f_stats(self) -> dict[str, Any]:
        ransac = [e for e in self.edges if e.kind == "ransac" and e.success]
        n = len(self.edges)
        return {
            "pairs": n,
            "ransac_success_pct": 100.0 * len(ransac) / n if n else None,
            "inlier_ratio_pct": 100.0 * float(np.mean([e.inlier_ratio for e in ransac])) if ransac else None,
            "iterations_mean": float(np.mean([e.iterations for e in ransac])) if ransac else None,
            "failed_frames": self.failed_frames,
            "keyframes": len(self.keyframes),
            "keyframe_gap_mean": float(np.mean(np.diff(self.keyframes))) if len(self.keyframes) > 1 else None,
            "refined_keyframe_edges": len(self.keyframe_edges),
            "rejected_refinements": [list(p) for p in self.rejected_refinements],
            "motion_gate": self.motion_gate,
            "flags": {str(k): v for k, v in sorted(self.flags.items())},
            "frames_per_second": self.frames_per_second,
            "timings_ms_per_frame": self.timings_ms,
            "interrupted": self.interrupted,
            "error": self.error,
            "backend": self.backend,
            "descriptor_dtype": self.descriptor_dtype,
        }


_NO_PAIRS = np.zeros((0, 2), dtype=np.int64)


def scan_digest(points: np.ndarray) -> tuple[int, float]:
    """A cheap fingerprint of a scan, (N, sum of every ~N/97-th point), to flag duplicated scans."""
    if len(points) == 0:
        return (0, 0.0)
    return (len(points), float(points[:: max(1, len(points) // 97)].sum()))


def scan_from_points(points: np.ndarray, index: int) -> Scan:
    """A :class:`Scan` from an (N, 3) ``x, y, z`` or (N, 4) ``x, y, z, intensity`` array (metres,
    LiDAR frame, as KISS-ICP's ``register_frame`` takes it); stamp ``index / 10``, intensity 0
    where there is no fourth column."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4) or not np.issubdtype(pts.dtype, np.number):
        raise GeometryError(f"register_frame: expected an (N, 3) or (N, 4) array of numbers, got "
                            f"shape {pts.shape}, dtype {pts.dtype}")
    intensity = pts[:, 3].astype(np.float32) if pts.shape[1] == 4 else np.zeros(len(pts), np.float32)
    return Scan(index, index / 10.0, np.ascontiguousarray(pts[:, :3], dtype=np.float64), intensity)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


class _Timer:
    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)

    def add(self, name: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.total[name] += (t1 - t0) * 1e3
        return t1


class FrameMarks:
    """Per-frame bookkeeping of a run: flags (reader's, "empty", the front end's, "duplicate",
    "ransac_failed", "implausible_step", "refinement_failed"), the frames whose RANSAC step was
    not taken, and time per stage (ms, summed)."""

    def __init__(self) -> None:
        self.flags: dict[int, list[str]] = defaultdict(list)
        self.failed: list[int] = []
        self.timer = _Timer()

    def mark(self, j: int, *flags: str) -> None:
        for flag in flags:
            if flag not in self.flags[j]:
                self.flags[j].append(flag)

    def front_end(self, j: int, scan: Scan, fe: FrontEnd) -> None:
        """The reader's flags (e.g. "unreadable"), "empty" for a scan without points, the front end's."""
        self.mark(j, *scan.flags, *(("empty",) if scan.is_empty else ()), *fe.flags)
        for name, ms in fe.times.items():
            self.timer.total[name] += ms

    def drop_from(self, j: int) -> None:
        """Forget the marks of frames >= j."""
        for f in [f for f in self.flags if f >= j]:
            del self.flags[f]
        self.failed[:] = [f for f in self.failed if f < j]


class Odometry:
    """CAE-LO odometry with a selectable back end; feed scans in order with :meth:`register_frame`
    (or :meth:`register_frames`, which computes the next front ends in parallel), then :meth:`finish`.

    Only the frames since the last keyframe keep their :class:`FrontEnd` (:attr:`window`); every
    earlier frame keeps its pose and its edge, whose inlier pairs are dropped once the keyframe
    selector has used them. motion_compensated: whether the scans are deskewed already (None:
    the sequence given to :meth:`register_frames` says, else unknown; see
    :class:`~caelo_graph.frontend.deskew.Deskewer`).
    """

    def __init__(self, cfg: PipelineConfig, detector: Any = None, describer: Any = None,
                 motion_compensated: bool | None = None) -> None:
        from caelo_graph.frontend.keyframes import KeyframeSelector
        from caelo_graph.frontend.compiled import select
        from caelo_graph.frontend.stages import build_describer, build_detector

        # Imported here, not in the first frame's worker threads. Open3D (~0.6 s) is not: the
        # registration imports it at the first keyframe ICP, which a one-frame run never reaches
        # (its ground extraction is numpy).
        import caelo_graph.frontend.matching  # noqa: F401
        import caelo_graph.frontend.icp  # noqa: F401

        self.cfg = cfg
        self.detector = detector if detector is not None else build_detector(cfg)
        self.describer = describer if describer is not None else build_describer(cfg)
        self.path = getattr(self.detector, "path", None) or select()  # the run's, for ground and ICP too
        self._grounds = 0  # front ends so far (the first scan's ground takes numpy, as its detection)
        self.rng = np.random.default_rng(cfg.matching.seed)
        self.selector = KeyframeSelector(cfg.keyframes)
        self.deskewer = Deskewer(getattr(cfg.data, "deskew", "auto"), motion_compensated)
        self.marks = FrameMarks()
        self.poses: list[np.ndarray] = []  # T_w_j, frame to frame
        self.edges: list[Edge] = []  # edges[j - 1] = (j - 1, j)
        self.window: dict[int, FrontEnd] = {}  # frames since the last keyframe
        self.prev: FrontEnd | None = None  # frame len(self.poses) - 1
        self.keyframes: list[int] = [0]
        self.keyframe_edges: dict[int, Edge] = {}  # refined (k_prev, k), keyed by k
        self.rejected: list[tuple[int, int]] = []
        self.last_motion = np.eye(4)
        self.gate = MotionGate(cfg.matching)  # refuses RANSAC steps far off the prediction
        self._prev_stamp = 0.0  # the stamp (s) of frame len(self.poses) - 1
        self.t_start: float | None = None
        self._edges_stripped = 0  # self.edges[:n] no longer hold their inlier pairs
        self.travelled_m: list[float] = []  # odometry path length up to each frame
        self.loops = None  # loops.LoopDetector with cfg.loops.enabled
        self.scans: dict[int, Scan] = {}  # with loops: the window's scans (a second description)
        self.online: Any = None  # with loops: backend.online.OnlineKeyframeGraph (iSAM2)
        if cfg.loops.enabled:
            from caelo_graph.backend.online import OnlineKeyframeGraph
            from caelo_graph.loops.detector import LoopDetector

            self.loops = LoopDetector(cfg.loops, cfg.matching, cfg.registration, self.describer,
                                      cfg.loops.sensor_height_m)
            self.online = OnlineKeyframeGraph(cfg.backend)

    @property
    def flags(self) -> dict[int, list[str]]:
        return self.marks.flags

    @property
    def failed(self) -> list[int]:
        return self.marks.failed

    @property
    def timer(self) -> _Timer:
        return self.marks.timer

    # -- per frame -------------------------------------------------------------------------------
    def front_end(self, scan: Scan) -> FrontEnd:
        """Steps 1-2 (and the ground points for ICP) of one scan; depends on nothing but the scan.

        Every stage drops the points that are not finite or lie beyond
        :data:`~caelo_graph.frontend.projection.MAX_RANGE_M` (1 km). The front end flags a scan with points
        beyond that range (inf included) ``"out_of_range"``, and a scan with points but none
        usable (all far, NaN or at the origin) ``"empty"``: it yields what an empty scan does
        (no keypoints, no EIPs, no ground).

        Thread-safe: :meth:`register_frames` runs it for several frames at once.
        """
        from caelo_graph.frontend.projection import in_range
        from caelo_graph.frontend.voxels import extract_ground

        flags: list[str] = []
        if len(scan.points):
            sane = in_range(scan.points, self.cfg.projection.max_range_m)
            if not sane.all():
                far = int(np.count_nonzero(~sane & ~np.isnan(scan.points).any(axis=1)))
                if far:
                    flags.append("out_of_range")
                    log.warning("scan %d: %d points beyond the LiDAR range dropped", scan.index, far)
            if not np.any(sane & scan.points.any(axis=1)):  # only far, NaN and origin points
                flags.append("empty")
        t0 = time.perf_counter()
        kps, eips, stage = self.detector.detect_timed(scan)  # eq. 1-5, section 4.3
        t1 = time.perf_counter()
        desc = self.describer.describe(scan, kps)  # section 3.3
        t2 = time.perf_counter()
        rc = self.cfg.registration
        first, self._grounds = self._grounds == 0, self._grounds + 1  # (counted; races harmlessly)
        ground = extract_ground(scan.points, rc.ground_voxel_m, rc.ground_z_max_m, kernels=self.path.kernels(first)) if rc.use_ground_planes and len(scan.points) else None
        t3 = time.perf_counter()
        times = {**vars(stage), "detect": (t1 - t0) * 1e3, "describe": (t2 - t1) * 1e3, "ground": (t3 - t2) * 1e3}
        with np.errstate(over="ignore", invalid="ignore"):  # absurd points: an inf or NaN digest
            digest = scan_digest(scan.points)
        return FrontEnd(kps, desc, eips.xyz, ground, digest, times, tuple(flags), eips.point_index)

    def register_frame(self, frame: Scan | np.ndarray, timestamps: np.ndarray | None = None) -> np.ndarray:
        """Process the next scan; returns its frame-to-frame pose ``T_w_j`` (4, 4).

        frame: a :class:`Scan`, or as KISS-ICP's ``register_frame`` takes it an (N, 3) ``x, y, z``
            or (N, 4) ``x, y, z, intensity`` array, metres, LiDAR frame (:func:`scan_from_points`).
        timestamps: (N,) per-point times (s from the scan start), as KISS-ICP takes them to deskew
            a scan: they replace ``Scan.time``.
        """
        if not isinstance(frame, Scan):
            frame = scan_from_points(frame, len(self.poses))
        if timestamps is not None and np.shape(timestamps) != (len(frame.points),):
            raise GeometryError(f"register_frame: timestamps must be ({len(frame.points)},), one per "
                                f"point, got shape {np.shape(timestamps)}")
        if timestamps is not None:
            frame = dataclasses.replace(frame, time=np.asarray(timestamps, dtype=np.float32))
        frame = self.deskewer.first_pass(len(self.poses), frame, self.last_motion)
        return self.register_front_end(frame, self.front_end(frame))

    def register_frames(self, scans: Iterable[Scan], workers: int | None = None) -> Iterator[np.ndarray]:
        """:meth:`register_frame` over ``scans`` in order, yielding each frame's pose.

        With ``workers`` > 1 (default ``cfg.model.frame_workers``, 0: :func:`frame_workers`), the
        front ends of the next ``workers`` scans run at once (:func:`parallel_front_ends`), each
        torch op on ``cfg.model.threads`` threads (0: CPU count / workers), while this thread loads
        scans and does the sequential part (matching, keyframes, ICP). The poses are those of the
        serial loop run with the same torch thread count. Stage times then overlap: their sum
        exceeds the wall time.

        While it runs, numpy's BLAS is limited to one thread (``threadpoolctl``): its matrices here
        are small (RANSAC, ICP, matching), and idle OpenBLAS threads busy-wait after every call,
        taking the cores from the front-end workers. The limit is lifted when the generator ends.
        """
        from threadpoolctl import threadpool_limits

        n_workers = frame_workers(self.cfg) if workers is None else int(workers)
        self.deskewer.adopt(scans)  # a sequence says whether its scans are deskewed already
        if self.deskewer.enabled:  # whether the scans carry a time to deskew by: the first says
            first, scans = peek(scans)
            self.deskewer.adopt_first(first)
        self.gate.adopt(scans)  # and whether its stamps are real
        if self.deskewer.enabled:  # scan j is deskewed with the motion up to j - 1: in order
            n_workers = min(n_workers, 1)
            scans = (self.deskewer.first_pass(len(self.poses), s, self.last_motion) for s in scans)
        if self.t_start is None:
            self.t_start = time.perf_counter()
        with threadpool_limits(limits=1, user_api="blas"):
            for scan, fe in parallel_front_ends(self.front_end, scans, n_workers, torch_threads(self.cfg, n_workers)):
                yield self.register_front_end(scan, fe)

    def register_front_end(self, scan: Scan, fe: FrontEnd) -> np.ndarray:
        """Steps 3-4 for the next frame j, given its :meth:`front_end`; returns ``T_w_j`` (4, 4).

        A frame that raises half way is undone (:meth:`_drop_frame`) before the error goes on, so
        that :meth:`finish` then covers frames 0..j-1."""
        j = len(self.poses)
        try:
            return self._step(j, scan, fe)
        except BaseException:
            self._drop_frame(j)
            raise

    def _step(self, j: int, scan: Scan, fe: FrontEnd) -> np.ndarray:
        """Figure 1 after the front end, for frame j:

        3. match to frame j-1 and fit ``T_{j-1,j}`` by RANSAC (section 4.2), a constant-velocity
           prediction where it fails or is implausible;
        4. chain the pose, push the edge into the keyframe selector (eq. 6) and close every
           keyframe it decides (EIP ICP, eq. 7; loop search).
        """
        if self.t_start is None:
            self.t_start = time.perf_counter()
        self.marks.front_end(j, scan, fe)
        self.window[j] = fe
        if self.loops is not None:
            self.scans[j] = scan
        if self.prev is None:
            self.poses.append(np.eye(4))
            self.travelled_m.append(0.0)
        else:
            edge = self._match_previous(j, scan, fe)  # step 3
            self.edges.append(edge)
            self.poses.append(se3.orthonormalise(self.poses[-1] @ edge.T_i_j))
            self.travelled_m.append(self.travelled_m[-1] + float(np.linalg.norm(edge.T_i_j[:3, 3])))
            self.selector.push(edge)  # step 4
            # One edge can decide two keyframes (a transfer that dies at a failed edge): diff the list.
            for k in self.selector.keyframes:
                if k > self.keyframes[-1]:
                    self._close_keyframe(k)
        self.prev = fe
        self._prev_stamp = float(scan.stamp)
        return self.poses[-1]

    def _match_previous(self, j: int, scan: Scan, fe: FrontEnd) -> Edge:
        """Step 3: the edge (j-1, j) by descriptor matching + RANSAC, or a marked prediction."""
        from caelo_graph.frontend.matching import match_frames

        assert self.prev is not None
        if fe.points_digest == self.prev.points_digest and len(scan.points):
            self.marks.mark(j, "duplicate")
        t = time.perf_counter()
        edge = match_frames(
            j - 1, j, self.prev.keypoints, self.prev.descriptors, fe.keypoints, fe.descriptors,
            self.cfg.matching, self.rng,
        )
        self.timer.add("match_ransac", t)
        dt_s = float(scan.stamp) - self._prev_stamp
        if edge.success and self.gate.refuses(self.last_motion, edge.T_i_j, j, dt_s):
            self.marks.failed.append(j)
            self.marks.mark(j, "implausible_step")
            return Edge(j - 1, j, self.last_motion.copy(), np.zeros((6, 6)), kind="prediction", success=False)
        if edge.success:
            if self.deskewer.enabled:  # refit with the motion it measured; edge j-2, pose j-1 too
                edge = self.deskewer.refine_edges(j, self.window, self.edges, self.poses, edge, self.cfg.matching)
            self.gate.accept()
            self.last_motion = edge.T_i_j
            return edge
        self.marks.failed.append(j)
        self.marks.mark(j, "ransac_failed")
        log.warning("frame %d: RANSAC failed, constant-velocity prediction", j)
        return Edge(j - 1, j, self.last_motion.copy(), np.zeros((6, 6)), kind="prediction", success=False)

    def _close_keyframe(self, k: int) -> None:
        """Keyframe k is decided: refine (k_prev, k) by EIP ICP (eq. 7), then forget what k ends."""
        k0 = self.keyframes[-1]
        if k <= k0:
            return
        self.keyframes.append(k)
        if self.cfg.registration.enabled and k0 in self.window and k in self.window:
            self._refine_keyframe_edge(k0, k)
        if self.loops is not None:
            if len(self.keyframes) == 2 and k0 in self.window and k0 in self.scans:
                self._search_loops(k0)  # the first keyframe joins the database too
            if k in self.window and k in self.scans:
                self._search_loops(k)
        self._forget_before(k)

    def _search_loops(self, k: int) -> None:
        """Query the keyframe database with keyframe k, verify, store k (caelo_graph.loops.detector),
        then add k and its accepted loops to the online keyframe graph.

        The frames of the window (those since the keyframe before k, with their odometry poses in
        k's frame) go with it: verified loops are re-anchored on the nearest pair of scans and k's
        entry keeps satellites of the frames before it (loops, step 5); k's odometry pose places
        its entry among its neighbours' and carries a revisit on to the next keyframe (step 6)."""
        from caelo_graph.loops.detector import WindowFrame

        assert self.loops is not None
        t = time.perf_counter()
        fe = self.window[k]
        found = []
        if len(fe.keypoints):
            inv_k = se3.inverse(self.poses[k])
            window = [WindowFrame(f, float(self.scans[f].stamp), inv_k @ self.poses[f], self.window[f].eips)
                      for f in sorted(self.window) if f < len(self.poses) and f != k and f in self.scans]
            found = self.loops.add_keyframe(k, self.scans[k], fe.keypoints, fe.descriptors, fe.eips,
                                            self.poses[k][:3, 3], self.travelled_m[k], window=window,
                                            pose=self.poses[k])
        accepted = [c.edge for c in found if c.accepted and c.edge is not None]
        self.online.add_keyframe(k, self.poses, self.edges, self.keyframe_edges.get(k), accepted)
        self.timer.add("loops", t)

    def online_pose(self, k: int) -> np.ndarray:
        """(4, 4) T_w_k of keyframe k in the online keyframe graph (with loops; ``--loops`` only)."""
        if self.online is None:
            raise ValueError("no online graph: loop closure is off")
        return self.online.estimate(k)

    def _refine_keyframe_edge(self, k0: int, k: int) -> None:
        """EIP ICP with the decaying threshold of eq. 7 from the frame-to-frame estimate.

        A refinement that raises is rejected as one that does not converge: the keyframe keeps the
        composed RANSAC edges, and k is flagged ``"refinement_failed"`` (the error is logged)."""
        from caelo_graph.frontend.icp import refine_keyframe_edge

        t = time.perf_counter()
        a, b = self.window[k0], self.window[k]
        for f, fe in ((k0, a), (k, b))[k0 == 0:] if self.deskewer.enabled else ():  # refined motions
            self.deskewer.redo_front_end(f, fe, self.poses)
        rc = self.cfg.registration
        try:
            edge = refine_keyframe_edge(
                b.eips, a.eips, se3.relative(self.poses[k0], self.poses[k]), rc, b.ground, a.ground,
                i=k0, j=k, kernels=self.path.kernels(),
            )
        except Exception as err:  # noqa: BLE001 - any failure of this optional step: keep the chain
            log.warning("keyframe edge (%d, %d): refinement failed (%s); the RANSAC edges kept",
                        k0, k, _one_line(err))
            self.marks.mark(k, "refinement_failed")
            edge = None
        if edge is None:
            self.rejected.append((k0, k))
        else:
            self.keyframe_edges[k] = edge
            if k - k0 == 1 and k == len(self.poses) - 1:
                # A one-step keyframe edge (every refused or failed step is a keyframe): its ICP
                # motion is the best prediction for the next step (frontend.motion_gate).
                self.last_motion = edge.T_i_j
        self.timer.add("keyframe_icp", t)

    def _forget_before(self, k: int) -> None:
        """Drop the front ends before keyframe k and the inlier pairs (~10 KB a frame) of the edges
        the selector has consumed: memory then grows only by poses and edge transforms."""
        for f in [f for f in self.window if f < k]:
            del self.window[f]
        for f in [f for f in self.scans if f < k]:
            del self.scans[f]
        self.deskewer.forget_before(k)
        for m in range(self._edges_stripped, min(k, len(self.edges))):
            e = self.edges[m]
            if len(e.inlier_pairs):
                self.edges[m] = dataclasses.replace(e, inlier_pairs=_NO_PAIRS)
        self._edges_stripped = max(self._edges_stripped, min(k, len(self.edges)))

    def _drop_frame(self, j: int) -> None:
        """Undo a frame j that failed half way: its pose, edge, marks, window entry, keyframe and
        refined edge go; the frames before it stay as they were registered. The keyframe selector
        and the loop database may have seen frame j; :meth:`finish` needs neither."""
        del self.poses[j:], self.travelled_m[j:], self.edges[max(j - 1, 0):]
        self.marks.drop_from(j)
        self.window.pop(j, None)
        self.scans.pop(j, None)
        self.keyframes = [k for k in self.keyframes if k < j] or [0]
        self.keyframe_edges = {k: e for k, e in self.keyframe_edges.items() if k < j}
        self.rejected = [(a, b) for a, b in self.rejected if b < j]
        self._edges_stripped = min(self._edges_stripped, len(self.edges))

    # -- end of run ------------------------------------------------------------------------------
    def finish(self, backend: str | None = None, interrupted: bool = False, error: str | None = None) -> RunResult:
        """Close the last keyframe and run the back end over what was registered.

        ``interrupted`` / ``error``: what ended the run early (recorded in the result)."""
        n = len(self.poses)
        if n == 0:
            raise ValueError("no frames were registered")
        if self.keyframes[-1] != n - 1 and n > 1:
            self._close_keyframe(n - 1)  # the last frame is always a keyframe (eq. 6's selector)
        poses_f2f = np.stack(self.poses)
        kind = backend or self.cfg.backend.kind
        t = time.perf_counter()
        closures = list(self.loops.closures) if self.loops is not None else []
        loop_edges = [c.edge for c in closures if c.accepted and c.edge is not None and c.edge.j < n]
        poses = apply_backend(kind, poses_f2f, self.keyframes, self.edges, self.keyframe_edges, self.cfg,
                              loop_edges=loop_edges)
        self.timer.add("backend", t)
        total = time.perf_counter() - (self.t_start or time.perf_counter())
        return RunResult(
            poses=poses,
            poses_f2f=poses_f2f,
            keyframes=list(self.keyframes),
            edges=list(self.edges),
            keyframe_edges=[self.keyframe_edges[k] for k in sorted(self.keyframe_edges)],
            failed_frames=list(self.failed),
            flags=dict(self.flags),
            timings_ms={k: v / n for k, v in self.timer.total.items()},
            frames_per_second=n / total if total > 0 else float("nan"),
            interrupted=interrupted or error is not None,
            backend=kind,
            rejected_refinements=list(self.rejected),
            descriptor_dtype=str(getattr(self.describer, "dtype", self.cfg.description.dtype)),
            loops=[c for c in closures if c.query < n],
            loop_stats=None if self.loops is None else self.loops.summary(n),
            error=error,
            deskew=self.deskewer.summary(),
            motion_gate=self.gate.summary(),
        )


def run(
    scans: Iterable[Scan],
    cfg: PipelineConfig,
    on_frame: Callable[[int, dict[str, Any]], None] | None = None,
    backend: str | None = None,
    odometry: Odometry | None = None,
) -> RunResult:
    """Run the odometry over ``scans``. Ctrl-C stops cleanly: the result covers the frames so far.

    An unexpected error in frame k (reading, front end, matching, loop search) ends the run the
    same way: the result covers frames 0..k-1, with ``interrupted`` set and ``error`` naming it in
    one line (the traceback is logged at debug level). An error before the first frame is raised.

    ``on_frame(j, info)`` after each frame j: ``info`` holds the keyframe and failure counts and
    the :class:`Odometry` itself (read-only use: a viewer, a progress bar)."""
    odo = odometry or Odometry(cfg)
    interrupted = False
    error: str | None = None
    try:
        for _ in odo.register_frames(scans):
            if on_frame is not None:
                on_frame(len(odo.poses) - 1, {"keyframes": len(odo.keyframes), "failed": len(odo.failed),
                                              "odometry": odo})
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted after %d frames", len(odo.poses))
    except Exception as err:
        if not odo.poses:
            raise
        error = f"frame {len(odo.poses)}: {_one_line(err)}"
        log.debug("the error that ended the run", exc_info=True)
        log.error("%s; the run ends with the %d frames before it", error, len(odo.poses))
    return odo.finish(backend, interrupted=interrupted, error=error)
