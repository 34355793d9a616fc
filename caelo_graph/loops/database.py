"""What the loop detector keeps of each keyframe: a compressed, budgeted database entry.

Per keyframe (:class:`KeyframeEntry`): the ``database_keypoints`` best keypoints by score with
float16 descriptors, the EIPs voxelised at ``database_voxel_m``, both in int16 units of
:data:`COORD_UNIT_M`, the polar context and its ring key, the odometry pose, and EIP-only
:class:`Satellite` entries for frames between it and the keyframe before it. An entry keeps to
``database_budget_bytes`` (the satellites are thinned to fit: :func:`within_budget`). Sizes
measured: ``docs/design/loops.md``.

Frames: keypoints and EIPs in the keyframe's LiDAR frame, poses world frame (``T_w_k``),
metres.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from caelo_graph.types import Descriptors, Keypoints

#: Unit of the stored coordinates (metres): int16 then covers +-163 m, beyond the HDL-64E's range.
COORD_UNIT_M = 0.005


@dataclass(frozen=True)
class Satellite:
    """An EIP-only database entry for a frame between two keyframes (the detector's step 5,
    re-anchoring): what an ICP from a known pose needs, no keypoints or descriptors.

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
    re-anchoring (the detector's step 5): its index and time (s), ``T_k_f`` (4, 4) its odometry
    pose in the searching keyframe k's frame, and its EIPs (M, 3) float64, LiDAR frame."""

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
        (``loops.satellites``, the detector's step 5).
    pose: (4, 4) float64 odometry pose T_w_k, world frame, or None where the caller gave only the
        position: between neighbouring entries it places one's scans in the other's frame
        (``loops.reanchor_neighbours``, the detector's step 5).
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


def to_units(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) metres -> (N, 3) int16 in units of :data:`COORD_UNIT_M`, clipped to int16's range."""
    q = np.round(np.asarray(xyz, dtype=np.float64) / COORD_UNIT_M)
    return np.clip(q, -32767, 32767).astype(np.int16)


def voxelised(eips: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) float64 EIPs voxelised at ``voxel_m`` (the stored and the ICP's form): Open3D's voxel
    centroids bit for bit, sorted by voxel (:func:`~caelo_graph.frontend.voxels.voxel_centroids`,
    numpy: a run with loops need not import Open3D, ~0.8 s at the first keyframe)."""
    from caelo_graph.frontend.voxels import voxel_centroids

    if len(eips) == 0:
        return np.zeros((0, 3))
    return voxel_centroids(np.asarray(eips, dtype=np.float64), voxel_m)


def make_entry(
    index: int, stamp: float, position: np.ndarray, travelled_m: float, ctx: np.ndarray, key: np.ndarray,
    keypoints: Keypoints, descriptors: Descriptors, voxel_eips: np.ndarray, n_keypoints: int,
    satellites: tuple[Satellite, ...] = (), pose: np.ndarray | None = None,
) -> KeyframeEntry:
    """The entry of one keyframe: its ``n_keypoints`` best keypoints by score (stable order) with
    float16 descriptors, its voxelised EIPs in int16 units, and what else it is given."""
    k = min(n_keypoints, len(keypoints))
    best = np.argsort(-keypoints.score, kind="stable")[:k]
    return KeyframeEntry(
        index=int(index), stamp=float(stamp), position=np.array(position, dtype=np.float64)[:3],
        travelled_m=float(travelled_m), context=ctx, key=key,
        keypoints=to_units(keypoints.xyz[best]),
        descriptors=descriptors.values[best].astype(np.float16),
        eips=to_units(voxel_eips),
        satellites=satellites,
        pose=None if pose is None else np.array(pose, dtype=np.float64).reshape(4, 4),
    )


def within_budget(entry: KeyframeEntry, budget_bytes: int, voxel_m: float, min_points: int) -> KeyframeEntry:
    """``entry`` with its satellites thinned so that it keeps to ``budget_bytes``: the keyframe's
    own part is kept as it is, and each satellite gets an equal share of what it leaves, its EIPs
    voxelised again at 1.25x the voxel size (from ``voxel_m``) until they fit (a satellite left
    with fewer than ``min_points``, the registration's ``min_correspondences``, is dropped)."""
    from caelo_graph.frontend.voxels import voxel_centroids

    if not entry.satellites or entry.nbytes <= budget_bytes:
        return entry
    own = dataclasses.replace(entry, satellites=())
    share = (budget_bytes - own.nbytes) / len(entry.satellites)
    kept = []
    for sat in entry.satellites:
        fixed = sat.nbytes - sat.eips.nbytes
        cap = int((share - fixed) // 6)
        xyz, voxel = sat.eip_xyz(), voxel_m
        while len(xyz) > cap and len(xyz) >= min_points:
            voxel *= 1.25
            xyz = voxel_centroids(xyz, voxel)
        if min_points <= len(xyz) <= cap:
            kept.append(dataclasses.replace(sat, eips=to_units(xyz)))
    return dataclasses.replace(entry, satellites=tuple(kept))
