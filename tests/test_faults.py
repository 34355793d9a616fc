"""Faults in the input: absurd points (however far, at the origin, a scan of nothing else) reach
no stage, and every flag a reader sets on a scan shows in the run's marked frames.

A LiDAR returns nothing beyond ~1 km (:data:`caelo_graph.frontend.projection.MAX_RANGE_M`): each stage drops
such points, so a real scan with a few of them injected gives the same front end and pose as the
clean scan, and a scan of nothing else behaves like an empty scan.
"""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph.config import PipelineConfig, load_config
from caelo_graph.frontend.description import voxel_patches
from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence
from caelo_graph.frontend.matching import match_frames
from caelo_graph.frontend.parallel import FrontEnd
from caelo_graph.pipeline import Odometry, RunResult
from caelo_graph.frontend.projection import MAX_RANGE_M, in_range, project_scan
from caelo_graph.frontend.icp import refine_keyframe_edge
from caelo_graph.frontend.voxels import extract_ground
from caelo_graph.types import Descriptors, Keypoints, Scan

F32_MAX = float(np.finfo(np.float32).max)
#: Finite but absurd points: each one crashed, or could crash, a stage before.
ABSURD = np.array(
    [
        [0.0, 0.0, -1e10],  # the reported one: Open3D's voxel grid in ground extraction
        [1e10, 0.0, 0.0],  # in the ring's field of view: it took a pixel, and became an EIP
        [1e10, 1e10, -1.5],
        [1e30, -1e30, -1e30],
        [F32_MAX, -F32_MAX, F32_MAX],
        [-F32_MAX, F32_MAX, -F32_MAX],
        [1e300, 0.0, -1e300],  # |p|^2 overflows float64
        [1e12, 0.0, -1.7],  # "ground", far away
        [0.0, 0.0, 0.0],  # range 0
    ]
)


@pytest.fixture(scope="module")
def cfg() -> PipelineConfig:
    return load_config()


@pytest.fixture(scope="module")
def scans() -> list[Scan]:
    """Three consecutive scans of the bundled sample (KITTI 00, frames 16-18)."""
    seq = KittiSequence(SAMPLE_ROOT, "00")
    return [seq[i] for i in range(3)]


@pytest.fixture(scope="module")
def odometry(cfg: PipelineConfig) -> Odometry:
    """One odometry for front ends only (they depend on nothing but the scan)."""
    return Odometry(cfg)


def _with_absurd(scan: Scan, first: bool = False) -> Scan:
    parts = [ABSURD, scan.points] if first else [scan.points, ABSURD]
    inten = np.zeros(len(ABSURD), np.float32)
    intensity = np.concatenate([inten, scan.intensity] if first else [scan.intensity, inten])
    return Scan(scan.index, scan.stamp, np.concatenate(parts), intensity, scan.flags)


def _only_absurd(scan: Scan) -> Scan:
    return Scan(scan.index, scan.stamp, ABSURD.copy(), np.zeros(len(ABSURD), np.float32))


def _run(cfg: PipelineConfig, scans: list[Scan]) -> tuple[np.ndarray, RunResult]:
    odo = Odometry(cfg)
    f2f = np.stack(list(odo.register_frames(scans)))
    return f2f, odo.finish()


@pytest.fixture(scope="module")
def clean_run(cfg: PipelineConfig, scans: list[Scan]) -> tuple[np.ndarray, RunResult]:
    return _run(cfg, scans)


def _assert_same_front_end(a: FrontEnd, b: FrontEnd) -> None:
    np.testing.assert_array_equal(a.keypoints.xyz, b.keypoints.xyz)
    np.testing.assert_array_equal(a.keypoints.pixel, b.keypoints.pixel)
    np.testing.assert_array_equal(a.keypoints.score, b.keypoints.score)
    np.testing.assert_array_equal(a.descriptors.values, b.descriptors.values)
    np.testing.assert_array_equal(a.eips, b.eips)
    np.testing.assert_array_equal(a.ground, b.ground)


# ------------------------------------------------------------------ each stage on its own


def test_in_range_never_overflows() -> None:
    with np.errstate(all="raise"):
        ok = in_range(
            np.concatenate([ABSURD, [[np.nan, 0, 0], [np.inf, 0, 0], [MAX_RANGE_M, 0, 0]]])
        )
    assert ok.tolist() == [False] * 8 + [True, False, False, True]


def test_projection_drops_absurd_points(scans: list[Scan]) -> None:
    clean = project_scan(scans[0].points)
    for first in (False, True):
        with np.errstate(all="raise"):
            ring = project_scan(_with_absurd(scans[0], first).points)
        np.testing.assert_array_equal(ring.mask, clean.mask)
        np.testing.assert_array_equal(ring.xyz, clean.xyz)
        shift = len(ABSURD) if first else 0
        np.testing.assert_array_equal(
            ring.point_index[ring.mask], clean.point_index[clean.mask] + shift
        )
    with np.errstate(all="raise"):
        assert not project_scan(ABSURD).mask.any()


