"""Detection (eq. 3-5) and EIPs (section 4.3): known answers on hand-built maps, and real KITTI
scans (the bundled sample) through a CAE2D with seeded random weights."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from caelo_graph.frontend import detection
from caelo_graph.config import DetectionConfig, ProjectionConfig
from caelo_graph.frontend.detection import (
    SKIPPED,
    Detector,
    compute_response,
    detect,
    detect_batch,
    extended_interest_points,
    score_map,
    select_keypoints,
)
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.loading import load_cae2d, save_weights
from caelo_graph.frontend.projection import cae_inputs, pixel_of, project_scan
from caelo_graph.types import Keypoints, Scan, SphericalRing
from oracles.detection import score_loop

CFG = DetectionConfig()
PCFG = ProjectionConfig()


# --------------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dev_scans(sample_scans: list[Scan]) -> list[Scan]:
    """The bundled sample's 20 real scans (KITTI 00 frames 16-35, as KITTI ships them; conftest)."""
    return sample_scans


def seeded_model(seed: int = 0) -> CAE2D:
    torch.manual_seed(seed)
    return CAE2D().eval()


@pytest.fixture(scope="module")
def model() -> CAE2D:
    return seeded_model(0)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# --------------------------------------------------------------------------------------------------
# score map (eq. 4)
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("h, border", [(1, 8), (1, 0), (2, 3)])
def test_score_map_matches_a_pixel_loop(h: int, border: int):
    rng = np.random.default_rng(h * 10 + border)
    resp = rng.random((30, 40, 8)).astype(np.float32)
    resp[rng.random((30, 40)) < 0.2] = 0.0  # some dead (all-zero) responses, as ReLU gives
    mask = rng.random((30, 40)) < 0.7
    cfg = dataclasses.replace(CFG, window_half=h, border=border)
    got = score_map(resp, mask, cfg)
    want = score_loop(resp, mask, cfg)
    assert got.dtype == np.float32 and got.shape == (30, 40)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-5, atol=1e-6)
    assert np.isfinite(got).sum() > 50


def test_score_map_known_answers():
    resp = np.zeros((30, 30, 8), dtype=np.float32)
    mask = np.ones((30, 30), dtype=bool)
    resp[15, 15, 0] = 3.0  # unique: nearest valid neighbour response is 0 -> 3
    resp[15, 16, 0] = 2.9  # ... but this one is invalid, so it is ignored
    mask[15, 16] = False
    resp[10, 12, 1] = 4.0  # unique, and its nearest neighbour differs by 1
    resp[10, 13, 1] = 3.0
    resp[3, 3, 2] = 7.0  # unique but inside the 8-pixel border
    resp[19, 10, 3] = 2.0  # unique, but only 4 valid neighbours -> skipped
    mask[18, 9:12] = False
    mask[19, 9] = False
    s = score_map(resp, mask, CFG)
    assert s[15, 15] == pytest.approx(3.0)
    assert s[10, 12] == pytest.approx(1.0)
    assert s[10, 13] == pytest.approx(1.0)  # min(|3-4|, |3-0|)
    assert s[14, 14] == 0.0  # a zero response beside zero responses
    assert s[3, 3] == SKIPPED
    assert s[19, 10] == SKIPPED
    assert s[15, 16] == SKIPPED  # invalid pixel
    assert (s[:8] == SKIPPED).all() and (s[-8:] == SKIPPED).all()
    assert (s[:, :8] == SKIPPED).all() and (s[:, -8:] == SKIPPED).all()
    assert np.isfinite(s[8:-8, 8:-8]).sum() == 14 * 14 - 6  # 5 invalid pixels, 1 skipped
    # Five valid neighbours is enough.
    mask[18, 10] = True
    assert score_map(resp, mask, CFG)[19, 10] == pytest.approx(2.0)


def test_score_map_of_an_empty_mask_is_all_skipped():
    s = score_map(np.zeros((64, 1792, 8), np.float32), np.zeros((64, 1792), bool), CFG)
    assert (s == SKIPPED).all()


# --------------------------------------------------------------------------------------------------
# selection (eq. 5) and EIPs on a hand-built ring
# --------------------------------------------------------------------------------------------------
def synthetic_ring(H: int = 40, W: int = 60, range_m: float = 20.0) -> SphericalRing:
    rr, cc = np.mgrid[:H, :W]
    xyz = np.stack([np.full((H, W), range_m), cc * 0.01, rr * 0.01], axis=2).astype(np.float32)
    return SphericalRing(
        xyz=xyz, mask=np.ones((H, W), bool), point_index=(rr * W + cc).astype(np.int64)
    )


