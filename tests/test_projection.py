"""Spherical ring projection (eq. 1-2): known answers, last-wins, the crop, a real scan."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph.config import ProjectionConfig
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.frontend.compiled import select
from caelo_graph.frontend.projection import (
    cae_input,
    cae_inputs,
    horizontal_step_deg,
    pixel_of,
    project_scan,
    vertical_step_deg,
)

CFG = ProjectionConfig()


def point_at(
    row: float, col: float, rng_m: float = 20.0, cfg: ProjectionConfig = CFG
) -> np.ndarray:
    """The LiDAR-frame point at the centre of ring pixel (row, col): elevation, then azimuth."""
    el = np.deg2rad(cfg.fov_up_deg - row * vertical_step_deg(cfg))
    az = np.pi - (col + 0.5) * np.deg2rad(horizontal_step_deg(cfg))
    return rng_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def test_steps_match_the_hdl64e_geometry():
    assert vertical_step_deg(CFG) == pytest.approx((2 + 24.8) / 63)
    assert horizontal_step_deg(CFG) == pytest.approx(0.2)
    ring = project_scan(np.zeros((0, 3)))
    assert ring.xyz.shape == (69, 1800, 3) and ring.xyz.dtype == np.float32
    assert ring.mask.shape == (69, 1800) and ring.mask.dtype == bool and not ring.mask.any()
    assert ring.point_index.dtype == np.int64 and (ring.point_index == -1).all()


def test_points_at_pixel_centres_land_on_their_pixel():
    rng = np.random.default_rng(0)
    rows = rng.integers(0, 69, 300)
    cols = rng.integers(0, 1800, 300)
    # Include the corners: first/last beam, the safety rows, first/last column.
    rows = np.concatenate([rows, [0, 63, 64, 68, 0, 68]])
    cols = np.concatenate([cols, [0, 1799, 5, 7, 1799, 0]])
    pix = np.unique(rows * 1800 + cols)
    rows, cols = np.divmod(pix, 1800)
    pts = np.stack([point_at(r, c, 5 + 70 * rng.random()) for r, c in zip(rows, cols)])
    ring = project_scan(pts)
    assert ring.mask.sum() == len(pts)
    np.testing.assert_array_equal(ring.point_index[rows, cols], np.arange(len(pts)))
    np.testing.assert_allclose(ring.xyz[rows, cols], pts, rtol=1e-6, atol=1e-5)


def test_column_convention_forward_is_mid_image():
    # Forward (+x) at 0 deg elevation: column 900; left (+y) 450; right (-y) 1350; behind ~0 / 1799.
    pts = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0], [-10.0, 1e-9, 0], [-10.0, -1e-9, 0]])
    row, col, keep = pixel_of(pts)
    assert keep.all()
    np.testing.assert_array_equal(col, [900, 450, 1350, 0, 1799])
    # Elevation 0 is round(2 / 0.4254) = row 5 (4.70 steps below +2 deg).
    assert (row == round(2.0 / vertical_step_deg(CFG))).all() and row[0] == 5


def test_rows_run_from_plus_2_down_to_minus_24_8_then_safety_rows():
    dv = vertical_step_deg(CFG)
    el = np.array([2.0, 2.0 + 0.49 * dv, -24.8, -24.8 - dv, -24.8 - 5 * dv, -24.8 - 5.49 * dv])
    pts = np.stack([np.cos(np.deg2rad(el)), np.zeros_like(el), np.sin(np.deg2rad(el))], axis=1) * 15
    row, _, keep = pixel_of(pts)
    assert keep.all()
    np.testing.assert_array_equal(row, [0, 0, 63, 64, 68, 68])


def test_points_outside_the_rows_are_dropped_or_clamped():
    dv = vertical_step_deg(CFG)
    el = np.deg2rad([2.0 + 0.6 * dv, 4.0, -24.8 - 5.6 * dv, -40.0])
    pts = np.stack([np.cos(el), np.zeros_like(el), np.sin(el)], axis=1) * 15
    ring = project_scan(pts)
    assert not ring.mask.any()
    clamped = project_scan(pts[:2], above_fov="clamp")
    # Both go to row 0, column 900; the last one wins.
    assert clamped.mask.sum() == 1 and clamped.point_index[0, 900] == 1
    with pytest.raises(ConfigError):
        project_scan(pts, above_fov="wrap")  # type: ignore[arg-type]


def test_origin_and_non_finite_points_are_dropped():
    pts = np.array([[0.0, 0, 0], [np.nan, 1, 1], [np.inf, 0, 0], [1, 2, np.inf], [10.0, 0, 0]])
    ring = project_scan(pts)
    assert ring.mask.sum() == 1 and ring.point_index[5, 900] == 4
    assert np.isfinite(ring.xyz).all()


def test_bad_shapes_raise_geometry_error():
    with pytest.raises(GeometryError, match="shape"):
        project_scan(np.zeros((10, 4)))
    with pytest.raises(GeometryError):
        project_scan(np.zeros(3))


def test_last_point_in_a_pixel_wins():
    # Two points in one pixel: the later one wins, whichever is nearer.
    a, b = point_at(10, 100, 30.0), point_at(10.2, 100, 12.0)
    ring = project_scan(np.stack([a, b]))
    assert ring.mask.sum() == 1 and ring.point_index[10, 100] == 1
    np.testing.assert_allclose(ring.xyz[10, 100], b, rtol=1e-6)
    ring = project_scan(np.stack([b, a]))
    assert ring.point_index[10, 100] == 1
    np.testing.assert_allclose(ring.xyz[10, 100], a, rtol=1e-6)


def test_last_wins_with_many_duplicates_against_a_loop():
    rng = np.random.default_rng(1)
    cells = rng.integers(0, 69 * 1800, 40)
    pick = rng.integers(0, len(cells), 3000)  # ~75 points per pixel, shuffled order
    rows, cols = np.divmod(cells[pick], 1800)
    jitter = rng.uniform(-0.4, 0.4, (2, len(pick)))
    pts = np.stack(
        [
            point_at(r + dr, c + dc * 1.2, 5 + 50 * rng.random())
            for r, c, dr, dc in zip(rows, cols, *jitter)
        ]
    )
    ring = project_scan(pts)
    expected: dict[tuple[int, int], int] = {}
    for i, (r, c) in enumerate(zip(rows, cols)):
        expected[(int(r), int(c))] = i  # the loop's last write is the highest index
    assert ring.mask.sum() == len(expected)
    for (r, c), i in expected.items():
        assert ring.point_index[r, c] == i
    np.testing.assert_allclose(ring.xyz[ring.mask], pts[ring.point_index[ring.mask]], rtol=1e-6)


def test_cae_input_is_the_channels_first_crop():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(5000, 3)) * [20, 20, 2]
    ring = project_scan(pts)
    x = cae_input(ring)
    assert x.shape == (3, 64, 1792) and x.dtype == np.float32 and x.flags.c_contiguous
    for c in range(3):
        np.testing.assert_array_equal(x[c], ring.xyz[:64, :1792, c])
    batch = cae_inputs([ring, project_scan(pts[:100])])
    assert batch.shape == (2, 3, 64, 1792)
    np.testing.assert_array_equal(batch[0], x)
    assert cae_inputs([]).shape == (0, 3, 64, 1792)


def test_real_scan_is_self_consistent(sample_scan):
    """A real KITTI scan (the bundled sample's first, KITTI 00 frame 16, as KITTI ships it)."""
    pts = np.asarray(sample_scan.points)
    ring = project_scan(pts)
    row, col, keep = pixel_of(pts)
    flat = row[keep] * 1800 + col[keep]
    # One valid pixel per distinct pixel of the kept points, and each holds the last of them.
    assert ring.mask.sum() == len(np.unique(flat))
    ids = np.flatnonzero(keep)
    order = np.lexsort((ids, flat))  # by pixel, then by point index
    fs, ids = flat[order], ids[order]
    is_last = np.r_[fs[1:] != fs[:-1], True]
    last = np.full(69 * 1800, -1)
    last[fs[is_last]] = ids[is_last]
    np.testing.assert_array_equal(ring.point_index.reshape(-1), last)
    np.testing.assert_allclose(ring.xyz[ring.mask], pts[ring.point_index[ring.mask]], atol=1e-5)
    # The 64 beam rows hold almost all of the scan; the safety rows little.
    assert ring.mask[:64].sum() > 0.95 * ring.mask.sum()
    assert keep.mean() > 0.95


# -- per-point ring ids (Scan.ring) ----------------------------------------------------------------
def _rings_equal(a, b) -> bool:
    return (np.array_equal(a.point_index, b.point_index) and np.array_equal(a.mask, b.mask)
            and np.array_equal(a.xyz, b.xyz))


def _beams(elev_deg: np.ndarray, cols: int = 1800, noise_deg: float = 0.0, seed: int = 0) -> tuple:
    """One full sweep per beam at ``elev_deg`` (one point a column, 20-40 m, elevation noise):
    (points (B * cols, 3), beam index (B * cols,))."""
    rng = np.random.default_rng(seed)
    beam = np.repeat(np.arange(len(elev_deg)), cols)
    az = np.pi - (np.tile(np.arange(cols), len(elev_deg)) + 0.5) * 2 * np.pi / cols
    el = np.deg2rad(elev_deg[beam] + rng.uniform(-noise_deg, noise_deg, len(beam)))
    r = rng.uniform(20, 40, len(beam))
    pts = r[:, None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    return pts, beam


@pytest.fixture()
def fresh_ring_warnings(monkeypatch: pytest.MonkeyPatch) -> None:
    import caelo_graph.frontend.projection as projection

    monkeypatch.setattr(projection, "_RING_WARNED", set())


@pytest.mark.parametrize("use_numba", [False, True])
def test_ring_that_agrees_with_elevation_gives_the_same_ring(sample_scan, use_numba: bool) -> None:
    """A real scan whose ring ids are its eq. 1 rows, numbered out of elevation order (as HDL-64E
    drivers do): the ring image is the one without the ids, bit for bit."""
    pts = np.asarray(sample_scan.points)
    row, _, keep = pixel_of(pts)
    inside = keep & (row < 64)  # points with a beam row (no safety rows, none above the top)
    pts, row = pts[inside], row[inside]
    ids = np.random.default_rng(3).permutation(64)[row].astype(np.int32)
    plain = project_scan(pts, kernels=select(use_numba).kernels())
    assert _rings_equal(project_scan(pts, kernels=select(use_numba).kernels(), ring=ids), plain)
    # without a few beams (no returns: open sky), the others keep their rows
    some = ~np.isin(row, [0, 1, 2, 40])
    assert _rings_equal(project_scan(pts[some], kernels=select(use_numba).kernels(), ring=ids[some]),
                        project_scan(pts[some], kernels=select(use_numba).kernels()))


@pytest.mark.parametrize("use_numba", [False, True])
def test_ring_gives_each_beam_its_row_where_elevation_is_ambiguous(use_numba: bool) -> None:
    """Beams at the row centres with +-0.7 row of elevation noise: neighbours overlap in elevation,
    so eq. 1 puts points of one beam into the next row; the ring ids put every point in its beam's
    row (ids numbered against elevation order: id 63 is the top beam)."""
    dv = vertical_step_deg(CFG)
    pts, beam = _beams(CFG.fov_up_deg - np.arange(64) * dv, noise_deg=0.7 * dv)
    ids = (63 - beam).astype(np.uint16)
    plain = project_scan(pts, kernels=select(use_numba).kernels())
    mixed = plain.mask & (beam[plain.point_index] != np.arange(69)[:, None])
    assert mixed.sum() > 10_000  # eq. 1 alone mixes the beams
    ring = project_scan(pts, kernels=select(use_numba).kernels(), ring=ids)
    assert ring.mask[:64].all() and not ring.mask[64:].any()
    np.testing.assert_array_equal(beam[ring.point_index[:64]], np.repeat(np.arange(64)[:, None], 1800, axis=1))
    np.testing.assert_array_equal(ring.xyz[:64], pts[ring.point_index[:64]].astype(np.float32))


def test_ring_rows_follow_elevation_on_uneven_beams() -> None:
    """HDL-64E-like uneven beams (upper block 1/3 deg apart, lower block 1/2 deg, two beams 0.01 deg
    apart at the junction), ids interleaved as HDL-64E drivers number them: row k holds the k-th
    beam from the top, where eq. 1 leaves rows empty and merges beams."""
    upper = 2.0 - np.arange(32) / 3
    lower = upper[-1] - 0.01 - np.arange(32) / 2
    pts, beam = _beams(np.concatenate([upper, lower]), cols=900, seed=1)
    ids = np.where(beam < 32, 2 * beam, 2 * (beam - 32) + 1).astype(np.int32)
    plain = project_scan(pts)
    assert not plain.mask[:64].all(axis=1).all()  # eq. 1: rows without a full sweep
    ring = project_scan(pts, ring=ids)
    assert ring.mask[:64].sum() == len(pts)  # every point has its own pixel: beam row x column
    rows, cols = np.nonzero(ring.mask)
    np.testing.assert_array_equal(beam[ring.point_index[rows, cols]], rows)


def test_ring_ids_that_do_not_fit_fall_back_to_elevation(fresh_ring_warnings, caplog) -> None:
    dv = vertical_step_deg(CFG)
    pts, beam = _beams(CFG.fov_up_deg - np.arange(64) * dv, cols=90)
    plain = project_scan(pts)
    with caplog.at_level("WARNING", logger="caelo_graph.frontend.projection"):
        for use in (False, True):  # ids of a 128-beam sensor in a 64-beam ring
            assert _rings_equal(project_scan(pts, kernels=select(use).kernels(), ring=beam * 2), plain)
        assert _rings_equal(project_scan(pts, ring=beam[:10]), plain)  # wrong length
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 2  # once per kind
    assert "ring ids 0..126 are outside 0..63" in warned[0] and "elevation" in warned[0]
    assert "does not fit 5760 points" in warned[1]
    # ids of dropped points (origin, non-finite) do not count
    bad = np.concatenate([pts, [[0.0, 0.0, 0.0], [np.nan, 1.0, 1.0]]])
    ids = np.concatenate([63 - beam, [999, -5]])
    ring = project_scan(bad, ring=ids)
    assert ring.mask[:64].sum() == len(pts) and not ring.mask[64:].any()
