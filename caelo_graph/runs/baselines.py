"""The peers on the same scans: KISS-ICP odometry and Open3D FPFH + RANSAC global registration.

``caelo-graph compare`` runs KISS-ICP beside our back ends; ``scripts/bench.py`` times both peers
against ours. KISS-ICP comes with the ``peers`` extra (``pip install caelo-graph[peers]``) and is
imported inside the functions that use it; Open3D is a dependency of the package. Each peer runs as
its own pipeline or tutorial runs it: :func:`kiss_icp_odometry` with KISS-ICP's default config and
the scans our odometry reads, :func:`run_fpfh_ransac` with the Open3D global-registration tutorial's
parameters scaled to LiDAR (:class:`FpfhParams`), reported as ``caelo-graph match`` reports ours.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal

import numpy as np

from caelo_graph import se3
from caelo_graph.errors import CaeloError, ConfigError, DatasetError
from caelo_graph.io.datasets import Sequence

KISS_MISSING = "KISS-ICP is not installed: pip install caelo-graph[peers] (or pip install kiss-icp)"


def require_kiss_icp() -> tuple[Any, Any]:
    """(``kiss_icp.config.load_config``, ``kiss_icp.kiss_icp.KissICP``), or a one-line CaeloError."""
    try:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise CaeloError(KISS_MISSING) from None
    return load_config, KissICP


# --------------------------------------------------------------------------------------------------
# KISS-ICP
# --------------------------------------------------------------------------------------------------
KissCorrection = Literal["ours", "kiss"]


@dataclass
class PeerOdometry:
    """A peer's trajectory on a sequence.

    poses: (N, 4, 4) float64 ``T_w_lidar_i``, LiDAR frame, frame 0 the identity.
    register_s: seconds spent in the peer's per-frame call (summed); load_s: seconds reading scans.
    """

    name: str
    poses: np.ndarray
    register_s: float
    load_s: float
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def frames_per_second(self) -> float:
        return len(self.poses) / self.register_s if self.register_s > 0 else float("nan")


def _kiss_scans(seq: Sequence, correction: KissCorrection) -> Iterator[np.ndarray]:
    """Yield (N, 3) float64 points of every scan of ``seq``, with the chosen vertical correction."""
    if correction == "ours":
        for scan in seq:
            yield scan.points
        return
    from caelo_graph.io.kitti import KittiSequence

    if not isinstance(seq, KittiSequence):
        # Not KITTI (e.g. the synthetic drive): KISS-ICP's KITTI fix does not apply.
        for scan in seq:
            yield scan.points
        return
    from kiss_icp.pybind import kiss_icp_pybind

    raw = KittiSequence(seq.root, seq.name, vertical_correction_deg=0.0)
    for pos in seq.positions:
        pts = raw[int(pos)].points
        yield np.asarray(kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(pts)))


def kiss_icp_odometry(seq: Sequence, correction: KissCorrection = "ours") -> PeerOdometry:
    """KISS-ICP (PyPI ``kiss-icp``) with its default config on ``seq``'s scans, in order.

    ``kiss_icp.config.load_config(None)``: max_range 100 m, min_range 0, voxel 1.0 m (max_range/100),
    adaptive threshold, deskew on but, as in KISS-ICP's own KITTI loader, no per-point timestamps
    (an empty array), so no deskewing happens. ``register_frame`` is the only call timed (as
    KISS-ICP's own pipeline does); poses are ``KissICP.last_pose`` after each frame, ``T_w_lidar_i``
    with frame 0 the identity, the LiDAR frame.

    correction: ``"ours"`` (default): exactly the scans our odometry gets (``KittiSequence`` has
    rotated them by ``data.vertical_correction_deg``, 0.22 deg, the paper's value; KISS-ICP's own
    0.205 deg fix, ``kiss_icp_pybind._correct_kitti_scan``, is not applied on top), so both methods
    see the same points. ``"kiss"``: the raw scans of a KITTI sequence with KISS-ICP's own fix, as
    its KITTI pipeline would (a check that the choice does not matter).
    """
    if correction not in ("ours", "kiss"):
        raise ConfigError(f"KISS-ICP correction must be 'ours' or 'kiss', got {correction!r}")
    kiss_load_config, KissICP = require_kiss_icp()
    kcfg = kiss_load_config(None)
    odo = KissICP(kcfg)
    poses: list[np.ndarray] = []
    reg = load = 0.0
    no_stamps = np.array([], dtype=np.float64)
    it = _kiss_scans(seq, correction)
    while True:
        t0 = time.perf_counter()
        try:
            pts = next(it)
        except StopIteration:
            break
        t1 = time.perf_counter()
        odo.register_frame(np.ascontiguousarray(pts, dtype=np.float64), no_stamps)
        t2 = time.perf_counter()
        poses.append(np.array(odo.last_pose, dtype=np.float64))
        load += t1 - t0
        reg += t2 - t1
    if not poses:
        raise DatasetError(f"sequence {seq.name} has no scans")
    info = kcfg.model_dump()
    info["vertical_correction"] = correction
    return PeerOdometry("kiss-icp", np.stack(poses), reg, load, info)


# --------------------------------------------------------------------------------------------------
# Open3D FPFH + RANSAC
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FpfhParams:
    """The Open3D global-registration tutorial's parameters, in units of the voxel size (m).

    Voxel downsampling (``voxel_m`` = 0.5 m), normals with radius 2 voxels (max 30 neighbours),
    FPFH with radius 5 voxels (max 100), ``registration_ransac_based_on_feature_matching`` with the
    mutual filter, max correspondence distance 1.5 voxels, point-to-point estimation,
    ``ransac_n = 3``, the edge-length (0.9) and distance checkers, and
    ``RANSACConvergenceCriteria(100000, 0.999)``.
    """

    voxel_m: float = 0.5
    normal_radius_voxels: float = 2.0
    normal_max_nn: int = 30
    feature_radius_voxels: float = 5.0
    feature_max_nn: int = 100
    distance_voxels: float = 1.5
    edge_length: float = 0.9
    max_iterations: int = 100000
    confidence: float = 0.999
    mutual_filter: bool = True
    seed: int = 0


def fpfh_features(points: np.ndarray, p: FpfhParams) -> tuple[Any, Any]:
    """(N, 3) float64 LiDAR-frame points -> (downsampled o3d PointCloud, o3d FPFH Feature (33, M))."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    down = pcd.voxel_down_sample(p.voxel_m)
    down.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius_voxels * p.voxel_m, max_nn=p.normal_max_nn)
    )
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        down,
        o3d.geometry.KDTreeSearchParamHybrid(radius=p.feature_radius_voxels * p.voxel_m, max_nn=p.feature_max_nn),
    )
    return down, feat


