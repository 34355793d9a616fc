"""The numba kernels (caelo_graph/kernels.py) against the numpy / torch paths they replace, on real
scans of the bundled sample: the same results bit for bit where the old path was exact."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from caelo_graph.config import DetectionConfig, ProjectionConfig
from caelo_graph.models.cae3d import Encoder3D
from caelo_graph.types import Scan

pytest.importorskip("numba")

from caelo_graph import kernels  # noqa: E402
from caelo_graph.description import (  # noqa: E402
    Describer,
    SparsePatches,
    _tap_tables,
    _unique_patches,
    encode_dense,
    encode_patches,
    layer1_pooled,
    voxel_patches,
)
from caelo_graph.detection import (  # noqa: E402
    Detector,
    compute_response,
    default_model,
    extended_interest_points,
    score_map,
    select_keypoints,
)
from caelo_graph.projection import cae_inputs, project_scan  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _rings_equal(a, b) -> bool:  # noqa: ANN001
    return all(
        np.array_equal(getattr(a, f), getattr(b, f)) and getattr(a, f).dtype == getattr(b, f).dtype
        for f in ("xyz", "mask", "point_index")
    )


def _absurd(scan: Scan) -> np.ndarray:
    """The scan plus points no stage may let through: NaN, inf, 1e300 m, 2 km, the origin."""
    bad = np.array(
        [[np.nan, 1, 1], [np.inf, 0, 0], [1e300, 1e300, 0], [2000.0, 0, 0], [0, 0, 0], [0, 0, -1e-9]]
    )
    return np.concatenate([scan.points[:5000], bad, scan.points[5000:10000]])


@pytest.fixture(scope="module")
def detected(sample_scans: list) -> list:
    """(scan, ring, response, keypoints) of three sample scans, by the numpy paths."""
    model = default_model()
    out = []
    for scan in sample_scans[:3]:
        ring = project_scan(scan.points, use_numba=False)
        resp = compute_response(model, cae_inputs([ring]))[0]
        score = score_map(resp, ring.mask[:64, :1792], use_numba=False)
        out.append((scan, ring, resp, select_keypoints(score, ring, DetectionConfig(), scan.points)))
    return out


def _encoder(activation: str, seed: int) -> Encoder3D:
    torch.manual_seed(seed)
    return Encoder3D(activation).eval()  # type: ignore[arg-type]


# -- switches --------------------------------------------------------------------------------------
def test_load_switches(monkeypatch: pytest.MonkeyPatch) -> None:
    from caelo_graph.errors import ConfigError

    assert kernels.load() is kernels and kernels.load(True) is kernels
    assert kernels.load(False) is None
    monkeypatch.setenv(kernels.ENV_SWITCH, "0")
    assert kernels.load() is None and not kernels.enabled()
    assert kernels.load(True) is kernels  # explicit beats the environment
    monkeypatch.setattr(kernels, "nb", None)
    monkeypatch.delenv(kernels.ENV_SWITCH)
    assert kernels.load() is None
    with pytest.raises(ConfigError, match="numba"):
        kernels.load(True)


# -- projection ------------------------------------------------------------------------------------
def test_ring_index_matches_numpy(sample_scans: list) -> None:
    for scan in sample_scans[:4]:
        for above in ("drop", "clamp"):
            a = project_scan(scan.points, above_fov=above, use_numba=False)
            b = project_scan(scan.points, above_fov=above, use_numba=True)
            assert _rings_equal(a, b)
    pts = _absurd(sample_scans[0])
    for max_range in (1000.0, 30.0):
        a = project_scan(pts, max_range_m=max_range, use_numba=False)
        b = project_scan(pts, max_range_m=max_range, use_numba=True)
        assert _rings_equal(a, b)
    small = ProjectionConfig(rows=40, beams=32, cols=900, crop_rows=32, crop_cols=896)
    a = project_scan(sample_scans[1].points, small, use_numba=False)
    assert _rings_equal(a, project_scan(sample_scans[1].points, small, use_numba=True))
    empty = project_scan(np.zeros((0, 3)), use_numba=True)
    assert not empty.mask.any() and (empty.point_index == -1).all()


# -- detection -------------------------------------------------------------------------------------
def test_score_map_matches_numpy(detected: list) -> None:
    cfgs = [
        DetectionConfig(),
        DetectionConfig(window_half=2, border=0, min_valid_neighbours=3),
        DetectionConfig(window_half=3, border=40, min_valid_neighbours=20),
    ]
    for _, ring, resp, _ in detected:
        mask = ring.mask[:64, :1792]
        for cfg in cfgs:
            a = score_map(resp, mask, cfg, use_numba=False)
            b = score_map(resp, mask, cfg, use_numba=True)
            assert a.dtype == b.dtype == np.float32
            np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(0)
    r = rng.standard_normal((20, 30, 8)).astype(np.float32)
    m = rng.random((20, 30)) < 0.6
    for cfg in cfgs[:2] + [DetectionConfig(border=15)]:  # border 15: no interior at all
        np.testing.assert_array_equal(
            score_map(r, m, cfg, use_numba=False), score_map(r, m, cfg, use_numba=True)
        )


def test_eips_match_numpy(detected: list) -> None:
    for scan, ring, _, kps in detected:
        for he in (0, 3, 7):
            cfg = DetectionConfig(eip_half=he)
            for pts in (None, scan.points):
                a = extended_interest_points(kps, ring, cfg, pts, use_numba=False)
                b = extended_interest_points(kps, ring, cfg, pts, use_numba=True)
                np.testing.assert_array_equal(a.keypoint, b.keypoint)
                np.testing.assert_array_equal(a.xyz, b.xyz)


def test_detector_first_scan_numpy_then_kernels(sample_scans: list, monkeypatch) -> None:  # noqa: ANN001
    """use_numba=None: the first scan runs the numpy paths (no numba start-up for one scan), the
    next ones the kernels; the keypoints and EIPs are the same either way."""
    calls: list[bool | None] = []
    import caelo_graph.detection as det

    real = det.score_map
    monkeypatch.setattr(det, "score_map", lambda *a, **k: (calls.append(k["use_numba"]), real(*a, **k))[1])
    d_auto = Detector(default_model())
    d_numpy = Detector(default_model(), use_numba=False)
    for scan in sample_scans[:3]:
        ka, ea, _ = d_auto.detect_timed(scan)
        kb, eb, _ = d_numpy.detect_timed(scan)
        for f in ("xyz", "pixel", "score"):
            np.testing.assert_array_equal(getattr(ka, f), getattr(kb, f))
        np.testing.assert_array_equal(ea.xyz, eb.xyz)
        np.testing.assert_array_equal(ea.keypoint, eb.keypoint)
    assert calls == [False, False, None, False, None, False]


# -- voxel patches ---------------------------------------------------------------------------------
def _same_patches(a: SparsePatches, b: SparsePatches) -> None:
    assert a.count == b.count and a.size == b.size
    assert a.patch.dtype == b.patch.dtype == np.int64 and a.slot.dtype == b.slot.dtype == np.int64
    np.testing.assert_array_equal(a.patch, b.patch)
    np.testing.assert_array_equal(a.slot, b.slot)


def test_voxel_patches_match_numpy(detected: list) -> None:
    for scan, _, _, kps in detected:
        for s in (0.02, 0.16, 0.64, 2.0):
            a = voxel_patches(scan.points, kps.xyz, s, use_numba=False)
            _same_patches(a, voxel_patches(scan.points, kps.xyz, s, use_numba=True))
    scan, _, _, kps = detected[0]
    pts = _absurd(scan)  # non-finite and far points are dropped the same way
    _same_patches(
        voxel_patches(pts, kps.xyz[:50], 0.16, use_numba=False),
        voxel_patches(pts, kps.xyz[:50], 0.16, use_numba=True),
    )
    far = np.array([[1e6, 0.0, 0.0]])  # a keypoint far from every point: an empty patch
    _same_patches(
        voxel_patches(scan.points, np.concatenate([kps.xyz[:3], far]), 0.16, use_numba=False),
        voxel_patches(scan.points, np.concatenate([kps.xyz[:3], far]), 0.16, use_numba=True),
    )
    assert voxel_patches(np.zeros((0, 3)), kps.xyz[:4], 0.16, use_numba=True).count == 4


def test_unique_bitmaps_match_numpy(detected: list) -> None:
    scan, _, _, kps = detected[0]
    parts = [voxel_patches(scan.points, kps.xyz, s) for s in (0.02, 0.16, 0.64)]
    # Repeats of whole sets (and an empty patch) make the duplicates certain.
    allp = SparsePatches.concatenate([*parts, parts[0], SparsePatches(np.zeros(0, np.int64), np.zeros((0, 3), np.int64), 2)])
    uniq, inverse = _unique_patches(allp)
    starts = kernels.patch_starts(allp.patch, allp.count)
    reps, inv2 = kernels.unique_bitmaps(allp.slot, starts, 16)
    np.testing.assert_array_equal(inverse, inv2)
    _same_patches(uniq, allp.select(reps))
    assert len(reps) < allp.count


# -- 3D CAE ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def patches(detected: list) -> SparsePatches:
    scan, _, _, kps = detected[0]
    return SparsePatches.concatenate(
        [voxel_patches(scan.points, kps.xyz[:200], s) for s in (0.02, 0.16, 0.64)]
    )


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_layer12_matches_torch(patches: SparsePatches, activation: str) -> None:
    enc = _encoder(activation, seed=3)
    want = layer1_pooled(enc, patches)  # (K, 8, 8, 8, 8) channels-last
    want = want.permute(0, 2, 3, 4, 1).reshape(patches.count, 512, 8).numpy()
    starts = kernels.patch_starts(patches.patch, patches.count)
    reps = np.arange(patches.count, dtype=np.int64)
    tables = _tap_tables(enc.conv1).numpy()
    b1 = enc.conv1.bias.detach().float()
    v1 = enc.act(b1).detach().numpy()
    got = np.full((patches.count + 2, 512, 8), 7.0, np.float32)
    none16 = np.empty((0, 512, 8), np.uint16)
    none32 = np.empty((0, 512, 8), np.float32)
    kernels.encode_layer12(patches.slot, starts, reps, tables, b1.numpy(), v1, activation == "tanh", got, none16)
    if activation == "relu":
        np.testing.assert_array_equal(got[:-2], want)
    else:  # numba's tanh vs torch's: the last bit may differ
        np.testing.assert_allclose(got[:-2], want, rtol=0, atol=1e-6)
    assert (got[-2:] == 7.0).all()  # rows beyond reps are left alone
    bits = np.empty((patches.count, 512, 8), np.uint16)
    kernels.encode_layer12(patches.slot, starts, reps, tables, b1.numpy(), v1, activation == "tanh", none32, bits)
    want16 = torch.from_numpy(got[:-2]).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    np.testing.assert_array_equal(bits, want16)


def test_bf16_bits_round_to_nearest_even() -> None:
    rng = np.random.default_rng(1)
    x = np.concatenate([
        rng.standard_normal(20000).astype(np.float32) * np.float32(10.0) ** rng.integers(-30, 30, 20000),
        np.array([0.0, -0.0, 1.0, 1.00390625, 1.01171875, -3.3e38, 3.3e38, 1e-40], np.float32),
    ]).astype(np.float32)
    want = torch.from_numpy(x).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    got = np.array([kernels._bf16_bits(v) for v in x[:2000]] + [kernels._bf16_bits(v) for v in x[-8:]])
    np.testing.assert_array_equal(got, np.concatenate([want[:2000], want[-8:]]))


def test_pool_relu_bits_matches_torch() -> None:
    torch.manual_seed(0)
    for dtype, bits in ((torch.bfloat16, torch.int16), (torch.float32, torch.int32)):
        h = torch.randn(37, 16, 8, 8, 8).to(dtype)
        h[0, 0, 0, 0, :2] = -0.0
        h[1] = -torch.rand(16, 8, 8, 8).to(dtype)  # all negative: relu gives 0
        want = torch.relu(torch.nn.functional.max_pool3d(h, 2))
        x = h.permute(0, 2, 3, 4, 1).contiguous().view(bits).numpy()
        out = np.empty((37, 4, 4, 4, 16), dtype=x.dtype)
        kernels.pool_relu_bits(x, out)
        got = torch.from_numpy(out).view(dtype).permute(0, 4, 1, 2, 3)
        assert torch.equal(got, want)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_encode_patches_compiled_matches_torch_and_dense(patches: SparsePatches, activation: str) -> None:
    enc = _encoder(activation, seed=5)
    dense = encode_dense(enc, patches)
    for dtype in ("float32", "bfloat16"):
        a = encode_patches(enc, patches, 256, dtype, use_numba=False)
        b = encode_patches(enc, patches, 256, dtype, use_numba=True)
        if activation == "relu":
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 if dtype == "float32" else 2e-2)
        if dtype == "float32":  # the exact path stays exact against the dense encoder
            np.testing.assert_allclose(b, dense, rtol=0, atol=1e-5)
    b = encode_patches(enc, patches, 256, "float32", deduplicate=False, use_numba=True)
    np.testing.assert_allclose(b, dense, rtol=0, atol=1e-5)


def test_shipped_encoder_compiled_exact(patches: SparsePatches) -> None:
    """The shipped weights: float32 within 1e-5 of the dense encoder, both dtypes equal to the
    torch path (layers 1-2 and the pooling give the same bits)."""
    from caelo_graph.models.loading import load_cae3d

    enc = load_cae3d().encoder
    np.testing.assert_allclose(
        encode_patches(enc, patches, dtype="float32", use_numba=True), encode_dense(enc, patches),
        rtol=0, atol=1e-5,
    )
    for dtype in ("float32", "bfloat16"):
        np.testing.assert_array_equal(
            encode_patches(enc, patches, dtype=dtype, use_numba=True),
            encode_patches(enc, patches, dtype=dtype, use_numba=False),
        )


def test_describer_same_descriptors_with_kernels(detected: list) -> None:
    d_auto, d_numpy = Describer(), Describer(use_numba=False)
    for scan, _, _, kps in detected:  # the first scan: numpy paths in both; then kernels
        np.testing.assert_array_equal(d_auto.describe(scan, kps).values, d_numpy.describe(scan, kps).values)
    assert d_auto._scans == 3


# -- process-level ---------------------------------------------------------------------------------
def _python(code: str, env: dict[str, str], cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env},
        cwd=cwd, timeout=300,
    )


def test_one_scan_does_not_import_numba(sample_root: Path) -> None:
    """A one-scan detect + describe never imports numba (its start-up is paid from the second)."""
    code = (
        "import sys\n"
        "from caelo_graph.io.kitti import KittiSequence\n"
        "from caelo_graph.detection import Detector, default_model\n"
        "from caelo_graph.description import Describer\n"
        f"scan = KittiSequence({str(sample_root)!r}, '00')[0]\n"
        "kps, _, _ = Detector(default_model()).detect_timed(scan)\n"
        "Describer().describe(scan, kps)\n"
        "assert 'numba' not in sys.modules, 'numba imported'\n"
        "import caelo_graph.cli\n"
        "assert 'numba' not in sys.modules\n"
    )
    r = _python(code, {})
    assert r.returncode == 0, r.stderr


def test_kernels_run_without_any_cache_folder(tmp_path: Path) -> None:
    """Package folder and user cache not writable (here: paths that cannot be folders): the
    kernels compile per process instead of failing at import."""
    shutil.copy(REPO / "caelo_graph" / "kernels.py", tmp_path / "kernels_copy.py")
    (tmp_path / "__pycache__").write_text("")  # a file where the in-tree cache folder would go
    nowhere = str(tmp_path / "__pycache__" / "x")
    code = (
        "import numpy as np, kernels_copy as k\n"
        "assert (k.patch_starts(np.array([0, 0, 2]), 3) == [0, 2, 2, 3]).all()\n"
        "print('ok')\n"
    )
    r = _python(code, {"NUMBA_CACHE_DIR": nowhere, "HOME": nowhere, "XDG_CACHE_HOME": nowhere}, tmp_path)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_ground_extraction_compiled_matches_numpy(sample_scans: list) -> None:
    """extract_ground (section 4.3): the kernels give numpy's points bit for bit, in the same
    order, on real scans, a scan with absurd points added, and a ground-free scan; a grid that
    the kernel's key cannot index falls back to the oracle."""
    from caelo_graph.registration import extract_ground

    clouds = [s.points for s in sample_scans[:3]] + [_absurd(sample_scans[0])]
    clouds.append(sample_scans[0].points[sample_scans[0].points[:, 2] > 0])  # no ground at all
    for pts in clouds:
        for voxel in (0.5, 0.2):
            want = extract_ground(pts, voxel, -1.2, use_numba=False)
            got = extract_ground(pts, voxel, -1.2, use_numba=True)
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
    assert len(extract_ground(clouds[-1], 0.5, -1.2, use_numba=True)) == 0
    keys, ok = kernels.voxel_grid_keys(np.array([[0.0, 0.0, 0.0], [9e8, 9e8, 9e8]]), np.zeros(3), 1e-3)
    assert not ok
