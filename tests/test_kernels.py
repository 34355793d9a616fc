"""The numba kernels (caelo_graph/kernels/) against the numpy / torch paths they replace, on real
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
from caelo_graph.errors import GeometryError
from caelo_graph.models.cae3d import Encoder3D
from caelo_graph.types import Scan

pytest.importorskip("numba")

from caelo_graph import kernels  # noqa: E402
from caelo_graph.frontend.description import (  # noqa: E402
    Describer,
    _tap_tables,
    encode_dense,
    encode_patches,
    layer1_pooled,
)
from caelo_graph.frontend.detection import (  # noqa: E402
    Detector,
    compute_response,
    default_model,
    extended_interest_points,
    score_map,
    select_keypoints,
)
from caelo_graph.frontend.patches import SparsePatches, unique_patches, voxel_patches  # noqa: E402
from caelo_graph.frontend.projection import cae_inputs, project_scan  # noqa: E402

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
        ring = project_scan(scan.points, kernels=None)
        resp = compute_response(model, cae_inputs([ring]))[0]
        score = score_map(resp, ring.mask[:64, :1792], kernels=None)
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
    monkeypatch.setattr(kernels.jit, "nb", None)
    monkeypatch.delenv(kernels.ENV_SWITCH)
    assert kernels.load() is None
    with pytest.raises(ConfigError, match="numba"):
        kernels.load(True)


def test_the_compute_path_is_chosen_once_by_select(monkeypatch: pytest.MonkeyPatch) -> None:
    """``select``: False numpy, True the kernels from the first scan, None the kernels from a
    stage's second scan; ``CAELO_GRAPH_NUMBA=0`` and a missing numba give numpy (True: an error)."""
    import importlib.util

    from caelo_graph.errors import ConfigError
    from caelo_graph.frontend import compiled

    assert compiled.select(False) == compiled.NUMPY and compiled.NUMPY.kernels() is None
    assert compiled.select(True).kernels(first_scan=True) is kernels
    auto = compiled.select()
    assert auto.compiled and auto.kernels(first_scan=True) is None and auto.kernels() is kernels
    monkeypatch.setenv(compiled.ENV_SWITCH, "off")
    assert compiled.select() == compiled.ComputePath(False, first_scan_numpy=True)
    assert compiled.select(True).kernels() is kernels  # explicit beats the environment
    monkeypatch.delenv(compiled.ENV_SWITCH)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    assert not compiled.select().compiled
    with pytest.raises(ConfigError, match="numba"):
        compiled.select(True)


def test_the_stages_keep_the_path_they_were_built_with(monkeypatch: pytest.MonkeyPatch, sample_scan) -> None:  # noqa: ANN001
    """The environment is read when a stage is built, not at each call: a detector, describer and
    map built under ``CAELO_GRAPH_NUMBA=0`` stay numpy after the switch is lifted, and the others
    stay compiled after it is set."""
    from caelo_graph.io.maps import VoxelMap

    monkeypatch.setenv(kernels.ENV_SWITCH, "0")
    off = Detector(default_model()), Describer(), VoxelMap(0.2)
    monkeypatch.delenv(kernels.ENV_SWITCH)
    on = Detector(default_model()), Describer(), VoxelMap(0.2)
    monkeypatch.setenv(kernels.ENV_SWITCH, "0")
    for stage in off[:2]:
        stage._kernels_now(1)
        assert stage._kernels_now(1) is None
    for stage in on[:2]:
        stage._kernels_now(1)
        assert stage._kernels_now(1) is kernels
    assert not off[2].compiled and on[2].compiled