def test_select_keypoints_threshold_range_count_and_ties():
    ring = synthetic_ring()
    xyz = ring.xyz.copy()
    xyz[20, 30] = [5.0, 0, 0]  # nearer than 10 m
    ring = dataclasses.replace(ring, xyz=xyz)
    score = np.full((40, 60), 0.1, np.float32)  # below delta
    score[20, 30] = 9.0  # best score but too near
    score[10, 10] = 0.2  # exactly delta: kept
    score[30, 50] = 0.5
    score[12, 40] = score[12, 41] = score[25, 5] = 0.7  # ties: raster order
    kps = select_keypoints(score, ring, dataclasses.replace(CFG, max_keypoints=4))
    np.testing.assert_array_equal(kps.pixel, [[12, 40], [12, 41], [25, 5], [30, 50]])
    np.testing.assert_allclose(kps.score, [0.7, 0.7, 0.7, 0.5])
    assert (
        kps.xyz.dtype == np.float64
        and kps.pixel.dtype == np.int64
        and kps.score.dtype == np.float32
    )
    np.testing.assert_allclose(kps.xyz[0], ring.xyz[12, 40])
    # Ties at the cut: the earlier pixels in raster order win.
    kps = select_keypoints(score, ring, dataclasses.replace(CFG, max_keypoints=2))
    np.testing.assert_array_equal(kps.pixel, [[12, 40], [12, 41]])


def test_select_keypoints_warns_with_few_candidates(caplog):
    ring = synthetic_ring()
    score = np.full((40, 60), SKIPPED, np.float32)
    score[15, 15], score[16, 17] = 1.0, 2.0
    with caplog.at_level(logging.WARNING, logger="caelo_graph.frontend.detection"):
        kps = select_keypoints(score, ring, CFG)
    assert len(kps) == 2 and kps.pixel.tolist() == [[16, 17], [15, 15]]
    assert any("fewer than 1024" in r.getMessage() for r in caplog.records)


def test_eips_are_shared_once_with_the_first_keypoint():
    ring = synthetic_ring()
    mask = ring.mask.copy()
    mask[20, 22] = False
    ring = dataclasses.replace(ring, mask=mask)
    kps = Keypoints(
        xyz=np.zeros((3, 3)),
        pixel=np.array([[20, 20], [20, 25], [2, 58]]),
        score=np.array([3.0, 2.0, 1.0], np.float32),
    )
    eips = extended_interest_points(kps, ring, CFG)
    owner = {}
    for r in range(40):
        for c in range(60):
            if not mask[r, c]:
                continue
            for k, (kr, kc) in enumerate(kps.pixel):
                if abs(r - kr) <= 7 and abs(c - kc) <= 7:
                    owner[(r, c)] = k
                    break
    got_pix = [tuple(p) for p in np.round(eips.xyz[:, 1:] / 0.01).astype(int)[:, ::-1]]
    assert len(got_pix) == len(set(got_pix)) == len(owner)
    assert {p: int(k) for p, k in zip(got_pix, eips.keypoint)} == owner
    assert (np.diff(eips.keypoint) >= 0).all()
    # Counts: 15x15 - 1 invalid; the second window loses the 15 x 10 overlap; the third is clipped.
    np.testing.assert_array_equal(np.bincount(eips.keypoint), [224, 15 * 5, 10 * 9])
    empty = extended_interest_points(
        Keypoints(np.zeros((0, 3)), np.zeros((0, 2), np.int64), np.zeros(0, np.float32)), ring, CFG
    )
    assert empty.xyz.shape == (0, 3) and empty.keypoint.shape == (0,)


