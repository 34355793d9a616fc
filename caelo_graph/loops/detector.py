"""Loop closure over keyframes: place recognition from the front end's output, then geometric
verification with the odometry's own matching + RANSAC and EIP ICP (issue 12).

The CAE-LO paper stops at odometry; this module turns its features into loop edges for the GTSAM
graph (:mod:`caelo_graph.backend.graph`). Per keyframe k (:meth:`LoopDetector.add_keyframe`):

1. **Place signature.** A polar context of the keyframe's extended interest points (EIPs, section
   4.3), as Scan Context (Kim & Kim, IROS 2018) builds one from a whole scan: ``rings`` x
   ``sectors`` bins over the ground plane out to ``max_range_m``, each holding the highest EIP above
   the road (``z + sensor_height_m``, 0 where empty). EIPs are the ring pixels around the 2D CAE's
   interest points (eq. 3-5), so the context keeps the structure the front end found salient (poles,
   corners, facade edges) and drops most of the road. Its ring key (the mean of each ring) does not
   change with yaw.
2. **Candidates.** Keyframes at least ``skip_recent_s`` older than k (the recent ones are the
   odometry's own neighbours), whose odometry position lies within
   ``prior_radius_m + prior_drift * (distance travelled since them)`` of k's: a position prior whose
   uncertainty grows with the distance travelled, so it only narrows the search and never relies on
   the odometry being nearly drift-free. Among them, the ``retrieval_candidates`` nearest ring keys,
   then the Scan Context distance (the mean cosine distance of the sector columns, minimised over
   column shifts, :func:`align_contexts`) keeps the ``verify_candidates`` best below
   ``max_context_distance``.
3. **Yaw hypothesis.** The 3D CAE descriptors are computed in the sensor's axes, so they are not
   invariant to yaw (measured on KITTI 00 with one scan rotated: RANSAC keeps 35 % inliers at
   0 deg, 27 % at 20, 12 % at 45, and fails at 90). The best column shift gives the yaw of k in the
   candidate's axes (``sectors`` = 60: 6 deg steps). When it exceeds ``redescribe_above_deg``, k's
   scan and keypoints are rotated by that yaw and described again, so both descriptor sets share
   (nearly) the same axes; the relative pose found is then composed with the rotation. When
   RANSAC fails at that yaw, the best shift at least 90 deg from it is tried too (``second_yaw``,
   :func:`other_shift`): a straight street seen from the other lane the other way looks much the
   same (facades on both sides), so the context's best shift can be off by ~180 deg. On the
   900-frame reverse drive the context gave 0-24 deg for opposite-direction revisits whose
   RANSAC then failed (15-23 inliers). It costs one more description per such failure.
4. **Verification.** Descriptor matching + RANSAC (:func:`caelo_graph.frontend.matching.match_frames`) on
   the candidate's stored keypoints, then EIP ICP with the decaying threshold of eq. 7
   (:func:`caelo_graph.frontend.icp.icp_decaying`) on the voxelised EIPs. Accepted when RANSAC keeps
   ``min_inliers`` inliers, the ICP's overlap (the fraction of k's voxelised EIPs within
   ``overlap_gate_m`` of the candidate's after the fit) reaches ``min_overlap``, their RMS residual is
   at most ``max_rms_m``, ICP moved the RANSAC estimate by less than the registration's
   ``max_correction_deg`` / ``max_correction_m``, and the two sensors are at most
   ``max_distance_m`` apart (a loop is a revisit of the same place; a wrong fit between two
   places tends to give a large offset). The loop edge's information comes from the final
   ICP correspondences (:func:`caelo_graph.frontend.information.information_from_correspondences`), as for
   the keyframe edges, plus a floor (:func:`loop_information`).
5. **Re-anchoring on the nearest scans** (``reanchor``, ``satellites``). Keyframes are ~15-20 m
   apart, so a keyframe of the second pass lies anywhere up to half that from the nearest keyframe
   of the first: a same-place pair 6 m apart fails ``max_distance_m`` though it verifies well, and
   a loop between two keyframes constrains nothing between them. Yet the residual error after
   closing sits there: on the 900-frame loop drive the loops cut the keyframes' error from 0.136
   to 0.049 m, while the frames between keyframes, which follow the frame-to-frame RANSAC steps
   (whose errors are correlated from frame to frame: 30-70 mm in a row along the road), keep a
   0.072 m error about the keyframes either way, half the no-loop ATE (0.155 m) on its own. So a
   verified pair (m, q), including one that failed only the distance gate, gives a pose
   ``T_m_q``; composed with the odometry on both sides it predicts where every other scan of the
   query's window (the frames since the keyframe before q) and of m's database entry lies. Each
   database scan ``a`` (m and its satellites) is paired with the window frame f nearest to it
   (``min |t(T_a_f)|``, ``T_a_f = T_m_a^-1 T_m_q T_q_f``, frames at least ``skip_recent_s`` later),
   and that pair is fitted by the same EIP ICP from ``T_a_f`` and must pass the same gates. A
   database scan gives at most one loop per search, so the direct loop gives way when a nearer
   window frame verifies. The satellites are EIP-only entries (the voxelised EIPs and the odometry
   pose in the keyframe's frame, ~21 KB) of ``satellites`` frames spread evenly between a
   keyframe and the one before it: the earlier pass's frames between keyframes are then reached
   too. Loops then join the nearest scans (sub-metre apart where the lanes coincide) at one ICP
   (~50 ms) per pair, with no second description or RANSAC. The scans of the
   ``reanchor_neighbours`` database entries on either side of the verified one (the earlier
   pass's neighbouring keyframes and their satellites) are re-anchored too, placed in the verified
   entry's frame by the odometry between them (each entry keeps its odometry pose): the window of
   a keyframe ~15-20 m on from the verified keyframe lies nearer those than the verified entry's
   own scans, which it then reaches.
6. **Following a revisit** (``track``). Retrieval misses some keyframes of a revisit (on the
   900-frame reverse drive 4 of the return leg's 15 keyframes have no candidate below the
   context gate, and two consecutive keyframes can leave the nearest database scan already
   joined). The revisit is known, though: the pose verified at the previous keyframe (or that of
   the accepted loop nearest its end, re-centred on the entry holding the loop's database scan),
   carried on by the odometry between the two keyframes, predicts this keyframe's pose in that
   entry's frame, and is re-anchored as a verified pair is in step 5, through the same ICP and
   gates. The revisit is followed while its loops verify; one keyframe without an accepted loop
   ends it. The loops found so are marked ``tracked``.

   Measured on the cached front ends of the 900-frame drives (the same odometry, the detector
   replayed): steps 5-6 as before (the verified entry only, no following) 13 loops, reverse ATE
   0.209 -> 0.111 m (0.53x), loop 0.155 -> 0.069 m (0.44x); with the neighbours 24 loops, 0.105
   m (0.50x) and 0.066 m (0.42x); with the following as well 31 loops, 0.101 m (0.48x) and 48
   loops, 0.064 m (0.41x); every accepted loop within 4.3 m in ground truth. Against ground
   truth, loops at the exact relative pose from every database scan (keyframe or satellite, one
   per 10 frames) to its nearest later frame within 3 m give 0.486x on the reverse drive, and from
   every frame 0.464x: the rest is out of the loops' reach (the drive beyond its start, frames
   750-900, never revisited: 0.149 m RMS with any loops; the turnaround, revisited within 30 s).

Alternatives weighed for the yaw (written down, as the issue asks): (a) rotation-invariant
descriptors (re-train the 3D CAE on yaw-augmented patches, or align each patch to a local reference
frame as SHOT does) would avoid the second description but change the odometry's descriptors, whose
accuracy is measured; (b) describing every keyframe at several yaws costs a full description per
yaw on every keyframe; (c) matching on the EIPs alone (ICP from the context's yaw) needs the
translation too, which the context does not give to better than a few metres. The column shift + a
second description only where the shift is large costs one description per opposite-direction
candidate.

The database keeps per keyframe what verification needs, compressed (:class:`KeyframeEntry`,
~81 KB at the defaults on the synthetic drives, ~19-27 KB more for its satellite): the
``database_keypoints`` best keypoints by score with float16 descriptors, the EIPs voxelised at
``database_voxel_m``, both in int16 units of 5 mm, the context, and the satellites' voxelised
EIPs, thinned where the entry would exceed ``database_budget_bytes`` (100 KB, the issue's bound).

Information of the loops against the chain (measured on the 900-frame loop drive against ground
truth, mean ``e^T Lambda e`` per edge, 6 when calibrated): frame-to-frame RANSAC edges 14 (median 7),
keyframe ICP edges 1,266 (claimed 0.04 mrad / 0.7 mm, actual 0.7 mrad / 6.7 mm), loops with the
former 5 mrad / 5 cm floor 0.1 (actual 0.3-1.9 mrad, 4-13 mm): the loops counted ~80x too little.
Scaling the loops to their true accuracy took the keyframes' error from 0.049 to 0.030 m; the
result is flat from 10x to 300x (0.083-0.084 m), so the floor is set at the loops' actual
accuracy, 1 mrad / 1 cm. Re-weighting the chain's edges to their true accuracy as well made
things worse (no loops 0.155 -> 0.203 m, loops 0.104 m): the RANSAC errors are correlated
from frame to frame, so each edge's own calibration is not the chain's. The chain is left as it is.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from caelo_graph import se3
from caelo_graph.config import LoopConfig, MatchingConfig, RegistrationConfig
from caelo_graph.types import Descriptors, Edge, Keypoints, Scan

log = logging.getLogger(__name__)

#: Unit of the stored coordinates (metres): int16 then covers +-163 m, beyond the HDL-64E's range.
COORD_UNIT_M = 0.005


# ------------------------------------------------------------------ place signature


def polar_context(
    points: np.ndarray, rings: int, sectors: int, max_range_m: float, sensor_height_m: float
) -> np.ndarray:
    """Scan Context of ``points`` (N, 3) LiDAR frame: (rings, sectors) float32.

    Bin (r, s) covers ranges ``[r, r + 1) * max_range_m / rings`` in the ground plane and azimuths
    ``[s, s + 1) * 2 pi / sectors`` counter-clockwise from +x; it holds the highest
    ``z + sensor_height_m`` among its points (clipped at 0), 0 where empty. A yaw of the sensor by
    ``+d`` moves the content ``d / (2 pi / sectors)`` columns towards lower sector indices.
    """
    p = np.asarray(points, dtype=np.float64)
    ctx = np.zeros((rings, sectors), dtype=np.float32)
    if len(p) == 0:
        return ctx
    rng = np.hypot(p[:, 0], p[:, 1])
    keep = np.isfinite(rng) & (rng < max_range_m) & np.isfinite(p[:, 2])
    p, rng = p[keep], rng[keep]
    ring = np.minimum((rng * (rings / max_range_m)).astype(np.int64), rings - 1)
    az = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
    sector = np.minimum((az * (sectors / (2 * np.pi))).astype(np.int64), sectors - 1)
    height = np.maximum(p[:, 2] + sensor_height_m, 0.0).astype(np.float32)
    np.maximum.at(ctx.reshape(-1), ring * sectors + sector, height)
    return ctx


def ring_key(context: np.ndarray) -> np.ndarray:
    """(rings,) float32 mean of each ring of a context: invariant to yaw (column shifts)."""
    return context.mean(axis=1).astype(np.float32)


def context_distances(query: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """(sectors,) Scan Context distance at every column shift (Kim & Kim 2018, eq. 5): entry
    ``s`` is the mean over sector columns with content in both of ``1 - cos`` between the query's
    columns rolled by ``s`` and the candidate's; 1.0 where no columns overlap."""
    S = query.shape[1]
    q = query / np.maximum(np.linalg.norm(query, axis=0, keepdims=True), 1e-9)
    c = candidate / np.maximum(np.linalg.norm(candidate, axis=0, keepdims=True), 1e-9)
    q_on = np.any(query > 0, axis=0)
    c_on = np.any(candidate > 0, axis=0)
    # rolled[s] = np.roll(q, s, axis=1) for every s: index (s, :, col) = q[:, (col - s) % S].
    idx = (np.arange(S)[None, :] - np.arange(S)[:, None]) % S
    rolled = q[:, idx].transpose(1, 0, 2)  # (S shifts, rings, S)
    cos = np.einsum("krc,rc->kc", rolled, c)
    both = q_on[idx] & c_on[None, :]
    n = both.sum(axis=1)
    return np.where(n > 0, np.sum(np.where(both, 1.0 - cos, 0.0), axis=1) / np.maximum(n, 1), 1.0)