# -- projection ------------------------------------------------------------------------------------
def test_ring_index_matches_numpy(sample_scans: list) -> None:
    for scan in sample_scans[:4]:
        for above in ("drop", "clamp"):
            a = project_scan(scan.points, above_fov=above, kernels=None)
            b = project_scan(scan.points, above_fov=above, kernels=kernels)
            assert _rings_equal(a, b)
    pts = _absurd(sample_scans[0])
    for max_range in (1000.0, 30.0):
        a = project_scan(pts, max_range_m=max_range, kernels=None)
        b = project_scan(pts, max_range_m=max_range, kernels=kernels)
        assert _rings_equal(a, b)
    small = ProjectionConfig(rows=40, beams=32, cols=900, crop_rows=32, crop_cols=896)
    a = project_scan(sample_scans[1].points, small, kernels=None)
    assert _rings_equal(a, project_scan(sample_scans[1].points, small, kernels=kernels))
    empty = project_scan(np.zeros((0, 3)), kernels=kernels)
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
            for beams in (64, 16, 128):  # the window and border rows scale with the beams
                a = score_map(resp, mask, cfg, beams=beams, kernels=None)
                b = score_map(resp, mask, cfg, beams=beams, kernels=kernels)
                assert a.dtype == b.dtype == np.float32
                np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(0)
    r = rng.standard_normal((20, 30, 8)).astype(np.float32)
    m = rng.random((20, 30)) < 0.6
    for cfg in cfgs[:2] + [DetectionConfig(border=15)]:  # border 15: no interior at all
        np.testing.assert_array_equal(
            score_map(r, m, cfg, kernels=None), score_map(r, m, cfg, kernels=kernels)
        )


def test_eips_match_numpy(detected: list) -> None:
    for scan, ring, _, kps in detected:
        for he, beams in ((0, 64), (3, 64), (7, 64), (7, 16), (7, 32), (3, 128)):
            cfg = DetectionConfig(eip_half=he)
            for pts in (None, scan.points):
                a = extended_interest_points(kps, ring, cfg, pts, beams=beams, kernels=None)
                b = extended_interest_points(kps, ring, cfg, pts, beams=beams, kernels=kernels)
                np.testing.assert_array_equal(a.keypoint, b.keypoint)
                np.testing.assert_array_equal(a.xyz, b.xyz)


def test_detector_first_scan_numpy_then_kernels(sample_scans: list, monkeypatch) -> None:  # noqa: ANN001
    """use_numba=None: the path chosen at construction runs the numpy paths on the first scan (no
    numba start-up for one scan), the kernels on the next; the same keypoints and EIPs either way."""
    calls: list[object] = []
    import caelo_graph.frontend.detection as det

    real = det.score_map
    monkeypatch.setattr(det, "score_map", lambda *a, **k: (calls.append(k["kernels"]), real(*a, **k))[1])
    d_auto = Detector(default_model())
    d_numpy = Detector(default_model(), use_numba=False)
    for scan in sample_scans[:3]:
        ka, ea, _ = d_auto.detect_timed(scan)
        kb, eb, _ = d_numpy.detect_timed(scan)
        for f in ("xyz", "pixel", "score"):
            np.testing.assert_array_equal(getattr(ka, f), getattr(kb, f))
        np.testing.assert_array_equal(ea.xyz, eb.xyz)
        np.testing.assert_array_equal(ea.keypoint, eb.keypoint)
    assert calls == [None, None, kernels, None, kernels, None]


# -- voxel patches ---------------------------------------------------------------------------------
def _same_patches(a: SparsePatches, b: SparsePatches) -> None:
    assert a.count == b.count and a.size == b.size
    assert a.patch.dtype == b.patch.dtype == np.int64 and a.slot.dtype == b.slot.dtype == np.int64
    np.testing.assert_array_equal(a.patch, b.patch)
    np.testing.assert_array_equal(a.slot, b.slot)