# --------------------------------------------------------------------------------------------------
# real scans through the CNN
# --------------------------------------------------------------------------------------------------
def test_compute_response_shape_and_values(model, dev_scans):
    rings = [project_scan(s.points) for s in dev_scans[:2]]
    x = cae_inputs(rings)
    r = compute_response(model, x, batch_size=1)
    assert r.shape == (2, 64, 1792, 8) and r.dtype == np.float32 and r.flags.c_contiguous
    with torch.no_grad():
        want = model.response(torch.from_numpy(x[1:2]))[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(r[1], want, rtol=1e-5, atol=1e-5)
    assert (r >= 0).all()


def check_detection(scan: Scan, kps: Keypoints, eips, model: CAE2D) -> None:
    """The detector's contract (eq. 3-5: count, border, range, neighbours), against an independent count of the candidates."""
    ring = project_scan(scan.points)
    score = score_map(compute_response(model, cae_inputs([ring]))[0], ring.mask[:64, :1792], CFG)
    rng = np.linalg.norm(ring.xyz[:64, :1792], axis=2)
    cand = ring.mask[:64, :1792] & (score >= 0.2) & (rng >= 10.0)
    n = int(cand.sum())
    assert len(kps) == min(1024, n)
    flat = kps.pixel[:, 0] * 1792 + kps.pixel[:, 1]
    assert len(np.unique(flat)) == len(kps)
    assert cand[kps.pixel[:, 0], kps.pixel[:, 1]].all()
    assert (np.linalg.norm(kps.xyz, axis=1) >= 10.0).all()
    assert (kps.score >= 0.2).all() and (np.diff(kps.score) <= 0).all()
    np.testing.assert_allclose(kps.score, score[kps.pixel[:, 0], kps.pixel[:, 1]])
    # The highest scores were taken: no left-out candidate beats the lowest kept one.
    left = cand.copy()
    left[kps.pixel[:, 0], kps.pixel[:, 1]] = False
    if left.any():
        assert score[left].max() <= kps.score.min()
    # The keypoints are the scan's own points at those pixels.
    np.testing.assert_array_equal(
        kps.xyz, scan.points[ring.point_index[kps.pixel[:, 0], kps.pixel[:, 1]]]
    )
    # EIPs: valid pixels of the 15x15 window of their keypoint, each pixel once.
    r, c, keep = pixel_of(eips.xyz)
    assert keep.all() and ring.mask[r, c].all()
    np.testing.assert_array_equal(eips.xyz, scan.points[ring.point_index[r, c]])
    kp_pix = kps.pixel[eips.keypoint]
    assert (np.abs(r - kp_pix[:, 0]) <= 7).all() and (np.abs(c - kp_pix[:, 1]) <= 7).all()
    assert len(np.unique(r * 1800 + c)) == len(eips.xyz)
    eip_flat = set((r * 1800 + c).tolist())
    assert all(int(a) * 1800 + int(b) in eip_flat for a, b in kps.pixel)


def test_every_sample_scan_meets_the_acceptance_checks(model, dev_scans):
    det = Detector(model, batch_size=4)
    results = det.detect_batch(dev_scans)
    assert len(results) == len(dev_scans)
    for i, (scan, (kps, eips)) in enumerate(zip(dev_scans, results)):
        # Cheap checks on every scan; the full ones (a second CNN pass) on every 4th scan.
        assert len(kps) <= 1024 and len(np.unique(kps.pixel[:, 0] * 1792 + kps.pixel[:, 1])) == len(
            kps
        )
        assert (np.linalg.norm(kps.xyz, axis=1) >= 10.0).all()
        assert (kps.score >= 0.2).all() and (np.diff(kps.score) <= 0).all()
        assert len(eips.xyz) >= len(kps) and (np.diff(eips.keypoint) >= 0).all()
        if i % 4 == 0:
            check_detection(scan, kps, eips, model)
    assert sum(len(k) == 1024 for k, _ in results) > len(results) // 2


def test_same_scan_gives_identical_outputs(dev_scans):
    scan = dev_scans[3]
    a = Detector(seeded_model(7)).detect(scan)
    b = Detector(seeded_model(7)).detect(scan)
    c = Detector(seeded_model(7)).detect_batch([dev_scans[4], scan])[1]
    for x in (b, c):
        for f in ("xyz", "pixel", "score"):
            np.testing.assert_array_equal(getattr(a[0], f), getattr(x[0], f))
        np.testing.assert_array_equal(a[1].xyz, x[1].xyz)
        np.testing.assert_array_equal(a[1].keypoint, x[1].keypoint)
    other = Detector(seeded_model(8)).detect(scan)[0]
    assert not np.array_equal(other.pixel, a[0].pixel)


def test_detect_ring_equals_detect(model, dev_scans):
    scan = dev_scans[10]
    det = Detector(model)
    kps, eips = det.detect(scan)
    kr, er = det.detect_ring(project_scan(scan.points), scan.points)
    np.testing.assert_array_equal(kps.pixel, kr.pixel)
    np.testing.assert_array_equal(eips.xyz, er.xyz)
    # Without the points, xyz comes from the ring (float32).
    k32, _ = det.detect_ring(project_scan(scan.points))
    np.testing.assert_allclose(k32.xyz, kps.xyz, atol=1e-5)


def test_few_valid_pixels_give_fewer_keypoints_and_a_warning(model, dev_scans, caplog):
    scan = dev_scans[0]
    az = np.degrees(np.arctan2(scan.points[:, 1], scan.points[:, 0]))
    keep = np.abs(az - 30.0) < 6.0  # a 12 degree wedge: ~60 columns of the ring
    small = Scan(0, 0.0, scan.points[keep], scan.intensity[keep])
    with caplog.at_level(logging.WARNING, logger="caelo_graph.frontend.detection"):
        kps, eips = Detector(model).detect(small)
    assert 0 < len(kps) < 1024
    assert any("fewer than 1024" in r.getMessage() for r in caplog.records)
    check_detection(small, kps, eips, model)


def test_empty_scan_gives_no_keypoints(model):
    empty = Scan(0, 0.0, np.zeros((0, 3)), np.zeros(0, np.float32), flags=("empty",))
    kps, eips = Detector(model).detect(empty)
    assert len(kps) == 0 and kps.xyz.shape == (0, 3) and kps.pixel.shape == (0, 2)
    assert eips.xyz.shape == (0, 3) and eips.keypoint.shape == (0,)
    assert Detector(model).detect_batch([]) == []


def test_module_detect_with_a_saved_weights_file(model, dev_scans, tmp_path, monkeypatch):
    from caelo_graph.models.numpy_inference import ResponseLayer

    path = save_weights(model, tmp_path / "cae2d.pt", "cae2d")
    loaded = load_cae2d(path)
    scan = dev_scans[19]
    a, _ = detect(scan, model=loaded)
    b, _ = Detector(model).detect(scan)
    np.testing.assert_array_equal(a.pixel, b.pixel)
    # model=None loads the shipped weights once per device and caches them.
    calls = []

    def fake_load(name_or_path="cae2d.pt"):
        calls.append(name_or_path)
        return ResponseLayer.from_file(path)  # on the CPU: the response layer in numpy, no torch

    monkeypatch.setattr("caelo_graph.models.numpy_inference.load_response_layer", fake_load)
    monkeypatch.setattr(detection, "_MODEL_CACHE", {})
    c, _ = detect(scan)
    ((d, _),) = detect_batch([scan])
    assert calls == ["cae2d.pt"]
    np.testing.assert_array_equal(d.pixel, c.pixel)
    # numpy's responses are torch's within float32 tolerance: the same keypoints, but for
    # near-ties in the ranking
    same = {tuple(p) for p in c.pixel} & {tuple(p) for p in a.pixel}
    assert len(same) >= 0.99 * len(a.pixel)


# --------------------------------------------------------------------------------------------------
# ring ids (Scan.ring) and rings of other beam counts
# --------------------------------------------------------------------------------------------------
def _laser_ids(points: np.ndarray) -> np.ndarray:
    """KITTI writes a scan laser by laser, each one turn of increasing azimuth: (N,) int64 laser
    of each point, counted by the azimuth's wraps from +pi to -pi (64 wraps, 65 runs: laser runs
    1..63 are whole turns)."""
    return np.r_[0, np.cumsum(np.diff(np.arctan2(points[:, 1], points[:, 0])) < -np.pi)]


def _decimated(scan: Scan, every: int) -> tuple[Scan, ProjectionConfig]:
    """``scan`` with one laser in ``every`` kept (laser runs 1, 1 + every, ... < 64), their ring ids
    0..64 / every - 1 in ``Scan.ring``, and a ring of that many beams over the same field of view."""
    laser = _laser_ids(scan.points)
    keep = (laser % every == 1) & (laser < 64)
    beams = 64 // every
    ring = ((laser[keep] - 1) // every).astype(np.int32)
    out = Scan(scan.index, scan.stamp, scan.points[keep], scan.intensity[keep], ring=ring)
    return out, ProjectionConfig(rows=beams + 2, beams=beams, crop_rows=beams)


def test_the_detector_projects_with_the_scans_ring_ids_at_both_call_sites(model, dev_scans):
    """A scan's ring ids reach project_scan from detect / detect_batch and from detect_timed: the
    keypoints are those of the ring projected with the ids, which differ from eq. 1's rows here
    (ids that swap the rows of the left half of the scan)."""
    scan = dev_scans[3]
    rows = np.clip(pixel_of(scan.points)[0], 0, 63)
    left = scan.points[:, 1] > 0
    ids = np.where(left, 63 - rows, rows).astype(np.int32)
    with_ids = dataclasses.replace(scan, ring=ids)
    det = Detector(model, use_numba=False)
    by_ids = det.detect_ring(project_scan(scan.points, ring=ids), scan.points)[0]
    by_elevation = det.detect_ring(project_scan(scan.points), scan.points)[0]
    assert not np.array_equal(by_ids.pixel, by_elevation.pixel)  # the ids do change the ring
    for kps in (det.detect(with_ids)[0], det.detect_batch([with_ids])[0][0], det.detect_timed(with_ids)[0]):
        np.testing.assert_array_equal(kps.pixel, by_ids.pixel)
        np.testing.assert_array_equal(kps.xyz, by_ids.xyz)


def test_extents_are_the_hdl64e_values_at_64_beams_and_scale_with_the_rows():
    ext = detection.ring_extents(CFG, 64)
    assert (ext.border_rows, ext.window_rows, ext.eip_rows) == (CFG.border, CFG.window_half, CFG.eip_half)
    assert (ext.border_cols, ext.window_cols, ext.eip_cols) == (CFG.border, CFG.window_half, CFG.eip_half)
    assert detection.ring_extents(CFG) == ext
    sixteen = detection.ring_extents(CFG, 16)
    assert (sixteen.border_rows, sixteen.window_rows, sixteen.eip_rows) == (2, 1, 2)
    assert (sixteen.border_cols, sixteen.window_cols, sixteen.eip_cols) == (8, 1, 7)
    assert detection.ring_extents(CFG, 32).border_rows == 4
    assert detection.ring_extents(CFG, 128).window_rows == 2
    zero = detection.ring_extents(DetectionConfig(border=0, eip_half=0), 16)
    assert (zero.border_rows, zero.eip_rows) == (0, 0)


@pytest.mark.parametrize("every", [2, 4])
def test_a_beam_decimated_sample_scan_yields_keypoints(every, dev_scans):
    """The bundled scan with every 2nd / 4th laser kept (32 / 16 beams): the shipped detector
    finds its full 1,024 keypoints on the 32- or 16-row ring (with the HDL-64E's 8-row border a
    16-row ring has no row left), all on beam rows, and EIP windows of the scaled row extent."""
    from caelo_graph.frontend.detection import default_model

    scan, ring = _decimated(dev_scans[5], every)
    assert set(np.unique(scan.ring)) == set(range(64 // every))
    kps, eips = Detector(default_model(), projection=ring).detect(scan)
    assert len(kps) == CFG.max_keypoints
    ext = detection.ring_extents(CFG, ring.beams)
    assert ext.border_rows <= kps.pixel[:, 0].min() and kps.pixel[:, 0].max() < ring.beams - ext.border_rows
    # Each EIP lies within the scaled row extent of its keypoint (2 rows at 16 beams, 4 at 32).
    img = project_scan(scan.points, ring, ring=scan.ring)
    row_of = {tuple(scan.points[i]): r for (r, _), i in np.ndenumerate(img.point_index) if i >= 0}
    eip_rows = np.array([row_of[tuple(x)] for x in eips.xyz])
    assert len(eips.xyz) > len(kps)
    assert np.abs(eip_rows - kps.pixel[eips.keypoint, 0]).max() == ext.eip_rows


@pytest.mark.shared
def test_a_real_vlp16_scan_yields_keypoints():
    """A real VLP-16 frame (16 beams, -15..+15 deg) on the VLP-16 ring: the full 1,024 keypoints
    (none with the HDL-64E's 8-row border). The scene lies within ~7 m (median range 1.7 m), so
    the keypoints' minimum range is lowered from KITTI's 10 m to 1 m."""
    from caelo_graph.frontend.detection import default_model
    from caelo_graph.io.folders import read_scan_columns
    from caelo_graph.sensors import sensor_projection

    path = Path(__file__).resolve().parents[2] / "shared/data/real_sensors/nebula_single_frames/vlp16.pcd"
    if not path.exists():
        pytest.skip(f"{path} not found (../shared absent)")
    points, ring = read_scan_columns(path)
    scan = Scan(0, 0.0, np.asarray(points[:, :3], dtype=np.float64), np.zeros(len(points), np.float32),
                ring=None if ring is None else np.asarray(ring, np.int32))
    cfg = DetectionConfig(min_range_m=1.0)
    kps, _ = Detector(default_model(), cfg, sensor_projection("VLP-16")).detect(scan)
    assert len(kps) == cfg.max_keypoints
