"""Loop closure over keyframes: place recognition from the front end's output, geometric
verification with the odometry's own matching + RANSAC and EIP ICP, re-anchoring on the nearest
scans. The loop edges join the GTSAM graph (:mod:`caelo_graph.backend.graph`).

Per keyframe k (:meth:`LoopDetector.add_keyframe`):

1. **Place signature**: a polar context of k's EIPs and its ring key (:mod:`.context`).
2. **Candidates**: keyframes at least ``skip_recent_s`` older than k whose odometry position lies
   within ``prior_radius_m + prior_drift * (distance travelled since them)`` of k's; of those the
   ``retrieval_candidates`` nearest ring keys, then the ``verify_candidates`` best context
   distances below ``max_context_distance``.
3. **Yaw hypothesis**: the context's best column shift; beyond ``redescribe_above_deg`` k is
   described again at that yaw; when RANSAC fails, the best shift >= 90 deg away (``second_yaw``).
4. **Verification**: matching + RANSAC, EIP ICP and the gates (:mod:`.verification`).
5. **Re-anchoring** (``reanchor``, ``satellites``, ``reanchor_neighbours``): a verified pair's
   pose, composed with the odometry on both sides, places every scan of k's window and of the
   database entries around the verified one; each database scan is fitted by the same ICP and
   gates to its nearest window frame, so loops join the nearest scans of the two passes.
6. **Following a revisit** (``track``): the pose verified at the previous keyframe, carried on by
   the odometry, is re-anchored at k as in step 5 while its loops verify.

The database (:mod:`.database`) keeps <= ``database_budget_bytes`` a keyframe. The reasons for
each step and the measured figures: ``docs/design/loops.md``.

Frames: positions and poses world frame (``T_w_k``, the odometry's), scans and EIPs LiDAR frame;
``T_a_b`` is b's pose in a's frame; metres, seconds.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence

import numpy as np

from caelo_graph import se3
from caelo_graph.config import LoopConfig, MatchingConfig, RegistrationConfig
from caelo_graph.loops.context import best_by_context, polar_context, ring_key
from caelo_graph.loops.database import (
    KeyframeEntry,
    Satellite,
    WindowFrame,
    make_entry,
    to_units,
    voxelised,
    within_budget,
)
from caelo_graph.loops.verification import LoopClosure, LoopStats, Verifier
from caelo_graph.types import Descriptors, Edge, Keypoints, Scan

log = logging.getLogger(__name__)

#: The previous search's verified revisits (step 6): (database entry, T_m_q, T_w_q).
Track = tuple[KeyframeEntry, np.ndarray, np.ndarray]


class LoopDetector:
    """Place recognition + verification over keyframes; see the module docstring.

    Feed keyframes in order with :meth:`add_keyframe`: it queries the database, verifies the
    candidates, then stores the keyframe. :attr:`closures` lists every verified candidate, accepted
    or not; :attr:`accepted` the loop edges.

    Args:
        cfg: the ``loops`` section.
        matching, registration: the odometry's sections (RANSAC, ICP schedule, correction bounds).
        describer: the odometry's :class:`caelo_graph.frontend.description.Describer` (for a second
            description at the yaw hypothesis); None disables it (candidates beyond
            ``redescribe_above_deg`` are then rejected).
        sensor_height_m: the sensor's height above the road (the context's zero).
    """

    def __init__(
        self,
        cfg: LoopConfig,
        matching: MatchingConfig,
        registration: RegistrationConfig,
        describer: object | None = None,
        sensor_height_m: float = 1.73,
    ) -> None:
        self.cfg = cfg
        self.matching = matching
        self.registration = registration
        self.describer = describer
        self.sensor_height_m = float(sensor_height_m)
        self.database: list[KeyframeEntry] = []
        self.closures: list[LoopClosure] = []
        self.stats = LoopStats()
        self.verifier = Verifier(cfg, matching, registration, describer, self.stats)
        self._pairs: set[tuple[int, int]] = set()  # (match, query) pairs re-anchored so far
        self._slot: dict[int, int] = {}  # keyframe index -> its position in the database
        self._tracks: list[Track] = []  # the previous search's verified revisits (step 6)

    def summary(self, frames: int) -> dict[str, object]:
        """Counts and costs for metrics.json: accepted / rejected closures (by reason), queries,
        candidates, second descriptions, ms per frame amortised over ``frames``, database size."""
        rejected: dict[str, int] = {}
        for c in self.closures:
            if not c.accepted:
                rejected[c.reason] = rejected.get(c.reason, 0) + 1
        s = self.stats
        return {
            "accepted": sum(c.accepted for c in self.closures),
            "rejected": sum(rejected.values()),
            "rejected_by": rejected,
            "queries": s.queries,
            "candidates": s.candidates,
            "redescribed": s.redescribed,
            "ms_per_frame": 1e3 * s.time_s / max(frames, 1),
            "stage_ms_total": {k: round(v, 3) for k, v in s.times_ms.items()},
            "database_keyframes": len(self.database),
            "database_bytes": s.database_bytes,
            "bytes_per_keyframe": s.database_bytes / max(len(self.database), 1),
        }

    @property
    def accepted(self) -> list[Edge]:
        return [c.edge for c in self.closures if c.accepted and c.edge is not None]

    def context_of(self, scan: Scan, eips: np.ndarray) -> np.ndarray:
        c = self.cfg
        source = eips if c.context_source == "eips" else scan.points
        return polar_context(source, c.rings, c.sectors, c.max_range_m, self.sensor_height_m)

    def add_keyframe(
        self,
        index: int,
        scan: Scan,
        keypoints: Keypoints,
        descriptors: Descriptors,
        eips: np.ndarray,
        position: np.ndarray,
        travelled_m: float,
        window: Sequence[WindowFrame] = (),
        pose: np.ndarray | None = None,
    ) -> list[LoopClosure]:
        """Query with keyframe ``index``, verify its candidates, then store it.

        ``position`` (3,) and ``travelled_m`` come from the odometry (world frame, metres); the
        scan is needed only for a second description at the yaw hypothesis. ``window``: the frames
        since the keyframe before this one (this one included or not), with their odometry poses
        in this keyframe's frame; with it, verified loops are re-anchored on the nearest pair of
        scans and the keyframe's entry keeps ``loops.satellites`` of them (step 5); without it,
        neither. ``pose``: the keyframe's (4, 4) odometry pose T_w_k (its translation is
        ``position``); kept in the entry so that a later re-anchoring reaches the scans of the
        entries next to the verified one (``loops.reanchor_neighbours``). Returns the closures
        verified for this keyframe (accepted or not).
        """
        t0 = time.perf_counter()
        times = self.stats.times_ms
        ctx = self.context_of(scan, eips)
        key = ring_key(ctx)
        t1 = time.perf_counter()
        times["context"] += (t1 - t0) * 1e3
        candidates = self._candidates(scan.stamp, np.asarray(position, dtype=np.float64), travelled_m, ctx, key)
        times["search"] += (time.perf_counter() - t1) * 1e3
        self.stats.queries += 1
        self.stats.candidates += len(candidates)
        voxel_eips = voxelised(eips, self.cfg.database_voxel_m)
        frames = [f for f in window if f.index != index]
        frames.append(WindowFrame(index, float(scan.stamp), np.eye(4), np.zeros((0, 3))))
        vox: dict[int, np.ndarray] = {index: voxel_eips}  # voxelised EIPs of the window frames
        used: set[int] = set()  # database scans that gave a loop in this search
        T_w_q = None if pose is None else np.asarray(pose, dtype=np.float64)
        found, tracks = self._search(index, scan, keypoints, descriptors, voxel_eips, ctx, candidates,
                                     bool(window), frames, vox, used, T_w_q)
        if self.cfg.track and window and self.cfg.reanchor and T_w_q is not None:
            t = time.perf_counter()
            found += self._follow(index, T_w_q, frames, vox, used, tracks)
            times["anchor"] += (time.perf_counter() - t) * 1e3
        self._tracks = tracks[: max(self.cfg.verify_candidates, 1)]
        self.closures.extend(found)
        satellites = self._satellites(index, frames, vox) if window else ()
        self._store(index, scan.stamp, position, travelled_m, ctx, key, keypoints, descriptors, voxel_eips,
                    satellites, pose)
        self.stats.time_s += time.perf_counter() - t0
        return found

    def _search(
        self, index: int, scan: Scan, keypoints: Keypoints, descriptors: Descriptors, voxel_eips: np.ndarray,
        ctx: np.ndarray, candidates: list[tuple[KeyframeEntry, float, int]], has_window: bool,
        frames: list[WindowFrame], vox: dict[int, np.ndarray], used: set[int], T_w_q: np.ndarray | None,
    ) -> tuple[list[LoopClosure], list[Track]]:
        """Steps 3-5 for every candidate: verify it, re-anchor a verified pair on the nearest
        scans. Returns the closures and the verified revisits (for step 6)."""
        found: list[LoopClosure] = []
        tracks: list[Track] = []
        for entry, dist, shift in candidates:
            direct, T_m_q = self.verifier.verify(index, scan, keypoints, descriptors, voxel_eips, ctx, entry,
                                                 dist, shift)
            if direct.accepted and (entry.index in used or (entry.index, index) in self._pairs):
                # An earlier candidate's re-anchoring already joined this database scan.
                direct = dataclasses.replace(direct, accepted=False, edge=None, reason="re-anchored")
            anchored: list[LoopClosure] = []
            if T_m_q is not None and has_window and self.cfg.reanchor:
                t = time.perf_counter()
                direct, anchored, _ = self._anchor(index, entry, T_m_q, direct, frames, vox, used)
                self.stats.times_ms["anchor"] += (time.perf_counter() - t) * 1e3
            if direct.accepted:
                self._pairs.add((entry.index, index))
                used.add(entry.index)
            if T_m_q is not None and T_w_q is not None:
                tracks.append((entry, T_m_q, T_w_q))
            found.append(direct)
            found.extend(anchored)
        return found, tracks

    def _follow(self, index: int, T_w_q: np.ndarray, frames: list[WindowFrame], vox: dict[int, np.ndarray],
                used: set[int], tracks: list[Track]) -> list[LoopClosure]:
        """Step 6: the previous search's verified revisits, carried to keyframe ``index`` (pose
        ``T_w_q``) by the odometry and re-anchored; a revisit that verifies here is appended to
        ``tracks``. Returns the closures found so, marked ``tracked``."""
        found: list[LoopClosure] = []
        seen = {e.index for e, _, _ in tracks}
        for entry, T_m_p, T_w_p in self._tracks:
            if entry.index in seen:
                continue  # this search verified the same entry itself
            # The previous keyframe's verified pose, carried to this one by the odometry.
            T_m_q = T_m_p @ se3.relative(T_w_p, T_w_q)
            placeholder = LoopClosure(index, entry.index, None, False, "tracked", 0, 0.0, float("nan"),
                                      float("nan"), 0.0, False, keyframe=index, tracked=True)
            _, anchored, track = self._anchor(index, entry, T_m_q, placeholder, frames, vox, used)
            found.extend(dataclasses.replace(c, tracked=True) for c in anchored)
            if track is not None and track[0].index not in seen:
                seen.add(track[0].index)
                tracks.append((*track, T_w_q))
        return found

    # -- retrieval ---------------------------------------------------------------------------
    def _candidates(
        self, stamp: float, position: np.ndarray, travelled_m: float, ctx: np.ndarray, key: np.ndarray
    ) -> list[tuple[KeyframeEntry, float, int]]:
        c = self.cfg
        eligible = [
            e for e in self.database
            if e.stamp <= stamp - c.skip_recent_s
            and np.linalg.norm(e.position - position) <= c.prior_radius_m + c.prior_drift * (travelled_m - e.travelled_m)
        ]
        if not eligible:
            return []
        keys = np.stack([e.key for e in eligible])
        order = np.argsort(np.linalg.norm(keys - key, axis=1), kind="stable")[: c.retrieval_candidates]
        best = best_by_context(ctx, [e.context for e in eligible], order, c.max_context_distance,
                               c.verify_candidates)
        return [(eligible[n], dist, shift) for n, dist, shift in best]

    # -- re-anchoring (steps 5-6) -------------------------------------------------------------
    def _anchor(
        self,
        keyframe: int,
        entry: KeyframeEntry,
        T_m_q: np.ndarray,
        direct: LoopClosure,
        frames: list[WindowFrame],
        vox: dict[int, np.ndarray],
        used: set[int] | None = None,
    ) -> tuple[LoopClosure, list[LoopClosure], tuple[KeyframeEntry, np.ndarray] | None]:
        """Step 5: re-anchor a verified pair on the nearest scans.

        For each database scan ``a`` of the entry (the keyframe m, then its satellites, poses
        ``T_m_a``), the window frame f nearest to it is the one minimising ``|t(T_a_f)|`` with
        ``T_a_f = T_m_a^-1 T_m_q T_q_f`` (the verified pose composed with the odometry on both
        sides). That pair is fitted by the same EIP ICP from ``T_a_f`` and passes the same gates
        (ICP correction from ``T_a_f`` within the registration's bounds, overlap, RMS, distance).
        Each database scan gives at most one loop per search: when its nearest window frame is
        not the keyframe, the direct loop (m, q) gives way to (m, f) (reason "re-anchored"), as
        both would count the same database scan's sampling twice. Returns the direct closure (as
        it stands now), the re-anchored ones, and the revisit re-centred on the accepted loop
        nearest the keyframe (its query frame latest), for step 6: ``(entry n, T_n_q)``, the entry
        holding the loop's database scan ``a`` and ``T_n_q = T_n_a T_a_f T_f_q`` (None when no
        loop was accepted).
        """
        c = self.cfg
        used = set() if used is None else used
        out: list[LoopClosure] = []
        track: tuple[int, KeyframeEntry, np.ndarray] | None = None
        for a_index, a_stamp, T_m_a, eips_of, owner, T_n_a in self._anchors(entry):
            if a_index in used:
                continue
            # A loop joins scans at least skip_recent_s apart, as the candidates (step 2).
            later = [f for f in frames if f.stamp >= a_stamp + c.skip_recent_s and f.index > a_index]
            if not later:
                continue
            T_a_q = se3.relative(T_m_a, T_m_q)
            guesses = [T_a_q @ f.T_k_f for f in later]
            n = int(np.argmin([np.linalg.norm(T[:3, 3]) for T in guesses]))
            f, T0 = later[n], guesses[n]
            if f.index == keyframe and a_index == entry.index:
                continue  # the direct pair itself
            if np.linalg.norm(T0[:3, 3]) > c.max_distance_m or (a_index, f.index) in self._pairs:
                continue
            self._pairs.add((a_index, f.index))
            if f.index not in vox:
                vox[f.index] = voxelised(f.eips, self.cfg.database_voxel_m)
            result = self.verifier.icp(vox[f.index], eips_of(), T0)
            base = dict(context_distance=direct.context_distance, yaw_deg=direct.yaw_deg,
                        redescribed=direct.redescribed, keyframe=keyframe, anchored=True)
            if result is None:
                out.append(LoopClosure(f.index, a_index, None, False, "anchored icp", direct.inliers, 0.0,
                                       float("nan"), **base))
                continue
            T, src_corr, tgt_corr, overlap, rms = result
            reason = self.verifier.gates(T0, T, overlap, rms)
            if reason != "accepted":
                out.append(LoopClosure(f.index, a_index, None, False, f"anchored {reason}", direct.inliers, overlap,
                                       rms, **base))
                continue
            edge = self.verifier.edge(a_index, f.index, T, src_corr, tgt_corr, overlap, direct.inliers)
            out.append(LoopClosure(f.index, a_index, edge, True, "accepted", direct.inliers, overlap, rms, **base))
            used.add(a_index)
            if track is None or f.index > track[0]:
                track = (f.index, owner, T_n_a @ T @ se3.inverse(f.T_k_f))
            log.info("loop %d -> %d re-anchored from %d -> %d: overlap %.2f, rms %.3f m",
                     f.index, a_index, keyframe, entry.index, overlap, rms)
            if a_index == entry.index and direct.accepted:
                direct = dataclasses.replace(direct, accepted=False, edge=None, reason="re-anchored")
        return direct, out, None if track is None else (track[1], track[2])

    def _anchors(self, entry: KeyframeEntry) -> list[tuple[int, float, np.ndarray, object, KeyframeEntry, np.ndarray]]:
        """The database scans a verified pair with ``entry`` re-anchors on (step 5): the entry's
        keyframe and satellites, then those of the ``reanchor_neighbours`` entries before and
        after it in the database (the first pass's neighbouring keyframes), placed in the entry's
        frame by the odometry between them (``T_m_n = T_w_m^-1 T_w_n``; 15-20 m of odometry,
        whose drift is centimetres). Each as ``(index, stamp, T_m_a, eips_of, n, T_n_a)``: ``n``
        the entry that holds the scan, ``T_n_a`` the scan's pose in n's frame."""
        out: list[tuple[int, float, np.ndarray, object, KeyframeEntry, np.ndarray]] = []
        slot = self._slot.get(entry.index)
        near = [entry]
        if slot is not None and entry.pose is not None:
            n = self.cfg.reanchor_neighbours
            near += [self.database[s] for s in range(max(slot - n, 0), min(slot + n + 1, len(self.database)))
                     if s != slot and self.database[s].pose is not None]
        for e in near:
            T_m_n = np.eye(4) if e is entry else se3.relative(entry.pose, e.pose)
            out.append((e.index, e.stamp, T_m_n, e.eip_xyz, e, np.eye(4)))
            out += [(sat.index, sat.stamp, T_m_n @ sat.T_k_s, sat.eip_xyz, e, sat.T_k_s) for sat in e.satellites]
        return out

    def _satellites(self, index: int, frames: list[WindowFrame], vox: dict[int, np.ndarray]
                    ) -> tuple[Satellite, ...]:
        """``loops.satellites`` frames spread evenly (by index) over the window frames before
        keyframe ``index``, as EIP-only entries (step 5)."""
        before = sorted((f for f in frames if f.index < index), key=lambda f: f.index)
        n = self.cfg.satellites
        if n <= 0 or len(before) < 2:
            return ()
        lo = before[0].index
        picks: list[WindowFrame] = []
        for m in range(1, n + 1):
            target = lo + m * (index - lo) / (n + 1)
            f = min(before[1:], key=lambda w: abs(w.index - target))
            if f not in picks:
                picks.append(f)
        out = []
        for f in picks:
            if f.index not in vox:
                vox[f.index] = voxelised(f.eips, self.cfg.database_voxel_m)
            if len(vox[f.index]) >= self.registration.min_correspondences:
                out.append(Satellite(f.index, f.stamp, np.array(f.T_k_f, dtype=np.float64),
                                     to_units(vox[f.index])))
        return tuple(out)

    # -- storage -----------------------------------------------------------------------------
    def _store(
        self, index: int, stamp: float, position: np.ndarray, travelled_m: float, ctx: np.ndarray,
        key: np.ndarray, keypoints: Keypoints, descriptors: Descriptors, voxel_eips: np.ndarray,
        satellites: tuple[Satellite, ...] = (),
        pose: np.ndarray | None = None,
    ) -> None:
        entry = make_entry(index, stamp, position, travelled_m, ctx, key, keypoints, descriptors, voxel_eips,
                           self.cfg.database_keypoints, satellites, pose)
        entry = within_budget(entry, self.cfg.database_budget_bytes, self.cfg.database_voxel_m,
                              self.registration.min_correspondences)
        self._slot[entry.index] = len(self.database)
        self.database.append(entry)
        self.stats.database_bytes += entry.nbytes