def test_voxel_patches_match_numpy(detected: list) -> None:
    for scan, _, _, kps in detected:
        for s in (0.02, 0.16, 0.64, 2.0):
            a = voxel_patches(scan.points, kps.xyz, s, kernels=None)
            _same_patches(a, voxel_patches(scan.points, kps.xyz, s, kernels=kernels))
    scan, _, _, kps = detected[0]
    pts = _absurd(scan)  # non-finite and far points are dropped the same way
    _same_patches(
        voxel_patches(pts, kps.xyz[:50], 0.16, kernels=None),
        voxel_patches(pts, kps.xyz[:50], 0.16, kernels=kernels),
    )
    far = np.array([[1e6, 0.0, 0.0]])  # a keypoint far from every point: an empty patch
    _same_patches(
        voxel_patches(scan.points, np.concatenate([kps.xyz[:3], far]), 0.16, kernels=None),
        voxel_patches(scan.points, np.concatenate([kps.xyz[:3], far]), 0.16, kernels=kernels),
    )
    assert voxel_patches(np.zeros((0, 3)), kps.xyz[:4], 0.16, kernels=kernels).count == 4


def test_unique_bitmaps_match_numpy(detected: list) -> None:
    scan, _, _, kps = detected[0]
    parts = [voxel_patches(scan.points, kps.xyz, s) for s in (0.02, 0.16, 0.64)]
    # Repeats of whole sets (and an empty patch) make the duplicates certain.
    allp = SparsePatches.concatenate([*parts, parts[0], SparsePatches(np.zeros(0, np.int64), np.zeros((0, 3), np.int64), 2)])
    uniq, inverse = unique_patches(allp)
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


@pytest.mark.slow
@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_encode_patches_compiled_matches_torch_and_dense(patches: SparsePatches, activation: str) -> None:
    enc = _encoder(activation, seed=5)
    dense = encode_dense(enc, patches)
    for dtype in ("float32", "bfloat16"):
        a = encode_patches(enc, patches, 256, dtype, kernels=None)
        b = encode_patches(enc, patches, 256, dtype, kernels=kernels)
        if activation == "relu":
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 if dtype == "float32" else 2e-2)
        if dtype == "float32":  # the exact path stays exact against the dense encoder
            np.testing.assert_allclose(b, dense, rtol=0, atol=1e-5)
    b = encode_patches(enc, patches, 256, "float32", deduplicate=False, kernels=kernels)
    np.testing.assert_allclose(b, dense, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_shipped_encoder_compiled_exact(patches: SparsePatches) -> None:
    """The shipped weights: float32 within 1e-5 of the dense encoder, both dtypes equal to the
    torch path (layers 1-2 and the pooling give the same bits)."""
    from caelo_graph.models.loading import load_cae3d

    enc = load_cae3d().encoder
    np.testing.assert_allclose(
        encode_patches(enc, patches, dtype="float32", kernels=kernels), encode_dense(enc, patches),
        rtol=0, atol=1e-5,
    )
    for dtype in ("float32", "bfloat16"):
        np.testing.assert_array_equal(
            encode_patches(enc, patches, dtype=dtype, kernels=kernels),
            encode_patches(enc, patches, dtype=dtype, kernels=None),
        )


@pytest.mark.parametrize("encoder", ["cae3d_distilled.pt", "cae3d.pt"])
def test_describer_same_descriptors_with_kernels(detected: list, encoder: str) -> None:
    from caelo_graph.models.loading import load_encoder3d

    d_auto, d_numpy = Describer(load_encoder3d(encoder)), Describer(load_encoder3d(encoder), use_numba=False)
    for scan, _, _, kps in detected:  # the first scan: numpy paths in both; then kernels
        np.testing.assert_array_equal(d_auto.describe(scan, kps).values, d_numpy.describe(scan, kps).values)
    assert d_auto._scans == 3


# -- process-level ---------------------------------------------------------------------------------
def _python(code: str, env: dict[str, str], cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env},
        cwd=cwd, timeout=300,
    )