def test_ground_extraction_drops_absurd_points(scans: list[Scan]) -> None:
    clean = extract_ground(scans[0].points)
    assert len(clean) > 1000
    for first in (False, True):
        np.testing.assert_array_equal(extract_ground(_with_absurd(scans[0], first).points), clean)
    assert extract_ground(ABSURD).shape == (0, 3)
    nan = np.concatenate([scans[0].points, [[np.nan, 0.0, -2.0]]])  # a NaN is no ground either
    np.testing.assert_array_equal(extract_ground(nan), clean)


@pytest.mark.parametrize("voxel_m", [0.02, 0.16, 0.64])
def test_voxel_patches_ignore_absurd_points(scans: list[Scan], voxel_m: float) -> None:
    pts = scans[0].points
    centers = pts[np.linalg.norm(pts, axis=1) > 10.0][::400]  # keypoints are >= 10 m away
    clean = voxel_patches(pts, centers, voxel_m)
    assert len(clean.patch) > 0
    for first in (False, True):
        with np.errstate(all="raise"):
            got = voxel_patches(_with_absurd(scans[0], first).points, centers, voxel_m)
        np.testing.assert_array_equal(got.patch, clean.patch)
        np.testing.assert_array_equal(got.slot, clean.slot)
    assert len(voxel_patches(ABSURD, centers, voxel_m).patch) == 0


def test_eip_icp_drops_absurd_points(cfg: PipelineConfig, scans: list[Scan]) -> None:
    rng = np.random.default_rng(0)
    a, b = (s.points[rng.choice(len(s.points), 4000, replace=False)] for s in scans[:2])
    ga, gb = extract_ground(scans[0].points), extract_ground(scans[1].points)
    rc = cfg.registration
    clean = refine_keyframe_edge(b, a, np.eye(4), rc, gb, ga, i=0, j=1)
    assert clean is not None
    dirty = refine_keyframe_edge(
        np.concatenate([b, ABSURD]),
        np.concatenate([ABSURD, a]),
        np.eye(4),
        rc,
        np.concatenate([gb, ABSURD]),
        np.concatenate([ABSURD, ga]),
        i=0,
        j=1,
    )
    assert dirty is not None
    # Not bit-identical: the origin point of ABSURD is in range, so it stays in the target cloud.
    np.testing.assert_allclose(dirty.T_i_j, clean.T_i_j, rtol=0, atol=1e-9)
    assert (
        refine_keyframe_edge(ABSURD, np.concatenate([ABSURD, a]), np.eye(4), rc, i=0, j=1) is None
    )


def test_matching_drops_absurd_keypoints(cfg: PipelineConfig, scans: list[Scan]) -> None:
    rng = np.random.default_rng(1)
    xyz = scans[0].points[rng.choice(len(scans[0].points), 200, replace=False)]
    desc = rng.normal(size=(200, 60)).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.2, 0.0]
    kp_i = Keypoints(
        xyz @ T[:3, :3].T + T[:3, 3], np.zeros((200, 2), np.int64), np.ones(200, np.float32)
    )
    kp_j = Keypoints(xyz, np.zeros((200, 2), np.int64), np.ones(200, np.float32))

    far = ABSURD[~in_range(ABSURD)]  # an origin keypoint would be a (bad) keypoint like any other

    def with_absurd(kp: Keypoints, d: np.ndarray) -> tuple[Keypoints, Descriptors]:
        n = len(far)
        xyz2 = np.concatenate([kp.xyz, far])
        kp2 = Keypoints(xyz2, np.zeros((len(xyz2), 2), np.int64), np.ones(len(xyz2), np.float32))
        return kp2, Descriptors(np.concatenate([d, d[:n]]))  # look-alike descriptors

    clean = match_frames(
        0,
        1,
        kp_i,
        Descriptors(desc),
        kp_j,
        Descriptors(desc),
        cfg.matching,
        np.random.default_rng(0),
    )
    kpa_i, da_i = with_absurd(kp_i, desc)
    kpa_j, da_j = with_absurd(kp_j, desc)
    with np.errstate(over="raise", invalid="raise"):
        dirty = match_frames(0, 1, kpa_i, da_i, kpa_j, da_j, cfg.matching, np.random.default_rng(0))
    assert clean.success and dirty.success
    np.testing.assert_allclose(clean.T_i_j, T, atol=1e-9)
    np.testing.assert_array_equal(dirty.T_i_j, clean.T_i_j)
    np.testing.assert_array_equal(dirty.inlier_pairs, clean.inlier_pairs)
    only = Keypoints(far, np.zeros((len(far), 2), np.int64), np.ones(len(far), np.float32))
    failed = match_frames(
        0,
        1,
        only,
        Descriptors(desc[: len(far)]),
        kpa_j,
        da_j,
        cfg.matching,
        np.random.default_rng(0),
    )
    assert not failed.success