def align_contexts(query: np.ndarray, candidate: np.ndarray) -> tuple[float, int]:
    """Scan Context distance and the best column shift (Kim & Kim 2018, eq. 5-6).

    Returns ``(d, shift)``: ``d`` in [0, 1], the minimum over all shifts of
    :func:`context_distances`; ``np.roll(query, shift, axis=1)`` then lines up with
    ``candidate``. 1.0 when no columns overlap.
    """
    dist = context_distances(query, candidate)
    best = int(np.argmin(dist))
    return float(dist[best]), best


def other_shift(query: np.ndarray, candidate: np.ndarray, shift: int, min_apart_deg: float = 90.0) -> int:
    """The best column shift at least ``min_apart_deg`` of yaw away from ``shift``: the second yaw
    hypothesis (step 3). A straight street seen from the other lane the other way looks much the
    same, facades on both sides, so the context's best shift can be off by ~180 deg."""
    S = query.shape[1]
    dist = context_distances(query, candidate)
    apart = np.abs(((np.arange(S) - shift + S / 2) % S) - S / 2) * (360.0 / S)
    dist = np.where(apart >= min_apart_deg, dist, np.inf)
    return int(np.argmin(dist))


def yaw_of_shift(shift: int, sectors: int) -> float:
    """Yaw (rad, in (-pi, pi]) of the query sensor in the candidate's axes from the best column
    shift of :func:`align_contexts`: rolling the query by ``shift`` columns undoes its yaw."""
    yaw = shift * (2 * np.pi / sectors)
    return float(np.arctan2(np.sin(yaw), np.cos(yaw)))