@pytest.mark.slow
def test_one_scan_does_not_import_numba(sample_root: Path) -> None:
    """A one-scan detect + describe never imports numba (its start-up is paid from the second)."""
    code = (
        "import sys\n"
        "from caelo_graph.io.kitti import KittiSequence\n"
        "from caelo_graph.frontend.detection import Detector, default_model\n"
        "from caelo_graph.frontend.description import Describer\n"
        f"scan = KittiSequence({str(sample_root)!r}, '00')[0]\n"
        "kps, _, _ = Detector(default_model()).detect_timed(scan)\n"
        "Describer().describe(scan, kps)\n"
        "assert 'numba' not in sys.modules, 'numba imported'\n"
        "import caelo_graph.cli\n"
        "assert 'numba' not in sys.modules\n"
    )
    r = _python(code, {})
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_kernels_run_without_any_cache_folder(tmp_path: Path) -> None:
    """Package folder and user cache not writable (here: paths that cannot be folders): the
    kernels compile per process instead of failing at import."""
    shutil.copytree(REPO / "caelo_graph" / "kernels", tmp_path / "kernels_copy",
                    ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "kernels_copy" / "__pycache__").write_text("")  # a file where the in-tree cache goes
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
    from caelo_graph.frontend.voxels import extract_ground

    clouds = [s.points for s in sample_scans[:3]] + [_absurd(sample_scans[0])]
    clouds.append(sample_scans[0].points[sample_scans[0].points[:, 2] > 0])  # no ground at all
    for pts in clouds:
        for voxel in (0.5, 0.2):
            want = extract_ground(pts, voxel, -1.2, kernels=None)
            got = extract_ground(pts, voxel, -1.2, kernels=kernels)
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
    assert len(extract_ground(clouds[-1], 0.5, -1.2, kernels=kernels)) == 0
    keys, ok = kernels.voxel_grid_keys(np.array([[0.0, 0.0, 0.0], [9e8, 9e8, 9e8]]), np.zeros(3), 1e-3)
    assert not ok


# -- the map (io.maps.VoxelMap) --------------------------------------------------------------------
def _ply_bytes(vmap, path: Path) -> bytes:  # noqa: ANN001
    vmap.write_ply(path)
    return path.read_bytes()


def test_scan_voxels_matches_reduce(sample_seq, sample_scans: list) -> None:  # noqa: ANN001
    """Real scans at their true poses: VoxelMap.reduce_scan through kernels.scan_voxels gives the
    voxels and sums of the numpy path (in_range, transform, the checks, maps._reduce) bit for bit,
    in order of first occurrence (the numpy path's sorted)."""
    from caelo_graph.io.maps import VoxelMap

    numpy_map, compiled_map = VoxelMap(0.2, use_numba=False), VoxelMap(0.2, use_numba=True)
    for k in (0, 7, 19):
        args = (sample_scans[k].points, sample_scans[k].intensity, sample_seq.gt_poses[k], 80.0)
        want, got = numpy_map.reduce_scan(*args), compiled_map.reduce_scan(*args)
        order = np.argsort(got.keys)
        np.testing.assert_array_equal(got.keys[order], want.keys)
        np.testing.assert_array_equal(got.sums[order], want.sums)
        assert got.kept == want.kept < len(sample_scans[k].points) and got.far == want.far == 0  # 80 m: some are out
        assert len(np.unique(got.keys)) == len(got.keys) and not (np.diff(got.keys) > 0).all()  # first seen, not sorted


@pytest.mark.parametrize("chunk_rows", [1, 60_000, 500_000])
def test_map_compiled_writes_the_numpy_ply(sample_seq, sample_scans: list, tmp_path: Path, chunk_rows: int) -> None:  # noqa: ANN001
    """The 20 sample scans at their true poses: the compiled map (hash tables, chunks folded in the
    oracle's order) writes numpy's map.ply byte for byte, with chunks of one scan, of a few, of all."""
    from caelo_graph.io.maps import VoxelMap

    maps = [VoxelMap(0.2, chunk_rows=chunk_rows, use_numba=use) for use in (False, True)]
    assert [m.compiled for m in maps] == [False, True]
    for k, scan in enumerate(sample_scans):
        for vmap in maps:
            vmap.add_scan(scan.points, scan.intensity, sample_seq.gt_poses[k], 1000.0)
    a, b = (_ply_bytes(m, tmp_path / f"{m.compiled}.ply") for m in maps)
    assert a == b and len(maps[0]) == len(maps[1]) > 100_000
    assert maps[0].points_added == maps[1].points_added and maps[1].scans_added == 20
    for got, want in zip(maps[1].centroids(), maps[0].centroids(), strict=True):
        np.testing.assert_array_equal(got, want)