# ------------------------------------------------------------------ the pipeline


def test_front_end_ignores_absurd_points(odometry: Odometry, scans: list[Scan]) -> None:
    """The bundled scan's front end is bit-identical with absurd points injected, and flagged."""
    clean = odometry.front_end(scans[0])
    dirty = odometry.front_end(_with_absurd(scans[0], first=True))
    assert len(clean.keypoints) > 500 and clean.flags == ()
    _assert_same_front_end(dirty, clean)
    assert dirty.flags == ("out_of_range",)
    only = odometry.front_end(_only_absurd(scans[0]))
    assert len(only.keypoints) == 0 and len(only.eips) == 0 and len(only.ground) == 0
    assert only.descriptors.values.shape == (0, 60)
    assert only.flags == ("out_of_range", "empty")


@pytest.mark.slow
def test_run_with_absurd_points_matches_clean_run(
    cfg: PipelineConfig, scans: list[Scan], clean_run: tuple[np.ndarray, RunResult]
) -> None:
    f2f_clean, res_clean = clean_run
    assert not res_clean.failed_frames and res_clean.flags == {}
    f2f, res = _run(cfg, [scans[0], _with_absurd(scans[1]), _with_absurd(scans[2], first=True)])
    # The absurd points do not matter: < 1 cm (and in fact the same poses).
    assert np.abs(f2f[:, :3, 3] - f2f_clean[:, :3, 3]).max() < 0.01
    assert np.abs(res.poses[:, :3, 3] - res_clean.poses[:, :3, 3]).max() < 0.01
    np.testing.assert_allclose(res.poses[:, :3, :3], res_clean.poses[:, :3, :3], atol=1e-6)
    assert res.flags == {1: ["out_of_range"], 2: ["out_of_range"]}
    assert res.f2f_stats()["flags"] == {"1": ["out_of_range"], "2": ["out_of_range"]}


@pytest.mark.slow
def test_unreadable_and_all_absurd_scans_are_marked_and_passed(
    cfg: PipelineConfig, scans: list[Scan]
) -> None:
    """A reader's "unreadable" empty scan mid-run is marked; a scan of only absurd points runs as
    an empty one does (same poses), marked "empty" as well."""
    unreadable = Scan(
        1, scans[1].stamp, np.zeros((0, 3)), np.zeros(0, np.float32), flags=("unreadable",)
    )
    _, res_u = _run(cfg, [scans[0], unreadable, scans[2]])
    _, res_a = _run(cfg, [scans[0], _only_absurd(scans[1]), scans[2]])
    for res in (res_u, res_a):
        assert len(res.poses) == 3 and np.isfinite(res.poses).all()
        assert 1 in res.failed_frames and "ransac_failed" in res.flags[1]
    assert res_u.flags[1][:2] == ["unreadable", "empty"]
    assert "unreadable" in res_u.f2f_stats()["flags"]["1"]
    assert res_a.flags[1][:2] == ["out_of_range", "empty"]
    np.testing.assert_allclose(res_a.poses, res_u.poses, atol=1e-12)
    np.testing.assert_allclose(res_a.poses_f2f, res_u.poses_f2f, atol=1e-12)


def test_scan_flags_copied_once(odometry: Odometry, cfg: PipelineConfig) -> None:
    """Every flag of ``scan.flags`` is copied to the frame, each once, beside the odometry's own."""
    odo = Odometry(cfg, detector=odometry.detector, describer=odometry.describer)
    none = np.zeros((0, 3))
    fe = FrontEnd(
        Keypoints(none, np.zeros((0, 2), np.int64), np.zeros(0, np.float32)),
        Descriptors(np.zeros((0, 60), np.float32)),
        none,
        None,
        (0, 0.0),
        {},
        ("empty",),
    )
    flags = ("unreadable", "empty", "unreadable", "custom")
    for k in range(2):
        odo.register_front_end(Scan(k, k / 10, none, np.zeros(0, np.float32), flags=flags), fe)
    assert odo.flags[0] == ["unreadable", "empty", "custom"]
    assert odo.flags[1] == ["unreadable", "empty", "custom", "ransac_failed"]
    assert odo.finish().flags[1] == odo.flags[1]


def test_registration_takes_read_only_points(sample_scan) -> None:
    """Open3D's Vector3dVector refuses read-only arrays: memory-mapped or frozen scans must work."""
    from caelo_graph.frontend.voxels import voxel_downsample

    pts = np.array(sample_scan.points[:5000], dtype=np.float64)
    frozen = pts.copy()
    frozen.setflags(write=False)
    np.testing.assert_array_equal(voxel_downsample(frozen, 0.5), voxel_downsample(pts, 0.5))