def yaw_pose(yaw: float) -> np.ndarray:
    """(4, 4) rotation about z by ``yaw`` (rad)."""
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def loop_information(information: np.ndarray, floor_rot_rad: float, floor_trans_m: float) -> np.ndarray:
    """(6, 6) information of a loop edge: the verification's covariance plus a floor,
    ``inv(inv(information) + diag(floor_rot^2 x 3, floor_trans^2 x 3))`` (GTSAM order).

    The ICP's information treats its thousands of EIP pairs as independent, so it claims
    sub-millimetre sigmas (4x too confident on the 0.5 m-voxelised EIPs of the loop drive). The
    floor stands for what the verification cannot see (the two scans' different sampling of the
    scene, the voxelised database EIPs); the default, 1 mrad / 1 cm, is the loops' measured error
    (see the module docstring). It used to be 5 mrad / 5 cm, chosen to keep a loop far inside the
    DCS kernel's reach, which made the loops count ~80x less than their accuracy. The reach is
    the kernel's own business (``backend.loop_kernel_k`` = 30 sigmas: a loop counts in full
    within 0.3 m / 30 mrad of the map and is pulled in from a few metres, see
    :mod:`caelo_graph.backend.graph`).
    """
    cov = np.linalg.inv(information)
    cov = 0.5 * (cov + cov.T) + np.diag([floor_rot_rad**2] * 3 + [floor_trans_m**2] * 3)
    out = np.linalg.inv(cov)
    return 0.5 * (out + out.T)