def test_map_compiled_drops_what_numpy_drops(sample_seq, sample_scans: list, tmp_path: Path,  # noqa: ANN001
                                             caplog: pytest.LogCaptureFixture) -> None:
    """Non-finite and out-of-range points, a pose near the key limit (+-2^20 voxels: 209.7 km at
    0.2 m) that leaves part of a real scan beyond it, world-frame points of 1e300 m, -0.0
    intensities: both paths keep and warn about the same points, and write the same bytes."""
    from caelo_graph.io.maps import VoxelMap

    near_edge = sample_seq.gt_poses[3].copy()
    near_edge[0, 3] += 209_700.0  # the scan's points beyond +15 m in x are past the limit
    pts = _absurd(sample_scans[0])
    inten = np.zeros(len(pts), np.float32)
    inten[: len(pts) // 2] = -0.0
    inten[len(pts) // 2:] = np.resize(sample_scans[0].intensity, len(pts) - len(pts) // 2)
    out = {}
    for use in (False, True):
        caplog.clear()
        vmap = VoxelMap(0.2, chunk_rows=50_000, use_numba=use)
        added = []
        vmap.add_scan(pts, inten, sample_seq.gt_poses[0], 1000.0)  # NaN, inf, 1e300, 2 km: out of range
        added.append(vmap.points_added)
        vmap.add_scan(sample_scans[3].points, sample_scans[3].intensity, near_edge, 1000.0)
        added.append(vmap.points_added - added[-1])
        vmap.add_scan(sample_scans[4].points, sample_scans[4].intensity, near_edge, 1000.0)
        vmap.add(pts, inten)  # world frame, no range limit: 1e300 is too far, NaN / inf skipped
        vmap.add(np.zeros((0, 3)))
        warnings = [r for r in caplog.records if "left out" in r.getMessage()]
        assert len(warnings) == 1, use
        out[use] = (_ply_bytes(vmap, tmp_path / f"{use}.ply"), vmap.points_added, vmap.scans_added, added)
    assert out[False] == out[True]
    assert out[True][2] == 5 and out[True][3][0] == len(pts) - 4  # the four absurd ones out of range
    assert 0.2 * len(sample_scans[3].points) < out[True][3][1] < 0.8 * len(sample_scans[3].points)
    for use in (False, True):  # 1e300 m in the world frame alone: the warning too
        caplog.clear()
        VoxelMap(0.2, use_numba=use).add(pts, inten)
        assert sum("left out" in r.getMessage() for r in caplog.records) == 1
    inten_out = np.frombuffer(out[True][0][out[True][0].index(b"end_header\n") + 11:], "<f4").reshape(-1, 5)[:, 3]
    assert not np.signbit(inten_out).any()  # sums start at +0.0: a voxel of -0.0 intensities reads +0.0


def test_map_numpy_path_without_numba(monkeypatch: pytest.MonkeyPatch, sample_scan) -> None:  # noqa: ANN001
    """``CAELO_GRAPH_NUMBA=0``: the map takes the numpy path (and still works); explicit choices win."""
    from caelo_graph.io.maps import VoxelMap

    monkeypatch.setenv(kernels.ENV_SWITCH, "0")
    vmap = VoxelMap(0.2)
    assert not vmap.compiled and VoxelMap(0.2, use_numba=True).compiled
    vmap.add_scan(sample_scan.points, sample_scan.intensity, np.eye(4), 1000.0)
    assert len(vmap) > 10_000 and vmap.points_added == len(sample_scan.points)
    with pytest.raises(GeometryError, match="intensity"):
        VoxelMap(0.2, use_numba=True).add_scan(sample_scan.points, sample_scan.intensity[:-1], np.eye(4), 1000.0)
    with pytest.raises(GeometryError, match=r"\(N, 3\)"):
        VoxelMap(0.2, use_numba=True).add(sample_scan.points[:, :2])


def test_vertical_correction_is_the_numpy_path_bit_for_bit(sample_scans: list) -> None:
    """KITTI's 0.22 deg fix (``io.kitti.correct_vertical_angle``): the kernel gives the numpy path's
    bits on the sample's raw scans, signs of zero included, and on points on the z axis (left as
    they are), at the origin and with signed zeros."""
    from caelo_graph.io.kitti import correct_vertical_angle

    edge = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -3.0], [0.0, 0.0, 0.0], [-0.0, 2.0, 1.0], [3.0, -0.0, -1.0],
                     [-4.0, -0.0, 0.0], [1e-13, 0.0, 2.0], [1e-11, -1e-11, 7.0]])
    for pts in [s.points for s in sample_scans[::4]] + [edge]:
        for angle in (0.22, -1.5):
            ref = correct_vertical_angle(pts, angle, kernels=None)
            got = correct_vertical_angle(pts, angle, kernels=kernels)
            assert got.dtype == np.float64 and got.shape == pts.shape and got is not pts
            np.testing.assert_array_equal(got, ref)
            np.testing.assert_array_equal(np.signbit(got), np.signbit(ref))
    np.testing.assert_array_equal(correct_vertical_angle(edge, 0.22, kernels=kernels)[:3], edge[:3])


