"""Voxel patches (section 3.3) and the fast 3D CAE encoder path against the dense reference.

Real scans come from the bundled KITTI sample (``sample_scan``: sequence 00 frame 16, see conftest)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from caelo_graph.config import DescriptionConfig
from caelo_graph.frontend.description import Describer, encode_dense, encode_patches, layer1_pooled
from caelo_graph.frontend.patches import SparsePatches, unique_patches, voxel_patches
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.models.cae3d import CAE3D, Encoder3D
from caelo_graph.types import Keypoints, Scan
from oracles.description import brute_patch


def table2():  # noqa: ANN201
    """The shipped Table 2 encoder (the pipeline's default is the distilled one)."""
    from caelo_graph.models.loading import load_cae3d

    return load_cae3d("cae3d.pt")


def _keypoints(xyz: np.ndarray) -> Keypoints:
    k = len(xyz)
    return Keypoints(xyz=xyz, pixel=np.zeros((k, 2), np.int64), score=np.zeros(k, np.float32))


def _encoder(activation: str, seed: int = 0) -> Encoder3D:
    torch.manual_seed(seed)
    return Encoder3D(activation).eval()  # type: ignore[arg-type]


def _far_keypoints(scan: Scan, k: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    far = np.flatnonzero(np.linalg.norm(scan.points, axis=1) >= 10.0)
    return scan.points[rng.choice(far, size=k, replace=False)]


# ----------------------------------------------------------------------------------------- patches
@pytest.mark.parametrize("layout", ["centred", "wrapped"])
def test_offset_lands_in_expected_slot(layout: str) -> None:
    s = 0.16
    center = np.array([[3.03, -7.41, -1.29]])
    c = np.floor(center[0] / s)
    for o in [(-8, 0, 7), (7, -8, 0), (0, 0, 0), (-1, 3, -5)]:
        p = ((c + np.array(o) + 0.5) * s)[None]
        patches = voxel_patches(p, center, s, layout=layout)
        expected = np.array(o) + 8 if layout == "centred" else np.mod(o, 16)
        np.testing.assert_array_equal(patches.slot, expected[None])
        np.testing.assert_array_equal(patches.patch, [0])
        assert patches.to_dense()[0][tuple(expected)]


def test_half_open_range() -> None:
    s = 0.02
    center = np.array([[0.5, 0.5, 0.5]])
    c = np.floor(center[0] / s)
    inside = [(c + np.array(o) + 0.5) * s for o in [(-8, -8, -8), (7, 7, 7)]]
    outside = [
        (c + np.array(o) + 0.5) * s for o in [(8, 0, 0), (0, -9, 0), (0, 0, 8), (-9, -9, -9)]
    ]
    patches = voxel_patches(np.array(inside + outside), center, s)
    assert patches.occupancy().tolist() == [2]
    np.testing.assert_array_equal(patches.slot, [[0, 0, 0], [15, 15, 15]])


def test_empty_patch_and_no_points() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    centers = np.array([[100.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    patches = voxel_patches(pts, centers, 0.16)
    assert patches.count == 2
    assert patches.occupancy().tolist() == [0, 1]
    assert not patches.to_dense()[0].any()
    none = voxel_patches(np.zeros((0, 3)), centers, 0.16)
    assert none.count == 2 and len(none.patch) == 0
    assert none.to_dense(np.float32).shape == (2, 16, 16, 16)
    zero = voxel_patches(pts, np.zeros((0, 3)), 0.16)
    assert zero.count == 0 and zero.to_dense().shape == (0, 16, 16, 16)


@pytest.mark.parametrize("layout", ["centred", "wrapped"])
def test_patches_match_brute_force(layout: str) -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-3.0, 3.0, size=(4000, 3))
    centers = np.concatenate([pts[:40] + rng.normal(0.0, 0.05, (40, 3)), [[50.0, 50.0, 50.0]]])
    for s in (0.02, 0.16, 0.64):
        patches = voxel_patches(pts, centers, s, layout=layout)
        dense = patches.to_dense()
        for k in range(len(centers)):
            np.testing.assert_array_equal(dense[k], brute_patch(pts, centers[k], s, layout))
        flat = patches.patch * 4096 + patches.flat
        assert np.all(np.diff(flat) > 0)  # ascending, unique


def test_max_voxels_keeps_nearest() -> None:
    rng = np.random.default_rng(4)
    pts = rng.uniform(-1.0, 1.0, size=(3000, 3))
    centers = rng.uniform(-0.5, 0.5, size=(5, 3))
    s, n = 0.16, 20
    full = voxel_patches(pts, centers, s)
    cut = voxel_patches(pts, centers, s, max_voxels=n)
    assert cut.occupancy().tolist() == np.minimum(full.occupancy(), n).tolist()
    for k in range(len(centers)):
        sel = full.patch == k
        vox = np.floor(centers[k] / s) + full.slot[sel] - 8
        d = np.linalg.norm((vox + 0.5) * s - centers[k], axis=1)
        kept = cut.slot[cut.patch == k]
        kept_d = np.linalg.norm(
            (np.floor(centers[k] / s) + kept - 8 + 0.5) * s - centers[k], axis=1
        )
        assert kept_d.max() <= np.sort(d)[n - 1] + 1e-12


def test_bad_input_errors() -> None:
    pts = np.zeros((5, 3))
    with pytest.raises(GeometryError, match="points"):
        voxel_patches(np.zeros((5, 2)), pts, 0.1)
    with pytest.raises(GeometryError, match="NaN"):
        voxel_patches(pts, np.full((1, 3), np.nan), 0.1)
    with pytest.raises(ConfigError, match="layout"):
        voxel_patches(pts, pts, 0.1, layout="middle")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="voxel_size"):
        voxel_patches(pts, pts, 0.0)
    with pytest.raises(ConfigError, match="dtype"):
        encode_patches(Encoder3D(), voxel_patches(pts, pts, 0.1), dtype="float16")


# ----------------------------------------------------------------------------------------- encoder
@pytest.mark.parametrize("activation", ["relu", "tanh"])
@pytest.mark.parametrize("layout", ["centred", "wrapped"])
def test_fast_encoder_equals_dense_reference(sample_scan: Scan, activation: str, layout: str) -> None:
    torch.set_num_threads(1)
    enc = _encoder(activation, seed=1)
    centers = _far_keypoints(sample_scan, 192)
    for s in (0.02, 0.16, 0.64):
        patches = voxel_patches(sample_scan.points, centers, s, layout=layout)
        ref = encode_dense(enc, patches)
        fast = encode_patches(enc, patches, batch_size=100)
        assert fast.dtype == np.float32 and fast.shape == (192, 20)
        np.testing.assert_allclose(fast, ref, atol=1e-4, rtol=0)
        assert np.abs(ref).max() > 1e-3  # not a trivial comparison


def test_layer1_pooled_equals_dense(sample_scan: Scan) -> None:
    enc = _encoder("relu", seed=2)
    patches = voxel_patches(sample_scan.points, _far_keypoints(sample_scan, 64, seed=5), 0.64)
    x = torch.from_numpy(patches.to_dense(np.float32))[:, None]
    with torch.inference_mode():
        ref = enc.pool(enc.act(enc.conv1(x)))
        fast = layer1_pooled(enc, patches)
        half = layer1_pooled(enc, patches, out_dtype=torch.bfloat16)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=0)
    assert half.dtype == torch.bfloat16  # float32 arithmetic, one rounding at the end
    torch.testing.assert_close(half, fast.to(torch.bfloat16), atol=0, rtol=0)


@pytest.mark.parametrize("layout", ["centred", "wrapped"])
def test_fast_encoder_trained_weights(sample_scan: Scan, layout: str) -> None:
    """The shipped weights (ReLU, linear code) on all three scales at once, as describe() runs."""
    from caelo_graph.models.loading import load_cae3d

    enc = load_cae3d().encoder.eval()  # the shipped weights must load: a failure is a failure
    torch.set_num_threads(1)
    centers = _far_keypoints(sample_scan, 128, seed=11)
    patches = SparsePatches.concatenate(
        [voxel_patches(sample_scan.points, centers, s, layout=layout) for s in (0.02, 0.16, 0.64)]
    )
    ref = encode_dense(enc, patches)
    fast = encode_patches(enc, patches, batch_size=160)
    np.testing.assert_allclose(fast, ref, atol=1e-4, rtol=0)
    assert np.abs(ref).max() > 1e-2


def test_tap_table_cache_follows_weights(sample_scan: Scan) -> None:
    """Cached layer-1 tables are rebuilt after an in-place weight update (training, loading)."""
    enc = _encoder("relu", seed=13)
    patches = voxel_patches(sample_scan.points, _far_keypoints(sample_scan, 16, seed=14), 0.16)
    encode_patches(enc, patches)
    with torch.no_grad():
        enc.conv1.weight.mul_(-0.5)
    np.testing.assert_allclose(
        encode_patches(enc, patches), encode_dense(enc, patches), atol=1e-4, rtol=0
    )


def test_unique_patches_inverse(sample_scan: Scan) -> None:
    centers = _far_keypoints(sample_scan, 64, seed=15)
    patches = voxel_patches(sample_scan.points, np.concatenate([centers, centers[::3]]), 0.02)
    uniq, inverse = unique_patches(patches)
    np.testing.assert_array_equal(uniq.to_dense()[inverse], patches.to_dense())
    dense = patches.to_dense().reshape(patches.count, -1)
    assert uniq.count == len(np.unique(dense, axis=0)) < patches.count
    assert inverse[0] == 0 and np.all(np.diff(np.maximum.accumulate(inverse)) <= 1)


def test_dedup_and_bf16(sample_scan: Scan) -> None:
    enc = _encoder("relu", seed=3)
    centers = _far_keypoints(sample_scan, 128, seed=6)
    centers = np.concatenate([centers, centers[:32]])  # exact duplicates
    patches = voxel_patches(sample_scan.points, centers, 0.02)
    a = encode_patches(enc, patches)
    b = encode_patches(enc, patches, deduplicate=False)
    np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(a[128:], a[:32])
    c = encode_patches(enc, patches, dtype="bfloat16")
    assert c.dtype == np.float32 and np.isfinite(c).all()
    np.testing.assert_allclose(c, a, atol=5e-2 * np.abs(a).max(), rtol=0)


# ---------------------------------------------------------------------------------------- describe
def test_describe_shapes_order_determinism(sample_scan: Scan) -> None:
    torch.manual_seed(4)
    model = CAE3D().eval()
    kp = _keypoints(_far_keypoints(sample_scan, 96, seed=7))
    d1 = Describer(model).describe(sample_scan, kp)
    describer = Describer(model)
    d2 = describer.describe(sample_scan, kp)
    assert d1.values.shape == (96, 60) and d1.values.dtype == np.float32
    assert np.isfinite(d1.values).all()
    np.testing.assert_array_equal(d1.values, d2.values)
    for i, s in enumerate(DescriptionConfig().voxel_sizes_m):
        codes = encode_patches(model.encoder, voxel_patches(sample_scan.points, kp.xyz, s), dtype=describer.dtype)
        np.testing.assert_array_equal(d1.values[:, 20 * i : 20 * (i + 1)], codes)
    empty = Describer(model).describe(sample_scan, _keypoints(np.zeros((0, 3))))
    assert empty.values.shape == (0, 60) and empty.values.dtype == np.float32


def test_describe_batch_equals_single(sample_scan: Scan) -> None:
    torch.manual_seed(5)
    enc = Encoder3D("tanh").eval()
    other = Scan(1, 0.1, sample_scan.points[::2] + 0.05, sample_scan.intensity[::2])
    kps = [
        _keypoints(_far_keypoints(sample_scan, 40, seed=8)),
        _keypoints(np.zeros((0, 3))),
        _keypoints(_far_keypoints(other, 30, seed=9)),
    ]
    scans = [sample_scan, sample_scan, other]
    # float32: bf16 kernels may round differently with the batch's size and make-up
    desc = Describer(enc, DescriptionConfig(dtype="float32"), patch_layout="wrapped", max_voxels=496)
    batch = desc.describe_batch(scans, kps)
    for scan, kp, got in zip(scans, kps, batch):
        np.testing.assert_allclose(got.values, desc.describe(scan, kp).values, atol=1e-6, rtol=0)
    assert [b.values.shape for b in batch] == [(40, 60), (0, 60), (30, 60)]
    with pytest.raises(ConfigError, match="keypoint sets"):
        desc.describe_batch(scans, kps[:2])


def test_sparse_patches_select_and_concatenate() -> None:
    rng = np.random.default_rng(10)
    pts = rng.uniform(-2, 2, (500, 3))
    a = voxel_patches(pts, pts[:4], 0.16)
    b = voxel_patches(pts, pts[4:7], 0.16)
    both = SparsePatches.concatenate([a, b])
    np.testing.assert_array_equal(both.to_dense(), np.concatenate([a.to_dense(), b.to_dense()]))
    np.testing.assert_array_equal(both.select(np.array([5, 0])).to_dense(), both.to_dense()[[5, 0]])
    far = voxel_patches(pts, np.array([[50.0, 0.0, 0.0]]), 0.16)  # an empty patch
    assert far.count == 1 and len(far.patch) == 0
    mixed = SparsePatches.concatenate([a, far, b])
    pick = mixed.select(np.array([6, 4, 0, 2]))
    np.testing.assert_array_equal(pick.to_dense(), mixed.to_dense()[[6, 4, 0, 2]])
    assert np.all(np.diff(pick.patch) >= 0)  # ascending patches, each patch's cells in flat order
    for k in range(pick.count):
        assert np.all(np.diff(pick.flat[pick.patch == k]) > 0)


# ------------------------------------------------------------------------------------- precision
def test_resolve_dtype() -> None:
    from caelo_graph.frontend.description import native_bf16, resolve_dtype

    assert resolve_dtype("float32") == "float32" and resolve_dtype("bfloat16") == "bfloat16"
    assert resolve_dtype("auto") == ("bfloat16" if native_bf16("cpu") else "float32")
    with pytest.raises(ConfigError, match="dtype"):
        resolve_dtype("float16")
    with pytest.raises(ConfigError, match="dtype"):
        Describer(_encoder("relu"), DescriptionConfig(dtype="half"))  # type: ignore[arg-type]
    assert Describer(_encoder("relu"), DescriptionConfig(dtype="auto")).dtype == resolve_dtype("auto")


def test_bf16_copy_follows_weight_updates(sample_scan: Scan) -> None:
    """The cached bf16 twin of the encoder is rebuilt when the float32 weights change in place."""
    enc = _encoder("relu", seed=8)
    patches = voxel_patches(sample_scan.points, _far_keypoints(sample_scan, 32, seed=2), 0.16)
    a = encode_patches(enc, patches, dtype="bfloat16")
    with torch.no_grad():
        enc.fc2.bias.add_(1.0)
    b = encode_patches(enc, patches, dtype="bfloat16")
    np.testing.assert_allclose(b - a, 1.0, atol=2e-2)


@pytest.mark.slow
def test_bf16_descriptors_match_like_float32(sample_root: Path) -> None:
    """Shipped weights, two consecutive real scans: bf16 codes stay close to float32 and pick the
    same nearest-neighbour matches (what the odometry uses) for almost every keypoint."""
    from caelo_graph.frontend.detection import Detector, default_model
    from caelo_graph.io.kitti import KittiSequence

    seq = KittiSequence(sample_root, "00")
    det = Detector(default_model())
    scans = [seq[0], seq[1]]
    kps = [det.detect(s)[0] for s in scans]
    d32 = [Describer(table2(), DescriptionConfig(dtype="float32")).describe(s, k).values for s, k in zip(scans, kps)]
    d16 = [Describer(table2(), DescriptionConfig(dtype="bfloat16")).describe(s, k).values for s, k in zip(scans, kps)]
    scale = np.abs(d32[0]).max()
    np.testing.assert_allclose(d16[0], d32[0], atol=2e-2 * scale, rtol=0)

    def nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).argmin(1)

    agree = np.mean(nn(d16[1], d16[0]) == nn(d32[1], d32[0]))
    assert agree >= 0.97, f"bf16 and float32 agree on {agree:.1%} of the nearest neighbours"


@pytest.mark.slow
def test_int8_descriptors_match_like_float32(sample_root: Path) -> None:
    """dtype int8 (opt-in): shipped weights, real pairs of the sample (frames 0-1 and 10-11): the
    codes stay within a few per cent of float32's range and keep >= 97 % of its nearest-neighbour
    matches, as the bf16 path is held; the compiled and torch paths give the same int8 codes."""
    from caelo_graph.frontend.detection import Detector, default_model
    from caelo_graph.io.kitti import KittiSequence

    seq = KittiSequence(sample_root, "00")
    det = Detector(default_model())
    d32 = Describer(table2(), DescriptionConfig(dtype="float32"))
    d8 = Describer(table2(), DescriptionConfig(dtype="int8"), use_numba=True)
    for first in (0, 10):
        scans = [seq[first], seq[first + 1]]
        kps = [det.detect(s)[0] for s in scans]
        a = [d32.describe(s, k).values for s, k in zip(scans, kps)]
        b = [d8.describe(s, k).values for s, k in zip(scans, kps)]
        np.testing.assert_allclose(b[0], a[0], atol=5e-2 * np.abs(a[0]).max(), rtol=0)
        assert not np.array_equal(b[0], a[0])  # the int8 path ran

        def nn(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1).argmin(1)

        agree = np.mean(nn(b[1], b[0]) == nn(a[1], a[0]))
        assert agree >= 0.97, f"int8 and float32 agree on {agree:.1%} of the nearest neighbours"
    torch_path = Describer(table2(), DescriptionConfig(dtype="int8"), use_numba=False).describe(scans[0], kps[0])
    np.testing.assert_allclose(torch_path.values, b[0], atol=1e-5, rtol=0)


def test_int8_refuses_tanh_encoders(sample_scan: Scan) -> None:
    patches = voxel_patches(sample_scan.points, _far_keypoints(sample_scan, 4, seed=3), 0.16)
    with pytest.raises(ConfigError, match="int8 needs a ReLU encoder"):
        encode_patches(_encoder("tanh"), patches, dtype="int8")


def test_encoder_batches_take_few_shapes(sample_scan: Scan) -> None:
    """Batches are padded to multiples of SHAPE_STEP (oneDNN caches a kernel per shape: ever-new
    shapes grew the process ~2 MB a frame); the padding does not change the codes."""
    from caelo_graph.frontend.description import SHAPE_STEP

    enc = _encoder("relu", seed=12)
    seen: list[int] = []
    tail = enc.tail
    enc.tail = lambda p1: (seen.append(p1.shape[0]), tail(p1))[1]  # type: ignore[method-assign]
    centers = _far_keypoints(sample_scan, 300, seed=13)
    want: list[int] = []
    for k in (1, 37, 130, 300):
        patches = voxel_patches(sample_scan.points, centers[:k], 0.16)
        u = unique_patches(patches)[0].count
        want += [256] * (u // 256) + ([-(-(u % 256) // SHAPE_STEP) * SHAPE_STEP] if u % 256 else [])
        got = encode_patches(enc, patches, batch_size=256)
        n = len(seen)
        np.testing.assert_allclose(got, encode_dense(enc, patches), atol=1e-5, rtol=0)
        del seen[n:]  # the dense reference's own batches
    assert seen == want and set(seen) <= {SHAPE_STEP, 2 * SHAPE_STEP}


def test_keypoints_sharing_a_voxel_share_a_patch(sample_scan: Scan) -> None:
    """describe() builds one patch per distinct keypoint voxel: the same descriptors as one patch
    per keypoint (float32), also for keypoints that share a voxel at some scales only."""
    enc = _encoder("relu", seed=14)
    base = _far_keypoints(sample_scan, 40, seed=15)
    rng = np.random.default_rng(16)
    near = base[:25] + rng.uniform(-0.03, 0.03, (25, 3))  # same 0.64 m voxel mostly, not 0.02 m
    xyz = np.concatenate([base, near, base[:5]])
    cfg = DescriptionConfig(dtype="float32")
    got = Describer(enc, cfg).describe(sample_scan, _keypoints(xyz)).values
    want = np.concatenate(
        [encode_patches(enc, voxel_patches(sample_scan.points, xyz, s)) for s in cfg.voxel_sizes_m], axis=1
    )
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    per_keypoint = Describer(enc, cfg).patches(sample_scan.points, xyz)
    for (uniq, inverse), full in zip(Describer(enc, cfg).distinct_patches(sample_scan.points, xyz), per_keypoint):
        np.testing.assert_array_equal(uniq.select(inverse).to_dense(), full.to_dense())
    v64 = np.floor(xyz / 0.64).astype(np.int64)
    assert len(np.unique(v64, axis=0)) < len(xyz) - 10  # the case is exercised


def test_points_beyond_the_int64_voxel_range_are_ignored(sample_scan: Scan) -> None:
    centers = _far_keypoints(sample_scan, 16, seed=17)
    far = np.array([[1e25, 0.0, 0.0], [-3e24, 2.0, 1.0], [0.0, 0.0, 9e23]])
    for s in (0.02, 0.64):
        a = voxel_patches(sample_scan.points, centers, s)
        b = voxel_patches(np.concatenate([sample_scan.points, far]), centers, s)
        np.testing.assert_array_equal(a.to_dense(), b.to_dense())


def test_describe_works_in_a_forked_child(sample_scan: Scan) -> None:
    """The patch thread pool is rebuilt after fork (a child inherits no threads)."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform")
    enc = _encoder("relu", seed=18)
    kp = _keypoints(_far_keypoints(sample_scan, 8, seed=19))
    want = Describer(enc, DescriptionConfig(dtype="float32")).describe(sample_scan, kp).values
    with mp.get_context("fork").Pool(1) as pool:
        got = pool.apply_async(_describe_in_child, (enc, sample_scan, kp)).get(timeout=60)
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)


def _describe_in_child(enc: Encoder3D, scan: Scan, kp: Keypoints) -> np.ndarray:
    torch.set_num_threads(1)
    return Describer(enc, DescriptionConfig(dtype="float32")).describe(scan, kp).values