# ------------------------------------------------------------------ the keyframe database


@dataclass(frozen=True)
class Satellite:
    """An EIP-only database entry for a frame between two keyframes (step 5): what an ICP from a
    known pose needs, no keypoints or descriptors.

    index, stamp: the frame's index and time (s); T_k_s: (4, 4) float64, its odometry pose in the
    frame of the keyframe entry that holds it; eips: (M, 3) int16 voxelised EIPs in units of
    :data:`COORD_UNIT_M`.
    """

    index: int
    stamp: float
    T_k_s: np.ndarray
    eips: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.T_k_s.nbytes + self.eips.nbytes) + 8

    def eip_xyz(self) -> np.ndarray:
        return self.eips.astype(np.float64) * COORD_UNIT_M


@dataclass(frozen=True)
class WindowFrame:
    """A frame of the searching keyframe's window (the frames since the keyframe before it), for
    re-anchoring (step 5): its index and time (s), ``T_k_f`` (4, 4) its odometry pose in the
    searching keyframe k's frame, and its EIPs (M, 3) float64, LiDAR frame."""

    index: int
    stamp: float
    T_k_f: np.ndarray
    eips: np.ndarray


@dataclass(frozen=True)
class KeyframeEntry:
    """What the database keeps of one keyframe (see :attr:`nbytes`).

    index, stamp: the keyframe's frame index and time (s).
    position: (3,) float64 odometry position, world frame (the position prior's centre).
    travelled_m: odometry path length from frame 0 to this keyframe.
    context: (rings, sectors) float32 polar context; key: (rings,) float32 ring key.
    keypoints: (K, 3) int16, LiDAR frame in units of :data:`COORD_UNIT_M`, the best ``K`` by score.
    descriptors: (K, D) float16, rows aligned with ``keypoints``.
    eips: (M, 3) int16, the EIPs voxelised at ``database_voxel_m``, units of :data:`COORD_UNIT_M`.
    satellites: EIP-only entries of frames between the keyframe before this one and this one
        (``loops.satellites``, step 5).
    pose: (4, 4) float64 odometry pose T_w_k, world frame, or None where the caller gave only the
        position: between neighbouring entries it places one's scans in the other's frame
        (``loops.reanchor_neighbours``, step 5).
    """

    index: int
    stamp: float
    position: np.ndarray
    travelled_m: float
    context: np.ndarray
    key: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    eips: np.ndarray
    satellites: tuple[Satellite, ...] = ()
    pose: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        arrays = (self.position, self.context, self.key, self.keypoints, self.descriptors, self.eips)
        own = int(sum(a.nbytes for a in arrays)) + 32 + (0 if self.pose is None else int(self.pose.nbytes))
        return own + sum(x.nbytes for x in self.satellites)

    def keypoint_xyz(self) -> np.ndarray:
        return self.keypoints.astype(np.float64) * COORD_UNIT_M

    def eip_xyz(self) -> np.ndarray:
        return self.eips.astype(np.float64) * COORD_UNIT_M