def test_reading_uses_the_vertical_kernel_only_once_the_kernels_are_loaded() -> None:
    """``correct_vertical_angle`` (default ``kernels="loaded"``) never imports numba itself: in a fresh process
    reading a KITTI scan leaves ``caelo_graph.kernels`` unimported."""
    code = ("import sys\nfrom caelo_graph.io.kitti import KittiSequence, SAMPLE_ROOT\n"
            "s = KittiSequence(SAMPLE_ROOT, '00')[0]\n"
            "assert len(s.points) > 1000\n"
            "print('caelo_graph.kernels' in sys.modules, 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


def test_cauchy_refit_compiled_matches_numpy(sample_scans: list) -> None:
    """The deskew refit's IRLS (kernels.rigid.cauchy_refit) against its numpy loop on pairs of a
    real scan's points with noise and 10 % gross outliers, from a start 2 cm and 0.3 deg off: the
    same transform to rounding, closer to the truth than the start; an unweighted fit (scale 0)
    is the plain Kabsch fit."""
    from caelo_graph import se3
    from caelo_graph.frontend.deskew import REFIT_TOL, _cauchy_refit_numpy

    rng = np.random.default_rng(4)
    src = sample_scans[0].points[::180].astype(np.float64)
    truth = se3.exp(np.array([0.01, -0.02, 0.08, 1.2, 0.1, 0.02]))
    tgt = se3.transform_points(truth, src) + rng.normal(scale=0.03, size=src.shape)
    tgt[: len(src) // 10] += rng.normal(scale=1.0, size=(len(src) // 10, 3))
    start = se3.exp(np.array([0.0, 0.0, 0.005, 0.02, 0.0, 0.0])) @ truth
    for scale, iterations in ((0.15, 10), (0.15, 1), (0.0, 10)):
        want = _cauchy_refit_numpy(src, tgt, start, scale, iterations)
        got = np.empty((4, 4))
        rounds = kernels.cauchy_refit(src, tgt, start, scale, iterations, REFIT_TOL, got)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        assert 1 <= rounds <= max(iterations, 1)
        if scale > 0 and iterations > 1:
            assert np.linalg.norm(se3.relative(truth, got)[:3, 3]) < 0.5 * 0.02
    np.testing.assert_allclose(got, se3.kabsch(src, tgt), rtol=0, atol=1e-12)
