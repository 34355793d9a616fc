"""The simulated HDL-64E and its procedural street drive (caelo_graph/sim/: routes, scene,
raycast, synthetic)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from caelo_graph.errors import ConfigError
from caelo_graph.se3 import check_se3, exp, relative, transform_points
from caelo_graph.sim.raycast import (
    AZIMUTH_STEP_DEG,
    MAX_RANGE_M,
    MIN_RANGE_M,
    N_BEAMS,
    SENSOR_HEIGHT_M,
    RayCaster,
    beam_elevations_deg,
    column_azimuths_rad,
)
from caelo_graph.sim.scene import KIND_INDEX, Scene
from caelo_graph.sim.synthetic import SyntheticSequence


@pytest.fixture(scope="module")
def seq() -> SyntheticSequence:
    return SyntheticSequence(frames=500, seed=0)


@pytest.fixture(scope="module")
def long_seq() -> SyntheticSequence:
    return SyntheticSequence(frames=2000, seed=1)


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))


# ------------------------------------------------------------------ determinism


def test_same_seed_same_scan_regardless_of_history() -> None:
    a = SyntheticSequence(frames=12, seed=3)
    b = SyntheticSequence(frames=12, seed=3)
    for i in range(5):
        b[i]  # generate earlier frames first in one of them
    sa, sb = a[5], b[5]
    np.testing.assert_array_equal(sa.points, sb.points)
    np.testing.assert_array_equal(sa.intensity, sb.intensity)
    np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
    assert sa.index == 5 and sa.stamp == pytest.approx(0.5)
    np.testing.assert_array_equal(a[-1].points, a[11].points)


def test_different_seeds_differ() -> None:
    a = SyntheticSequence(frames=12, seed=3)
    b = SyntheticSequence(frames=12, seed=4)
    assert not np.allclose(a.gt_poses, b.gt_poses)
    pa, pb = a[0].points, b[0].points
    assert pa.shape != pb.shape or not np.allclose(pa, pb)


# ------------------------------------------------------------------ trajectory


def test_trajectory_long_turning_and_speed_changes(seq: SyntheticSequence) -> None:
    gt = seq.gt_poses
    assert gt.shape == (500, 4, 4) and gt.dtype == np.float64
    check_se3(gt)
    np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-12)
    assert seq.path_length_m >= 300.0
    yaw = _yaw(gt)
    assert np.rad2deg(yaw.max() - yaw.min()) > 90.0
    speed = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1) * 10.0
    assert speed.min() >= 3.0 - 1e-6 and speed.max() <= 12.0 + 1e-6
    assert speed.max() - speed.min() > 3.0  # the speed does change
    # Yaw rate within what a 15 m turning radius allows at that speed (plus the smoothing).
    yaw_rate = np.abs(np.diff(yaw)) * 10.0
    assert np.all(yaw_rate <= speed / 15.0 + 1e-3)
    np.testing.assert_allclose(seq.stamps[:3], [0.0, 0.1, 0.2])


def test_gt_without_ray_casting_and_ground_level(long_seq: SyntheticSequence) -> None:
    gt = long_seq.gt_poses
    assert len(long_seq) == 2000 and gt.shape == (2000, 4, 4)
    assert long_seq.path_length_m >= 1000.0
    # The sensor stays 1.73 m above the ground plane (z = -1.73 in the world frame).
    np.testing.assert_allclose(gt[:, 2, 3], 0.0, atol=1e-9)
    # Small pitch and roll only.
    assert np.all(gt[:, 2, 2] > np.cos(np.deg2rad(2.0)))


def test_structured_surroundings_along_the_whole_drive(long_seq: SyntheticSequence) -> None:
    sc = long_seq.scene
    pos = (np.linalg.inv(long_seq.T_world_map) @ long_seq.gt_poses)[::10, :2, 3]
    bld = sc.box_center[sc.box_kind == KIND_INDEX["building"], :2]
    d_bld = np.linalg.norm(pos[:, None, :] - bld[None, :, :], axis=-1)
    assert np.all(np.sum(d_bld < 40.0, axis=1) >= 3)
    small = np.concatenate([sc.cyl_xy, sc.box_center[sc.box_kind == KIND_INDEX["car"], :2]])
    d_small = np.linalg.norm(pos[:, None, :] - small[None, :, :], axis=-1)
    assert np.all(np.sum(d_small < 30.0, axis=1) >= 5)
    # The end of the drive is furnished too.
    scan, kind = long_seq.scan_with_labels(1999)
    assert np.mean(kind > 0) > 0.05


def test_no_object_on_the_road(long_seq: SyntheticSequence) -> None:
    sc = long_seq.scene
    pos = (np.linalg.inv(long_seq.T_world_map) @ long_seq.gt_poses)[:, :2, 3]  # map frame
    # Boxes: distance from every sensor position to every footprint rectangle.
    rel = pos[:, None, :] - sc.box_center[None, :, :2]
    c, s = np.cos(sc.box_yaw), np.sin(sc.box_yaw)
    u = rel[..., 0] * c + rel[..., 1] * s
    v = -rel[..., 0] * s + rel[..., 1] * c
    du = np.maximum(np.abs(u) - sc.box_half[:, 0], 0.0)
    dv = np.maximum(np.abs(v) - sc.box_half[:, 1], 0.0)
    assert np.hypot(du, dv).min() >= 3.2
    d_cyl = np.linalg.norm(pos[:, None] - sc.cyl_xy[None], axis=-1) - sc.cyl_radius
    assert d_cyl.min() >= 3.2
    d_sph = np.linalg.norm(pos[:, None] - sc.sph_center[None, :, :2], axis=-1) - sc.sph_radius
    assert d_sph.min() >= 3.2


# ------------------------------------------------------------------ sensor model


def test_beam_geometry_and_point_counts(seq: SyntheticSequence) -> None:
    for i in (0, 250, 499):
        scan = seq[i]
        p = scan.points
        assert p.dtype == np.float64 and p.shape[1] == 3 and np.all(np.isfinite(p))
        assert scan.intensity.dtype == np.float32 and scan.intensity.shape == (len(p),)
        assert scan.intensity.min() >= 0.0 and scan.intensity.max() <= 1.0
        assert 50_000 <= len(p) <= 130_000
        r = np.linalg.norm(p, axis=1)
        assert r.min() >= MIN_RANGE_M and r.max() <= MAX_RANGE_M
    el = np.rad2deg(np.arcsin(seq[0].points[:, 2] / np.linalg.norm(seq[0].points, axis=1)))
    assert el.min() >= -24.8 - 1e-6 and el.max() <= 2.0 + 1e-6
    beams = beam_elevations_deg()
    nearest = np.abs(el[:, None] - beams[None, :]).argmin(axis=1)
    np.testing.assert_allclose(el, beams[nearest], atol=1e-6)
    assert len(np.unique(nearest)) == N_BEAMS
    az = np.arctan2(seq[0].points[:, 1], seq[0].points[:, 0])
    cols = (az + np.pi) / np.deg2rad(AZIMUTH_STEP_DEG) - 0.5
    np.testing.assert_allclose(cols, np.round(cols), atol=1e-6)
    assert len(np.unique(np.round(cols))) > 1900
    assert np.diff(column_azimuths_rad()).max() == pytest.approx(np.deg2rad(0.18))


def test_ground_exact_without_noise() -> None:
    seq = SyntheticSequence(frames=60, seed=5, range_noise_m=0.0, tilt_deg=1.0)
    scan, kind = seq.scan_with_labels(0)
    ground = scan.points[kind == KIND_INDEX["ground"]]
    assert len(ground) > 10_000
    np.testing.assert_allclose(ground[:, 2], -SENSOR_HEIGHT_M, atol=1e-9)
    # A tilted later frame: its ground points land on z = -1.73 through the ground-truth pose.
    assert np.arccos(seq.gt_poses[55][2, 2]) > np.deg2rad(0.05)
    scan, kind = seq.scan_with_labels(55)
    world = transform_points(seq.gt_poses[55], scan.points[kind == 0])
    np.testing.assert_allclose(world[:, 2], -SENSOR_HEIGHT_M, atol=1e-9)
    assert np.abs(scan.points[kind == 0, 2] + SENSOR_HEIGHT_M).max() > 1e-3


def test_range_noise_level() -> None:
    sigma = 0.05
    seq = SyntheticSequence(frames=5, seed=2, range_noise_m=sigma)
    scan, kind = seq.scan_with_labels(0)
    g = scan.points[kind == 0]
    sin_el = g[:, 2] / np.linalg.norm(g, axis=1)
    # z = -1.73 + n sin(el) with n ~ N(0, sigma): the geometry factor is rms(sin el).
    expected = sigma * np.sqrt(np.mean(sin_el**2))
    assert np.std(g[:, 2] + SENSOR_HEIGHT_M) == pytest.approx(expected, rel=0.05)


def test_reflectance_depends_on_surface(seq: SyntheticSequence) -> None:
    scan, kind = seq.scan_with_labels(0)
    ground = scan.intensity[kind == KIND_INDEX["ground"]].mean()
    building = scan.intensity[kind == KIND_INDEX["building"]].mean()
    assert building - ground > 0.1
    assert 0.005 < np.std(scan.intensity[kind == 0]) < 0.05


# ------------------------------------------------------------------ consistency with ground truth


def test_consecutive_frames_consistent_with_gt(seq: SyntheticSequence) -> None:
    for i in (40, 300):
        a, b = seq[i], seq[i + 1]
        T_i_j = relative(seq.gt_poses[i], seq.gt_poses[i + 1])
        tree = cKDTree(a.points)
        d, _ = tree.query(transform_points(T_i_j, b.points))
        assert np.median(d) < 0.1
        # Ground truth beats every small perturbation in all six degrees of freedom.
        src = b.points[:: 5]

        def cost(T: np.ndarray) -> float:
            dist, _ = tree.query(transform_points(T, src), distance_upper_bound=0.5)
            return float(np.mean(np.minimum(dist, 0.5)))

        best = cost(T_i_j)
        for axis in range(6):
            for sign in (-1.0, 1.0):
                xi = np.zeros(6)
                xi[axis] = sign * (np.deg2rad(0.5) if axis < 3 else 0.15)
                assert cost(T_i_j @ exp(xi)) > best * 1.05, (i, axis, sign)


def test_scan_matching_well_posed_in_6dof(seq: SyntheticSequence) -> None:
    """Point-to-plane information (J^T J) has no weak direction: not a corridor."""
    for i in (0, 200, 450):
        p = seq[i].points[::3]
        _, nn = cKDTree(p).query(p, k=10)
        q = p[nn] - p[nn].mean(axis=1, keepdims=True)
        _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
        n = vecs[:, :, 0]
        J = np.concatenate([np.cross(p, n), n], axis=1)
        H = J.T @ J / len(p)
        assert np.linalg.eigvalsh(H[3:, 3:]).min() > 0.02  # translation (trace is 1)
        assert np.linalg.eigvalsh(H[:3, :3]).min() > 1.0  # rotation, m^2


# ------------------------------------------------------------------ ray casting


def _scene(boxes=(), cyls=(), sphs=()) -> Scene:
    """boxes: (center, half, yaw); cyls: (xy, radius, z0, z1); sphs: (center, radius)."""
    def f(rows, k: int, shape: tuple[int, ...]) -> np.ndarray:
        return np.array([r[k] for r in rows], dtype=float).reshape(-1, *shape)

    return Scene(
        box_center=f(boxes, 0, (3,)), box_half=f(boxes, 1, (3,)), box_yaw=f(boxes, 2, ()),
        box_kind=np.ones(len(boxes), dtype=np.int64), box_reflectance=np.full(len(boxes), 0.5),
        cyl_xy=f(cyls, 0, (2,)), cyl_radius=f(cyls, 1, ()),
        cyl_z=np.array([[r[2], r[3]] for r in cyls], dtype=float).reshape(-1, 2),
        cyl_kind=np.full(len(cyls), 4, dtype=np.int64), cyl_reflectance=np.full(len(cyls), 0.6),
        sph_center=f(sphs, 0, (3,)), sph_radius=f(sphs, 1, ()),
        sph_kind=np.full(len(sphs), 7, dtype=np.int64), sph_reflectance=np.full(len(sphs), 0.3),
    )


def test_primitives_known_answers() -> None:
    T = np.eye(4)
    T[2, 3] = SENSOR_HEIGHT_M
    el = np.deg2rad(beam_elevations_deg())
    az = column_azimuths_rad()
    b = int(np.abs(el).argmin())  # the beam nearest the horizon
    k_front, k_left, k_back = (int(np.abs(az - a).argmin()) for a in (0.0, np.pi / 2, -3.13))

    def d(k: int) -> np.ndarray:
        ce = np.cos(el[b])
        return np.array([ce * np.cos(az[k]), ce * np.sin(az[k]), np.sin(el[b])])

    # A box whose near face is x = 10, the same box rotated by 90 degrees (half extents swapped).
    for yaw, half in ((0.0, (1.0, 2.0, 1.5)), (np.pi / 2, (2.0, 1.0, 1.5))):
        t, sid = RayCaster(_scene(boxes=[((11.0, 0.0, 1.5), half, yaw)])).cast(T)
        assert t[b, k_front] == pytest.approx(10.0 / d(k_front)[0], abs=1e-9)
        assert sid[b, k_front] == 1
    # A cylinder of radius 0.5 at y = 8; a sphere of radius 1 at x = -12 (ray through the centre).
    caster = RayCaster(_scene(cyls=[((0.0, 8.0), 0.5, 0.0, 5.0)],
                              sphs=[((-12.0, 0.0, SENSOR_HEIGHT_M), 1.0)]))
    t, sid = caster.cast(T)
    kind = caster.surface_kind[sid]
    dl = d(k_left)
    ex, ey = 0.0, -8.0  # sensor relative to the axis
    a2, b2 = dl[0] ** 2 + dl[1] ** 2, dl[0] * ex + dl[1] * ey
    t_cyl = (-b2 - np.sqrt(b2**2 - a2 * (ex**2 + ey**2 - 0.25))) / a2
    assert t[b, k_left] == pytest.approx(t_cyl, abs=1e-9) and kind[b, k_left] == 4
    db = d(k_back)
    c = np.array([-12.0, 0.0, 0.0])
    t_sph = db @ c - np.sqrt((db @ c) ** 2 - (c @ c - 1.0))
    assert t[b, k_back] == pytest.approx(t_sph, abs=1e-9) and kind[b, k_back] == 7
    # The ground for a downward beam, and nothing for an upward one that misses everything.
    assert t[0, k_front] == pytest.approx(SENSOR_HEIGHT_M / np.sin(-el[0]), abs=1e-9)
    assert sid[0, k_front] == 0 and np.isinf(t[-1, k_front])


def test_angular_culling_matches_brute_force() -> None:
    seq = SyntheticSequence(frames=80, seed=7, tilt_deg=2.0)
    T = np.linalg.inv(seq.T_world_map) @ seq.gt_poses[77]
    t_fast, id_fast = seq._caster.cast(T)
    t_ref, id_ref = seq._caster.cast(T, cull=False)
    np.testing.assert_array_equal(t_fast, t_ref)
    np.testing.assert_array_equal(id_fast, id_ref)
    assert np.mean(id_ref > 0) > 0.05


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "kwargs", [{"frames": 0}, {"frames": 2.5}, {"seed": -1}, {"range_noise_m": -0.1},
               {"range_noise_m": float("nan")}],
)
def test_bad_arguments_raise_config_error(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        SyntheticSequence(**kwargs)


def test_index_out_of_range() -> None:
    s = SyntheticSequence(frames=3, seed=0)
    with pytest.raises(IndexError):
        s[3]
    with pytest.raises(IndexError):
        s[-4]
    with pytest.raises(TypeError):
        s[1.0]  # type: ignore[index]
    assert s.name == "synthetic"


# ------------------------------------------------------------------ construction cost


class _BruteLaidRoad:
    """Test oracle: the keep-away score as build_path computed it before the grid (O(L) a query)."""

    def __init__(self) -> None:
        self.laid = np.zeros((0, 2))

    def extend(self, pts: np.ndarray) -> None:
        self.laid = np.concatenate([self.laid, pts])

    def near_fraction(self, pts: np.ndarray) -> float:
        old = self.laid[: max(len(self.laid) - 40, 0)]
        if not len(old):
            return 0.0
        d2 = np.min(np.sum((pts[::2, None, :] - old[None, ::2, :]) ** 2, -1), axis=1)
        return float(np.mean(d2 < 30.0**2))


def test_laid_road_grid_matches_brute_force() -> None:
    from caelo_graph.sim.routes import _LaidRoad

    rng = np.random.default_rng(5)
    fast, slow = _LaidRoad(), _BruteLaidRoad()
    assert fast.near_fraction(rng.uniform(0, 10, (9, 2))) == 0.0
    for _ in range(60):
        # Random walks that keep crossing each other, some pieces with an odd sample count.
        piece = np.cumsum(rng.normal(0.0, 1.0, (int(rng.integers(1, 90)), 2)), axis=0)
        piece += rng.uniform(-150.0, 150.0, 2)
        query = piece + rng.normal(0.0, 20.0, 2)
        assert fast.near_fraction(query) == slow.near_fraction(query)
        fast.extend(piece)
        slow.extend(piece)


def test_build_path_and_sequence_unchanged_by_the_grid(monkeypatch: pytest.MonkeyPatch) -> None:
    """The grid gives the same drive as the old quadratic scan, to the bit (frames=100, seed=0)."""
    import caelo_graph.sim.routes as routes

    fast = SyntheticSequence(frames=100, seed=0)
    long_fast = routes.build_path(np.random.default_rng(2), 4000.0)
    monkeypatch.setattr(routes, "_LaidRoad", _BruteLaidRoad)
    slow = SyntheticSequence(frames=100, seed=0)
    long_slow = routes.build_path(np.random.default_rng(2), 4000.0)
    np.testing.assert_array_equal(long_fast.xy, long_slow.xy)
    np.testing.assert_array_equal(fast.gt_poses, slow.gt_poses)
    for name in Scene.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(fast.scene, name), getattr(slow.scene, name))
    for i in (0, 37, 99):
        a, b = fast[i], slow[i]
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.intensity, b.intensity)
    # Figures of the implementation before the grid (frames=100, seed=0).
    np.testing.assert_allclose(fast.gt_poses[99, :3, 3], [57.36812791804364, -25.599999309629418, 0.0],
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.gt_poses[37, :3, 3], [35.0291551603248, -0.5225640673746733, 0.0],
                               rtol=0, atol=1e-9)
    assert fast.scene.box_center.shape == (111, 3) and fast.scene.cyl_xy.shape == (79, 2)
    scan = fast[37]
    assert scan.points.shape == (125052, 3)
    np.testing.assert_allclose(scan.points.sum(axis=0),
                               [-11671.43586662768, 29665.20816142394, -168083.80095638635], rtol=1e-12)


# -- motion-distorted drives (synthetic.sweep_s, synthetic.speed_mps) ---------------------------
@pytest.fixture(scope="module")
def swept() -> tuple[SyntheticSequence, SyntheticSequence]:
    """The same fast drive (20 m/s), its scans taken over a 0.1 s turn and in one instant."""
    kw = dict(frames=40, seed=4, range_noise_m=0.0, speed_mps=20.0)
    return SyntheticSequence(sweep_s=0.1, **kw), SyntheticSequence(**kw)


def test_instantaneous_drive_has_no_time_and_is_compensated() -> None:
    seq = SyntheticSequence(frames=3, seed=1)
    assert seq.motion_compensated and seq[1].time is None


def test_speed_mps_sets_the_speed_through_the_curves(swept) -> None:
    d, u = swept
    step = np.linalg.norm(np.diff(u.gt_poses[:, :3, 3], axis=0), axis=1) * 10.0
    assert 17.0 < step.min() and step.max() < 23.0  # 20 m/s +- 15 %
    np.testing.assert_array_equal(d.gt_poses, u.gt_poses)  # the sweep changes the scans only


def test_swept_scan_times_and_deskew_with_the_true_motion(swept) -> None:
    """Each point carries its column group's time; deskewed to mid-scan with the true step the
    scan matches the instantaneous one taken at the same (mid-scan) pose, the raw one does not."""
    from caelo_graph.frontend.deskew import deskew_points

    d, u = swept
    assert not d.motion_compensated
    yaw_rate = [abs(np.arctan2(r[1, 0], r[0, 0])) for r in (relative(d.gt_poses[i - 1], d.gt_poses[i])[:3, :3]
                                                             for i in range(1, 40))]
    i = 1 + int(np.argmax(yaw_rate))  # the sharpest turn
    scan, still = d[i], u[i]
    assert scan.time is not None and scan.time.dtype == np.float32
    np.testing.assert_allclose(np.unique(scan.time), (np.arange(10) + 0.5) / 100, atol=1e-7)
    T = relative(d.gt_poses[i - 1], d.gt_poses[i])
    fixed = deskew_points(scan.points, scan.time, T, 0.1, t_ref=0.05)
    tree = cKDTree(still.points)
    above = scan.points[:, 2] > -1.2  # off the ground, which hides a shift along itself
    raw_err = np.percentile(tree.query(scan.points[above])[0], 90)
    fixed_err = np.percentile(tree.query(fixed[above])[0], 90)
    assert raw_err > 0.3 and fixed_err < 0.2 * raw_err, (raw_err, fixed_err)


def test_pcd_tree_of_a_swept_drive_reads_back_with_its_time(tmp_path, swept) -> None:
    from caelo_graph.io.kitti import KittiSequence
    from caelo_graph.io.kitti_export import write_kitti_sequence

    d, _ = swept
    short = [d[k] for k in range(3)]

    class Three:
        gt_poses = d.gt_poses[:3]
        stamps = d.stamps[:3]

        def __len__(self) -> int:
            return 3

        def __getitem__(self, k: int):
            return short[k]

    write_kitti_sequence(Three(), tmp_path, "93", info={"sweep_s": 0.1}, fmt="pcd")
    assert sorted(p.name for p in (tmp_path / "sequences/93/velodyne").iterdir()) == [
        "000000.pcd", "000001.pcd", "000002.pcd"]
    seq = KittiSequence(tmp_path, "93")
    assert not seq.motion_compensated and seq.vertical_correction_deg == 0.0
    for k in range(3):
        got = seq[k]
        np.testing.assert_allclose(got.points, short[k].points.astype(np.float32), atol=0)
        np.testing.assert_array_equal(got.time, short[k].time)
    np.testing.assert_allclose(seq.gt_poses, d.gt_poses[:3], atol=1e-9)