def _feature_matches(src_f: np.ndarray, tgt_f: np.ndarray, mutual: bool) -> np.ndarray:
    """(P, 2) int64 (src, tgt) nearest neighbours in FPFH space ((M, 33) float64 rows each).

    Exact distances through a k-d tree, as Open3D's mutual filter finds them (not
    :func:`caelo_graph.frontend.matching.match_descriptors`, whose expanded ``|q|^2 - 2 q.d + |d|^2`` breaks
    near-ties differently on FPFH's many near-equal histograms).
    """
    from scipy.spatial import cKDTree

    if len(src_f) == 0 or len(tgt_f) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    s2t = cKDTree(tgt_f).query(src_f, k=1)[1]
    pairs = np.stack([np.arange(len(src_f)), s2t], axis=1)
    if mutual:
        t2s = cKDTree(src_f).query(tgt_f, k=1)[1]
        pairs = pairs[t2s[s2t] == np.arange(len(src_f))]
    return pairs.astype(np.int64)


def register_fpfh(src: tuple[Any, Any], tgt: tuple[Any, Any], p: FpfhParams) -> dict[str, Any]:
    """FPFH + RANSAC of frame j (``src``) onto frame i (``tgt``): T_i_j (4, 4), inlier ratio, fitness."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    dist = p.distance_voxels * p.voxel_m
    t0 = time.perf_counter()
    res = reg.registration_ransac_based_on_feature_matching(
        src[0], tgt[0], src[1], tgt[1], p.mutual_filter, dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(p.max_iterations, p.confidence),
    )
    secs = time.perf_counter() - t0
    T = np.asarray(res.transformation, dtype=np.float64)
    matches = _feature_matches(np.asarray(src[1].data).T, np.asarray(tgt[1].data).T, p.mutual_filter)
    if len(matches):
        ps = se3.transform_points(T, np.asarray(src[0].points)[matches[:, 0]])
        pt = np.asarray(tgt[0].points)[matches[:, 1]]
        inliers = int(np.sum(np.linalg.norm(ps - pt, axis=1) < dist))
    else:
        inliers = 0
    return {
        "T_i_j": T,
        "seconds": secs,
        "matches": len(matches),
        "inliers": inliers,
        "inlier_ratio": inliers / len(matches) if len(matches) else 0.0,
        "fitness": float(res.fitness),
        "o3d_correspondences": len(res.correspondence_set),
    }


def consecutive_pairs(n: int, max_gap: int = 1) -> list[tuple[int, int]]:
    """The pairs of ``caelo-graph match``: (i, i+k) for k = 1..max_gap, i = 0..n-1-k, gap-major."""
    if max_gap < 1:
        raise ConfigError(f"max_gap must be >= 1, got {max_gap}")
    return [(i, i + k) for k in range(1, max_gap + 1) for i in range(n - k)]


def _fpfh_summary(rows: list[dict[str, Any]], name: str) -> dict[str, Any]:
    """:func:`caelo_graph.runs.pairs.summarize_pairs` of the FPFH rows, with Open3D's fitness and the
    number of feature matches beside it; Open3D reports no RANSAC iterations (None)."""
    from caelo_graph.runs.pairs import summarize_pairs

    max_gap = max((r["gap"] for r in rows), default=1)
    out = summarize_pairs(rows, name, max_gap)
    parts = [(out, rows), *((out["per_gap"][str(k)], [r for r in rows if r["gap"] == k])
                            for k in range(1, max_gap + 1))]
    for s, sel in parts:
        s["iterations_mean"] = None
        s["fitness_pct"] = 100.0 * float(np.mean([r["fitness"] for r in sel])) if sel else None
        s["matches_mean"] = float(np.mean([r["matches"] for r in sel])) if sel else None
    return out


def run_fpfh_ransac(
    seq: Sequence, pairs: list[tuple[int, int]], params: FpfhParams | None = None
) -> dict[str, Any]:
    """Open3D FPFH + RANSAC on ``pairs`` of ``seq`` (needs ground truth), the paper's Table 3 figures.

    Features are computed once per frame (as ``caelo-graph match`` does); each pair (i, j) is
    registered with source j and target i, so the result is ``T_i_j``. Success: RANSAC found a model
    and RTE < 0.5 m and RRE < 1 deg. Inlier ratio = inliers / matches, the matches being the mutual
    nearest neighbours in FPFH space (the set Open3D's mutual filter forms) and the inliers those
    within the correspondence distance after the estimated transform; Open3D's own ``fitness``
    (inlier points / source points) beside it. Open3D does not report its RANSAC iterations.

    Returns a JSON-ready dict: the keys of :func:`caelo_graph.runs.pairs.summarize_pairs` (overall and
    ``per_gap`` success %, inlier ratio %, RTE/RRE means over successes, RANSAC ms per pair,
    ``failed_pairs``) plus ``fitness_pct``, ``matches_mean``; ``feature_ms_per_frame`` (load
    excluded), ``load_ms_per_frame``, ``pairs_per_second`` (features + RANSAC of all pairs),
    ``frames_per_second`` (an odometry's rate: one feature computation and one consecutive-pair
    RANSAC per frame).
    """
    import open3d as o3d

    from caelo_graph.evaluation import pair_errors

    p = params or FpfhParams()
    if seq.gt_poses is None:
        raise DatasetError(f"sequence {seq.name} has no ground truth: FPFH + RANSAC figures need it")
    o3d.utility.random.seed(p.seed)
    needed = sorted({f for pr in pairs for f in pr})
    feats: dict[int, tuple[Any, Any]] = {}
    load_s = feat_s = 0.0
    for f in needed:
        t0 = time.perf_counter()
        pts = seq[f].points
        t1 = time.perf_counter()
        feats[f] = fpfh_features(pts, p)
        feat_s += time.perf_counter() - t1
        load_s += t1 - t0
    gt = seq.gt_poses
    rows = []
    for i, j in pairs:
        r = register_fpfh(feats[j], feats[i], p)
        rte, rre, geo = pair_errors(se3.relative(gt[i], gt[j])[None], r["T_i_j"][None])
        rows.append(dict(
            i=i, j=j, gap=j - i, rte=float(rte[0]), rre=float(rre[0]), geo=float(geo[0]),
            ransac_ok=r["o3d_correspondences"] > 0, ms=1e3 * r["seconds"],
            iterations=0,  # not reported by Open3D: iterations_mean is set to None in the summary
            **{k: v for k, v in r.items() if k != "T_i_j"},
        ))
    out: dict[str, Any] = {"method": "open3d fpfh+ransac", **_fpfh_summary(rows, seq.name)}
    n_f = max(len(needed), 1)
    out["feature_ms_per_frame"] = 1e3 * feat_s / n_f
    out["load_ms_per_frame"] = 1e3 * load_s / n_f
    ransac_s = float(np.sum([r["seconds"] for r in rows]))
    out["pairs_per_second"] = len(rows) / (feat_s + ransac_s) if rows and feat_s + ransac_s > 0 else None
    g1 = out["per_gap"].get("1")
    g1_ms = g1["ransac_ms_mean"] if g1 and g1["ransac_ms_mean"] is not None else 0.0
    per_frame_ms = out["feature_ms_per_frame"] + g1_ms
    out["frames_per_second"] = 1e3 / per_frame_ms if per_frame_ms > 0 else None
    out["params"] = {k: getattr(p, k) for k in p.__dataclass_fields__}
    out["note"] += "; inlier ratio = inliers / mutual FPFH matches"
    return out


# --------------------------------------------------------------------------------------------------
# Metrics of a peer's trajectory
# --------------------------------------------------------------------------------------------------
def trajectory_metrics(seq: Sequence, poses: np.ndarray) -> dict[str, Any]:
    """``evaluate`` of (N, 4, 4) LiDAR-frame poses in the frame the results are written in (KITTI:
    the camera frame, as the devkit does; else the LiDAR frame); {} without ground truth."""
    from caelo_graph.evaluation import evaluate
    from caelo_graph.runs.outputs import gt_output_frame, to_output_frame

    gt = gt_output_frame(seq)
    return {} if gt is None else evaluate(gt, to_output_frame(seq, poses)).to_dict()