def _to_units(xyz: np.ndarray) -> np.ndarray:
    q = np.round(np.asarray(xyz, dtype=np.float64) / COORD_UNIT_M)
    return np.clip(q, -32767, 32767).astype(np.int16)


@dataclass(frozen=True)
class LoopClosure:
    """One verified candidate: ``query`` (the later scan) against ``match`` (the earlier one).

    For a direct verification ``query`` is the searching keyframe and ``match`` a database keyframe;
    for a re-anchored one (see the module docstring, step 5) they are the nearest pair of scans
    found from it: ``query`` a frame of the searching keyframe's window, ``match`` the database
    keyframe or one of its satellites. ``keyframe``: the keyframe whose search found it.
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
    """Running counts of a :class:`LoopDetector`: keyframes queried, candidates verified, second
    descriptions, wall time in :meth:`LoopDetector.add_keyframe` (s), database bytes, and the
    total ms per stage (context, search, describe, ransac, icp, anchor: step 5)."""

    queries: int = 0
    candidates: int = 0
    redescribed: int = 0
    time_s: float = 0.0
    database_bytes: int = 0
    times_ms: dict[str, float] = field(default_factory=lambda: {"context": 0.0, "search": 0.0,
                                                                "describe": 0.0, "ransac": 0.0,
                                                                "icp": 0.0, "anchor": 0.0})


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
        self.rng = np.random.default_rng([matching.seed, 0x100F])
        self._pairs: set[tuple[int, int]] = set()  # (match, query) pairs re-anchored so far
        self._slot: dict[int, int] = {}  # keyframe index -> its position in the database
        # The previous search's verified revisits (step 6): (database entry, T_m_q, T_w_q).
        self._tracks: list[tuple[KeyframeEntry, np.ndarray, np.ndarray]] = []
        self._query_context = np.zeros((cfg.rings, cfg.sectors), np.float32)  # the current query's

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
        self._query_context = ctx
        times["search"] += (time.perf_counter() - t1) * 1e3
        self.stats.queries += 1
        self.stats.candidates += len(candidates)
        voxel_eips = self._voxelised(eips)
        frames = [f for f in window if f.index != index]
        frames.append(WindowFrame(index, float(scan.stamp), np.eye(4), np.zeros((0, 3))))
        voxelised: dict[int, np.ndarray] = {index: voxel_eips}
        found: list[LoopClosure] = []
        used: set[int] = set()  # database scans that gave a loop in this search
        tracks: list[tuple[KeyframeEntry, np.ndarray, np.ndarray]] = []
        for entry, dist, shift in candidates:
            direct, T_m_q = self._verify(index, scan, keypoints, descriptors, voxel_eips, entry, dist, shift)
            if direct.accepted and (entry.index in used or (entry.index, index) in self._pairs):
                # An earlier candidate's re-anchoring already joined this database scan.
                direct = dataclasses.replace(direct, accepted=False, edge=None, reason="re-anchored")
            anchored: list[LoopClosure] = []
            if T_m_q is not None and window and self.cfg.reanchor:
                t = time.perf_counter()
                direct, anchored, _ = self._anchor(index, entry, T_m_q, direct, frames, voxelised, used)
                times["anchor"] += (time.perf_counter() - t) * 1e3
            if direct.accepted:
                self._pairs.add((entry.index, index))
                used.add(entry.index)
            if T_m_q is not None and pose is not None:
                tracks.append((entry, T_m_q, np.asarray(pose, dtype=np.float64)))
            found.append(direct)
            found.extend(anchored)
        if self.cfg.track and window and self.cfg.reanchor and pose is not None:
            t = time.perf_counter()
            seen = {e.index for e, _, _ in tracks}
            for entry, T_m_p, T_w_p in self._tracks:
                if entry.index in seen:
                    continue  # this search verified the same entry itself
                # The previous keyframe's verified pose, carried to this one by the odometry.
                T_m_q = T_m_p @ se3.relative(T_w_p, np.asarray(pose, dtype=np.float64))
                placeholder = LoopClosure(index, entry.index, None, False, "tracked", 0, 0.0, float("nan"),
                                          float("nan"), 0.0, False, keyframe=index, tracked=True)
                _, anchored, track = self._anchor(index, entry, T_m_q, placeholder, frames, voxelised, used)
                found.extend(dataclasses.replace(c, tracked=True) for c in anchored)
                if track is not None and track[0].index not in seen:
                    seen.add(track[0].index)
                    tracks.append((*track, np.asarray(pose, dtype=np.float64)))
            times["anchor"] += (time.perf_counter() - t) * 1e3
        self._tracks = tracks[: max(self.cfg.verify_candidates, 1)]
        self.closures.extend(found)
        satellites = self._satellites(index, frames, voxelised) if window else ()
        self._store(index, scan.stamp, position, travelled_m, ctx, key, keypoints, descriptors, voxel_eips,
                    satellites, pose)
        self.stats.time_s += time.perf_counter() - t0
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
        scored = []
        for n in order:
            dist, shift = align_contexts(ctx, eligible[n].context)
            if dist <= c.max_context_distance:
                scored.append((eligible[n], dist, shift))
        scored.sort(key=lambda t: t[1])
        return scored[: c.verify_candidates]

    # -- verification ------------------------------------------------------------------------
    def _verify(
        self,
        index: int,
        scan: Scan,
        keypoints: Keypoints,
        descriptors: Descriptors,
        voxel_eips: np.ndarray,
        entry: KeyframeEntry,
        dist: float,
        shift: int,
    ) -> tuple[LoopClosure, np.ndarray | None]:
        """Steps 3-4 for one candidate: the closure, and the verified pose of the query in the
        candidate's frame when every gate but the sensors' distance passed (else None): a pair
        of the same place seen a few metres apart, which step 5 re-anchors."""
        from caelo_graph.frontend.matching import match_frames

        c = self.cfg
        times = self.stats.times_ms
        shifts = [shift]
        inliers = 0
        if c.second_yaw:
            shifts.append(other_shift(self._query_context, entry.context, shift))
        for n_hyp, hyp in enumerate(shifts):
            yaw = yaw_of_shift(hyp, c.sectors)
            yaw_deg = float(np.degrees(yaw))
            redescribe = abs(yaw_deg) > c.redescribe_above_deg

            def closure(edge: Edge | None, ok: bool, reason: str, inliers: int = 0, overlap: float = 0.0,
                        rms: float = float("nan")) -> LoopClosure:
                return LoopClosure(index, entry.index, edge, ok, reason, inliers, overlap, rms, dist, yaw_deg,
                                   redescribe, keyframe=index)

            R = yaw_pose(yaw) if redescribe else np.eye(4)
            kp_q, desc_q = keypoints, descriptors
            if redescribe:
                if self.describer is None:
                    if n_hyp > 0:  # the first hypothesis's failure stands
                        return closure(None, False, "inliers", inliers), None
                    return closure(None, False, "yaw beyond redescribe_above_deg and no describer"), None
                t = time.perf_counter()
                rot = R[:3, :3]
                rotated = dataclasses.replace(scan, points=scan.points @ rot.T)
                kp_q = Keypoints(keypoints.xyz @ rot.T, keypoints.pixel, keypoints.score)
                desc_q = self.describer.describe(rotated, kp_q)  # type: ignore[attr-defined]
                self.stats.redescribed += 1
                times["describe"] += (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            kp_db = Keypoints(entry.keypoint_xyz(), np.zeros((len(entry.keypoints), 2), np.int64),
                              np.zeros(len(entry.keypoints), np.float32))
            desc_db = Descriptors(entry.descriptors.astype(np.float32))
            ransac = match_frames(entry.index, index, kp_db, desc_db, kp_q, desc_q, self.matching, self.rng)
            times["ransac"] += (time.perf_counter() - t) * 1e3
            inliers = len(ransac.inlier_pairs)
            if ransac.success and inliers >= c.min_inliers:
                break
            if n_hyp == len(shifts) - 1:
                return closure(None, False, "inliers", inliers), None
        T0 = ransac.T_i_j @ R  # the query's own axes: p_rotated = R p
        t = time.perf_counter()
        try:
            result = self._icp(voxel_eips, entry.eip_xyz(), T0)
        finally:
            times["icp"] += (time.perf_counter() - t) * 1e3
        if result is None:
            return closure(None, False, "icp", inliers), None
        T, src_corr, tgt_corr, overlap, rms = result
        reason = self._gates(T0, T, overlap, rms)
        if reason != "accepted":
            geometric = T if reason == "distance" else None
            return closure(None, False, reason, inliers, overlap, rms), geometric
        edge = self._edge(entry.index, index, T, src_corr, tgt_corr, overlap, inliers)
        log.info("loop %d -> %d: %d inliers, overlap %.2f, rms %.3f m, yaw %.0f deg",
                 index, entry.index, inliers, overlap, rms, yaw_deg)
        return closure(edge, True, "accepted", inliers, overlap, rms), T

    def _gates(self, T0: np.ndarray, T: np.ndarray, overlap: float, rms: float) -> str:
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

    def _edge(self, i: int, j: int, T: np.ndarray, src_corr: np.ndarray, tgt_corr: np.ndarray, overlap: float,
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

    def _anchor(
        self,
        keyframe: int,
        entry: KeyframeEntry,
        T_m_q: np.ndarray,
        direct: LoopClosure,
        frames: list[WindowFrame],
        voxelised: dict[int, np.ndarray],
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
            if f.index not in voxelised:
                voxelised[f.index] = self._voxelised(f.eips)
            result = self._icp(voxelised[f.index], eips_of(), T0)
            base = dict(context_distance=direct.context_distance, yaw_deg=direct.yaw_deg,
                        redescribed=direct.redescribed, keyframe=keyframe, anchored=True)
            if result is None:
                out.append(LoopClosure(f.index, a_index, None, False, "anchored icp", direct.inliers, 0.0,
                                       float("nan"), **base))
                continue
            T, src_corr, tgt_corr, overlap, rms = result
            reason = self._gates(T0, T, overlap, rms)
            if reason != "accepted":
                out.append(LoopClosure(f.index, a_index, None, False, f"anchored {reason}", direct.inliers, overlap,
                                       rms, **base))
                continue
            edge = self._edge(a_index, f.index, T, src_corr, tgt_corr, overlap, direct.inliers)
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

    def _satellites(self, index: int, frames: list[WindowFrame], voxelised: dict[int, np.ndarray]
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
            if f.index not in voxelised:
                voxelised[f.index] = self._voxelised(f.eips)
            if len(voxelised[f.index]) >= self.registration.min_correspondences:
                out.append(Satellite(f.index, f.stamp, np.array(f.T_k_f, dtype=np.float64),
                                     _to_units(voxelised[f.index])))
        return tuple(out)

    def _within_budget(self, entry: KeyframeEntry) -> KeyframeEntry:
        """``entry`` with its satellites thinned so that it keeps to ``database_budget_bytes``:
        the keyframe's own part is kept as it is, and each satellite gets an equal share of what
        it leaves, its EIPs voxelised again at 1.25x the voxel size until they fit (a satellite
        left with fewer than the registration's ``min_correspondences`` points is dropped)."""
        from caelo_graph.frontend.voxels import voxel_downsample

        if not entry.satellites or entry.nbytes <= self.cfg.database_budget_bytes:
            return entry
        own = dataclasses.replace(entry, satellites=())
        share = (self.cfg.database_budget_bytes - own.nbytes) / len(entry.satellites)
        kept = []
        for sat in entry.satellites:
            fixed = sat.nbytes - sat.eips.nbytes
            cap = int((share - fixed) // 6)
            xyz, voxel = sat.eip_xyz(), self.cfg.database_voxel_m
            while len(xyz) > cap and len(xyz) >= self.registration.min_correspondences:
                voxel *= 1.25
                xyz = voxel_downsample(xyz, voxel)
            if self.registration.min_correspondences <= len(xyz) <= cap:
                kept.append(dataclasses.replace(sat, eips=_to_units(xyz)))
        return dataclasses.replace(entry, satellites=tuple(kept))

    def _icp(
        self, src: np.ndarray, tgt: np.ndarray, T0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None:
        """EIP ICP (eq. 7) of the query's voxelised EIPs onto the candidate's, then the overlap and
        RMS at ``overlap_gate_m``."""
        from scipy.spatial import cKDTree

        from caelo_graph.frontend.icp import icp_decaying

        rc = self.registration
        if len(src) < rc.min_correspondences or len(tgt) < rc.min_correspondences:
            return None
        # Voxelised clouds are ~one voxel apart: the eq. 7 schedule stops at the voxel size.
        cfg = dataclasses.replace(rc, min_threshold_m=max(rc.min_threshold_m, self.cfg.overlap_gate_m))
        res = icp_decaying(src, tgt, T0, cfg, None, None, rc.min_correspondences, rc.metric)
        if res.iterations == 0:
            return None
        moved = src @ res.T[:3, :3].T + res.T[:3, 3]
        d, nn = cKDTree(tgt).query(moved, distance_upper_bound=self.cfg.overlap_gate_m)
        near = np.isfinite(d)
        if near.sum() < rc.min_correspondences:
            return None
        rms = float(np.sqrt(np.mean(d[near] ** 2)))
        return res.T, src[near], tgt[nn[near]], float(near.mean()), rms

    # -- storage -----------------------------------------------------------------------------
    def _voxelised(self, eips: np.ndarray) -> np.ndarray:
        from caelo_graph.frontend.voxels import voxel_downsample

        if len(eips) == 0:
            return np.zeros((0, 3))
        return voxel_downsample(np.asarray(eips, dtype=np.float64), self.cfg.database_voxel_m)

    def _store(
        self, index: int, stamp: float, position: np.ndarray, travelled_m: float, ctx: np.ndarray,
        key: np.ndarray, keypoints: Keypoints, descriptors: Descriptors, voxel_eips: np.ndarray,
        satellites: tuple[Satellite, ...] = (),
        pose: np.ndarray | None = None,
    ) -> None:
        k = min(self.cfg.database_keypoints, len(keypoints))
        best = np.argsort(-keypoints.score, kind="stable")[:k]
        entry = KeyframeEntry(
            index=int(index), stamp=float(stamp), position=np.array(position, dtype=np.float64)[:3],
            travelled_m=float(travelled_m), context=ctx, key=key,
            keypoints=_to_units(keypoints.xyz[best]),
            descriptors=descriptors.values[best].astype(np.float16),
            eips=_to_units(voxel_eips),
            satellites=satellites,
            pose=None if pose is None else np.array(pose, dtype=np.float64).reshape(4, 4),
        )
        entry = self._within_budget(entry)
        self._slot[entry.index] = len(self.database)
        self.database.append(entry)
        self.stats.database_bytes += entry.nbytes


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a pose in GTSAM's tangent order ``[rx, ry, rz, tx, ty, tz]``:
    ``T exp(xi) = exp(Ad_T xi) T``, ``Ad_T = [[R, 0], [[t]x R, R]]``. Moving a right perturbation
    of ``A`` through ``B`` (``A exp(xi) B = A B exp(Ad_{B^-1} xi)``) is how a loop's covariance is
    carried to another frame's axes."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = se3.skew(t) @ R
    return out
