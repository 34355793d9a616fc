"""Geometric verification of a loop candidate: the odometry's own matching + RANSAC, then EIP ICP.

For one candidate (the detector's steps 3-4): descriptor matching + RANSAC
(:func:`caelo_graph.frontend.matching.match_frames`) on the candidate's stored keypoints at the
context's yaw hypothesis (the query described again at that yaw when it exceeds
``redescribe_above_deg``; a second hypothesis >= 90 deg away when RANSAC fails), then EIP ICP with
the decaying threshold of eq. 7 (:func:`caelo_graph.frontend.icp.icp_decaying`) on the voxelised
EIPs. The gates, in order (:meth:`Verifier.gates`): ICP moved the RANSAC estimate by at most the
registration's ``max_correction_deg`` / ``max_correction_m``; the overlap (the fraction of the
query's voxelised EIPs within ``overlap_gate_m`` of the candidate's after the fit) reaches
``min_overlap``; their RMS is at most ``max_rms_m``; the two sensors are at most
``max_distance_m`` apart. RANSAC itself must keep ``min_inliers`` inliers. The loop edge's
information comes from the final ICP correspondences plus a floor (:func:`loop_information`).

Frames: ``T_i_j`` is the query j in the match i's LiDAR frame; metres, radians.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from caelo_graph import se3
from caelo_graph.config import LoopConfig, MatchingConfig, RegistrationConfig
from caelo_graph.loops.context import other_shift, yaw_of_shift, yaw_pose
from caelo_graph.loops.database import KeyframeEntry
from caelo_graph.types import Descriptors, Edge, Keypoints, Scan

log = logging.getLogger(__name__)


def loop_information(information: np.ndarray, floor_rot_rad: float, floor_trans_m: float) -> np.ndarray:
    """(6, 6) information of a loop edge: the verification's covariance plus a floor,
    ``inv(inv(information) + diag(floor_rot^2 x 3, floor_trans^2 x 3))`` (GTSAM order).

    The ICP's information treats its thousands of EIP pairs as independent, so it claims
    sub-millimetre sigmas. The floor stands for what the verification cannot see (the two scans'
    different sampling of the scene, the voxelised database EIPs); the default, 1 mrad / 1 cm, is
    the loops' measured error (``docs/design/loops.md``). How far a loop reaches is the DCS
    kernel's business (``backend.loop_kernel_k``, :mod:`caelo_graph.backend.graph`).
    """
    cov = np.linalg.inv(information)
    cov = 0.5 * (cov + cov.T) + np.diag([floor_rot_rad**2] * 3 + [floor_trans_m**2] * 3)
    out = np.linalg.inv(cov)
    return 0.5 * (out + out.T)


@dataclass(frozen=True)
class LoopClosure:
    """One verified candidate: ``query`` (the later scan) against ``match`` (the earlier one).

    For a direct verification ``query`` is the searching keyframe and ``match`` a database keyframe;
    for a re-anchored one (the detector's step 5) they are the nearest pair of scans found from
    it: ``query`` a frame of the searching keyframe's window, ``match`` the database keyframe or
    one of its satellites. ``keyframe``: the keyframe whose search found it.
    edge: kind "loop", ``i = match``, ``j = query``, ``T_i_j`` the query in the match's frame.
    accepted: it passed every threshold; ``reason`` names the first that failed otherwise.
    inliers: RANSAC inliers; overlap, rms_m: the ICP's (see the module docstring).
    context_distance, yaw_deg: the retrieval's distance and yaw hypothesis.
    """

    query: int
    match: int
    edge: Edge | None
    accepted: bool
    reason: str
    inliers: int
    overlap: float
    rms_m: float
    context_distance: float
    yaw_deg: float
    redescribed: bool  # the query was described again at the yaw hypothesis
    keyframe: int = -1  # the searching keyframe (-1: the query itself)
    anchored: bool = False  # re-anchored on the nearest pair of scans (step 5)
    tracked: bool = False  # found by following the previous keyframe's revisit (step 6)


@dataclass
class LoopStats:
    """Running counts of a loop detector: keyframes queried, candidates verified, second
    descriptions, wall time in ``add_keyframe`` (s), database bytes, and the total ms per stage
    (context, search, describe, ransac, icp, anchor: step 5)."""

    queries: int = 0
    candidates: int = 0
    redescribed: int = 0
    time_s: float = 0.0
    database_bytes: int = 0
    times_ms: dict[str, float] = field(default_factory=lambda: {"context": 0.0, "search": 0.0,
                                                                "describe": 0.0, "ransac": 0.0,
                                                                "icp": 0.0, "anchor": 0.0})


#: One fit of the query's voxelised EIPs onto a database scan: (T, src_corr, tgt_corr, overlap, rms).
Fit = tuple[np.ndarray, np.ndarray, np.ndarray, float, float]


class Verifier:
    """Steps 3-4 for one candidate, and the ICP + gates that re-anchoring reuses.

    Args:
        cfg: the ``loops`` section; matching, registration: the odometry's sections (RANSAC, ICP
            schedule, correction bounds).
        describer: the odometry's :class:`caelo_graph.frontend.description.Describer` (for a second
            description at the yaw hypothesis); None rejects candidates beyond
            ``redescribe_above_deg``.
        stats: the detector's counters (second descriptions, ms per stage), updated in place.
    """

    def __init__(self, cfg: LoopConfig, matching: MatchingConfig, registration: RegistrationConfig,
                 describer: object | None, stats: LoopStats) -> None:
        self.cfg = cfg
        self.matching = matching
        self.registration = registration
        self.describer = describer
        self.stats = stats
        self.rng = np.random.default_rng([matching.seed, 0x100F])
        # The query's second descriptions by yaw, for the query being verified (candidates that
        # share a yaw hypothesis share it: the description is the cost of a verification).
        self._described: dict[bytes, tuple[Keypoints, Descriptors]] = {}
        self._described_for: int | None = None

    def verify(
        self, index: int, scan: Scan, keypoints: Keypoints, descriptors: Descriptors, voxel_eips: np.ndarray,
        query_context: np.ndarray, entry: KeyframeEntry, dist: float, shift: int,
    ) -> tuple[LoopClosure, np.ndarray | None]:
        """Keyframe ``index`` against ``entry`` at the context's best ``shift`` (and, when RANSAC
        fails there, the second hypothesis): the closure, and the verified pose of the query in
        the candidate's frame when every gate but the sensors' distance passed (else None): a
        pair of the same place seen a few metres apart, which step 5 re-anchors."""
        c = self.cfg
        shifts = [shift]
        inliers = 0
        if c.second_yaw:
            shifts.append(other_shift(query_context, entry.context, shift))
        for n_hyp, hyp in enumerate(shifts):
            yaw = yaw_of_shift(hyp, c.sectors)
            yaw_deg = float(np.degrees(yaw))
            redescribe = abs(yaw_deg) > c.redescribe_above_deg

            def closure(edge: Edge | None, ok: bool, reason: str, inliers: int = 0, overlap: float = 0.0,
                        rms: float = float("nan")) -> LoopClosure:
                return LoopClosure(index, entry.index, edge, ok, reason, inliers, overlap, rms, dist, yaw_deg,
                                   redescribe, keyframe=index)

            if redescribe and self.describer is None:
                # After a first hypothesis, its RANSAC failure stands.
                reason = "inliers" if n_hyp > 0 else "yaw beyond redescribe_above_deg and no describer"
                return closure(None, False, reason, inliers), None
            R = yaw_pose(yaw) if redescribe else np.eye(4)
            ransac = self._ransac(index, scan, keypoints, descriptors, entry, R if redescribe else None)
            inliers = len(ransac.inlier_pairs)
            if ransac.success and inliers >= c.min_inliers:
                break
            if n_hyp == len(shifts) - 1:
                return closure(None, False, "inliers", inliers), None
        T0 = ransac.T_i_j @ R  # the query's own axes: p_rotated = R p
        t = time.perf_counter()
        try:
            result = self.icp(voxel_eips, entry.eip_xyz(), T0)
        finally:
            self.stats.times_ms["icp"] += (time.perf_counter() - t) * 1e3
        if result is None:
            return closure(None, False, "icp", inliers), None
        T, src_corr, tgt_corr, overlap, rms = result
        reason = self.gates(T0, T, overlap, rms)
        if reason != "accepted":
            geometric = T if reason == "distance" else None
            return closure(None, False, reason, inliers, overlap, rms), geometric
        edge = self.edge(entry.index, index, T, src_corr, tgt_corr, overlap, inliers)
        log.info("loop %d -> %d: %d inliers, overlap %.2f, rms %.3f m, yaw %.0f deg",
                 index, entry.index, inliers, overlap, rms, yaw_deg)
        return closure(edge, True, "accepted", inliers, overlap, rms), T

    def _ransac(self, index: int, scan: Scan, keypoints: Keypoints, descriptors: Descriptors,
                entry: KeyframeEntry, R: np.ndarray | None) -> Edge:
        """Matching + RANSAC of the query's keypoints against the entry's (the frame-to-frame
        edge of :func:`~caelo_graph.frontend.matching.match_frames`), the query described again
        rotated by ``R`` (4, 4) first (None: as it is)."""
        from caelo_graph.frontend.matching import match_frames

        times = self.stats.times_ms
        kp_q, desc_q = keypoints, descriptors
        if R is not None:
            if self._described_for != index:
                self._described, self._described_for = {}, index
            key = R.tobytes()
            if key not in self._described:
                t = time.perf_counter()
                rot = R[:3, :3]
                rotated = dataclasses.replace(scan, points=scan.points @ rot.T)
                kp_r = Keypoints(keypoints.xyz @ rot.T, keypoints.pixel, keypoints.score)
                self._described[key] = (kp_r, self.describer.describe(rotated, kp_r))  # type: ignore[attr-defined]
                self.stats.redescribed += 1
                times["describe"] += (time.perf_counter() - t) * 1e3
            kp_q, desc_q = self._described[key]
        t = time.perf_counter()
        kp_db = Keypoints(entry.keypoint_xyz(), np.zeros((len(entry.keypoints), 2), np.int64),
                          np.zeros(len(entry.keypoints), np.float32))
        desc_db = Descriptors(entry.descriptors.astype(np.float32))
        ransac = match_frames(entry.index, index, kp_db, desc_db, kp_q, desc_q, self.matching, self.rng)
        times["ransac"] += (time.perf_counter() - t) * 1e3
        return ransac

    def gates(self, T0: np.ndarray, T: np.ndarray, overlap: float, rms: float) -> str:
        """The first acceptance gate that a fit ``T`` (from ``T0``) fails, or "accepted"."""
        c = self.cfg
        corr = se3.relative(T0, T)
        if (np.degrees(se3.rotation_angle(corr[:3, :3])) > self.registration.max_correction_deg
                or np.linalg.norm(corr[:3, 3]) > self.registration.max_correction_m):
            return "icp_correction"
        if overlap < c.min_overlap:
            return "overlap"
        if rms > c.max_rms_m:
            return "rms"
        if np.linalg.norm(T[:3, 3]) > c.max_distance_m:
            return "distance"
        return "accepted"

    def edge(self, i: int, j: int, T: np.ndarray, src_corr: np.ndarray, tgt_corr: np.ndarray, overlap: float,
             inliers: int) -> Edge:
        """The loop edge (i, j): the ICP's information from its final correspondences plus the
        floor (:func:`loop_information`)."""
        from caelo_graph.frontend.information import information_from_correspondences

        c = self.cfg
        info = loop_information(
            information_from_correspondences(
                src_corr, tgt_corr, T, self.registration.point_sigma_floor_m, f"loop ({i}, {j})"
            ),
            c.sigma_floor_rot_rad, c.sigma_floor_trans_m,
        )
        return Edge(i, j, T, info, inlier_ratio=overlap, iterations=inliers, kind="loop")

    def icp(self, src: np.ndarray, tgt: np.ndarray, T0: np.ndarray) -> Fit | None:
        """EIP ICP (eq. 7) of the query's voxelised EIPs onto the candidate's from ``T0``, then the
        overlap and RMS at ``overlap_gate_m``; None when either cloud or the overlap has fewer
        than the registration's ``min_correspondences`` points, or ICP did not run."""
        from scipy.spatial import cKDTree

        from caelo_graph.frontend.icp import icp_decaying

        rc = self.registration
        if len(src) < rc.min_correspondences or len(tgt) < rc.min_correspondences:
            return None
        # Voxelised clouds are ~one voxel apart: the eq. 7 schedule stops at the voxel size.
        cfg = dataclasses.replace(rc, min_threshold_m=max(rc.min_threshold_m, self.cfg.overlap_gate_m))
        res = icp_decaying(src, tgt, T0, cfg)
        if res.iterations == 0:
            return None
        moved = src @ res.T[:3, :3].T + res.T[:3, 3]
        d, nn = cKDTree(tgt).query(moved, distance_upper_bound=self.cfg.overlap_gate_m)
        near = np.isfinite(d)
        if near.sum() < rc.min_correspondences:
            return None
        rms = float(np.sqrt(np.mean(d[near] ** 2)))
        return res.T, src[near], tgt[nn[near]], float(near.mean()), rms
