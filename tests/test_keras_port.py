"""The torch port of the authors' Keras weights against a direct numpy evaluation of the Keras layers.

The reference reads the .h5 arrays with h5py and evaluates the layers channels-last, as Keras does
(cross-correlation, 'same' padding, max pooling, nearest upsampling, channels-last flatten), on real
inputs: a KITTI scan's spherical ring crop for the 2D CAE and voxel patches cut from the same scan for
the 3D encoder. The port matches to 1e-5.
"""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared"
ANCHORS = SHARED / "anchors" / "cae-lo-trained"
RAW_SCAN = SHARED / "data" / "kitti_raw_sample" / "sequences" / "00" / "velodyne" / "000000.bin"

pytestmark = [
    pytest.mark.shared,
    pytest.mark.skipif(
        not (ANCHORS / "AE4SphericalRingPC.h5").is_file() or not RAW_SCAN.is_file(),
        reason="needs ../shared/anchors/cae-lo-trained and ../shared/data/kitti_raw_sample",
    ),
]


def _script():
    spec = importlib.util.spec_from_file_location("import_keras_weights", REPO / "scripts" / "import_keras_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


# ---------------------------------------------------------------- numpy Keras layers (channels last)


def np_conv_same(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Keras ConvND, stride 1, 'same', cross-correlation. x (B, *S, Cin); kernel (*K, Cin, Cout)."""
    ks = kernel.shape[:-2]
    pads = [(0, 0)] + [(k // 2, k // 2) for k in ks] + [(0, 0)]
    xp = np.pad(x, pads)
    spatial = x.shape[1:-1]
    out = np.zeros((*x.shape[:-1], kernel.shape[-1]), dtype=np.float64)
    for off in itertools.product(*[range(k) for k in ks]):
        sl = (slice(None),) + tuple(slice(o, o + s) for o, s in zip(off, spatial)) + (slice(None),)
        out += xp[sl] @ kernel[off]
    return out + bias


def np_maxpool2(x: np.ndarray) -> np.ndarray:
    """Keras MaxPoolingND(2), even sizes ('same' = 'valid' there)."""
    n = x.ndim - 2
    shape = [x.shape[0]]
    for s in x.shape[1:-1]:
        shape += [s // 2, 2]
    return x.reshape(*shape, x.shape[-1]).max(axis=tuple(2 + 2 * i for i in range(n)))


def np_upsample2(x: np.ndarray) -> np.ndarray:
    """Keras UpSampling2D(2), nearest."""
    return np.repeat(np.repeat(x, 2, axis=1), 2, axis=2)


def relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def keras_cae2d(w: dict, x: np.ndarray, response_only: bool = False) -> np.ndarray:
    """AE4SphericalRingPC evaluated in numpy. x (B, H, W, 3) -> (B, H, W, 3) (or (B, H, W, 8))."""
    c = lambda name, h: np_conv_same(h, w[name]["kernel"].astype(np.float64), w[name]["bias"].astype(np.float64))
    h = relu(c("conv2d_2", relu(c("conv2d_1", x))))
    if response_only:
        return h
    h = relu(c("conv2d_3", np_maxpool2(h)))
    h = relu(c("conv2d_4", np_maxpool2(h)))
    h = relu(c("conv2d_5", np_upsample2(h)))
    return c("conv2d_6", np_upsample2(h))


def keras_encoder3d(w: dict, x: np.ndarray) -> np.ndarray:
    """EncoderModel4VoxelPatch evaluated in numpy. x (B, 16, 16, 16, 1) -> (B, 20); tanh everywhere."""
    f64 = lambda name: (w[name]["kernel"].astype(np.float64), w[name]["bias"].astype(np.float64))
    h = np_maxpool2(np.tanh(np_conv_same(x, *f64("conv3d_1"))))
    h = np_maxpool2(np.tanh(np_conv_same(h, *f64("conv3d_2"))))
    h = np.tanh(np_conv_same(h, *f64("conv3d_3")))
    h = h.reshape(len(h), -1)  # channels-last flatten: (d, h, w, c)
    k1, b1 = f64("dense_1")
    k2, b2 = f64("dense_2")
    return np.tanh(np.tanh(h @ k1 + b1) @ k2 + b2)


# ---------------------------------------------------------------- real inputs


def _scan_points() -> np.ndarray:
    return np.fromfile(RAW_SCAN, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def _ring_crop(points: np.ndarray) -> np.ndarray:
    """(64, 1792, 3) float32 xyz crop of the spherical ring (eq. 1-2), as the pipeline feeds the CAE."""
    from caelo_graph.config import ProjectionConfig
    from caelo_graph.frontend.projection import cae_input, project_scan

    cfg = ProjectionConfig()
    chw = cae_input(project_scan(points, cfg), cfg)
    return np.transpose(np.asarray(chw), (1, 2, 0)).astype(np.float32)


def _voxel_patches(points: np.ndarray, centers: np.ndarray, voxel: float) -> np.ndarray:
    """(K, 16, 16, 16) float64 binary occupancy, centred layout: offsets -8..7 -> slots 0..15."""
    out = np.zeros((len(centers), 16, 16, 16))
    cv = np.floor(centers / voxel).astype(np.int64)
    pv = np.floor(points / voxel).astype(np.int64)
    for k, c in enumerate(cv):
        off = pv - c + 8
        ok = np.all((off >= 0) & (off < 16), axis=1)
        o = off[ok]
        out[k, o[:, 0], o[:, 1], o[:, 2]] = 1.0
    return out


@pytest.fixture(scope="module")
def ported(tmp_path_factory):
    mod = _script()
    out = tmp_path_factory.mktemp("ported")
    paths = mod.import_all(ANCHORS, out)
    return mod, paths


# ---------------------------------------------------------------- tests


def test_cae2d_port_matches_numpy_on_real_ring(ported):
    mod, paths = ported
    from caelo_graph.models.loading import load_cae2d

    w = mod.read_keras_weights(ANCHORS / "AE4SphericalRingPC.h5")
    crop = _ring_crop(_scan_points())
    assert crop.shape == (64, 1792, 3) and (np.abs(crop).sum(-1) > 0).mean() > 0.5
    x = crop[None].astype(np.float64)
    ref = keras_cae2d(w, x)[0]  # (64, 1792, 3)
    ref_resp = keras_cae2d(w, x, response_only=True)[0]

    model = load_cae2d(paths["cae2d"]).double()
    xt = torch.from_numpy(np.transpose(x, (0, 3, 1, 2)).copy())
    with torch.inference_mode():
        got = model(xt)[0].permute(1, 2, 0).numpy()
        got_resp = model.response(xt)[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got_resp, ref_resp, atol=1e-5, rtol=0)
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
    assert np.abs(ref).max() > 1.0  # a real, non-trivial output

    # float32 (as the pipeline runs it) agrees to float32 precision
    model32 = load_cae2d(paths["cae2d"])
    with torch.inference_mode():
        got32 = model32(xt.float())[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got32, ref, atol=1e-5 * max(1.0, np.abs(ref).max()), rtol=1e-5)


def test_response_file_matches_the_full_autoencoder(ported):
    mod, _ = ported
    w_resp = mod.read_keras_weights(ANCHORS / "SphericalRingPCRespondLayer.h5")
    crop = _ring_crop(_scan_points())[:, :256]
    x = crop[None].astype(np.float64)
    ref = keras_cae2d(w_resp, x, response_only=True)[0]
    model = mod.port_cae2d(ANCHORS / "SphericalRingPCRespondLayer.h5").double()
    with torch.inference_mode():
        got = model.response(torch.from_numpy(np.transpose(x, (0, 3, 1, 2)).copy()))[0]
    np.testing.assert_allclose(got.permute(1, 2, 0).numpy(), ref, atol=1e-5, rtol=0)


def test_encoder3d_port_matches_numpy_on_real_patches(ported):
    mod, paths = ported
    from caelo_graph.models.loading import load_cae3d

    w = mod.read_keras_weights(ANCHORS / "EncoderModel4VoxelPatch.h5")
    pts = _scan_points()
    r = np.linalg.norm(pts, axis=1)
    rng = np.random.default_rng(0)
    centers = pts[rng.choice(np.flatnonzero((r > 10) & (r < 40)), size=24, replace=False)]
    patches = np.concatenate([_voxel_patches(pts, centers, s) for s in (0.02, 0.16, 0.64)])
    occ = patches.reshape(len(patches), -1).mean(1)
    assert occ.max() > 0.01 and occ.min() > 0  # real, sparse, non-empty patches

    ref = keras_encoder3d(w, patches[..., None])
    model = load_cae3d(paths["cae3d"]).double()
    assert model.encoder.activation == "tanh"
    with torch.inference_mode():
        got = model.encode(torch.from_numpy(patches[:, None].copy())).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
    assert np.std(ref, axis=0).max() > 1e-3  # codes differ between patches

    # The dense_1 row permutation matters: the naive transpose gives different codes.
    naive = model.encoder.fc1.weight.detach().clone()
    with torch.no_grad():
        model.encoder.fc1.weight.copy_(torch.from_numpy(w["dense_1"]["kernel"].T.astype(np.float64)))
        bad = model.encode(torch.from_numpy(patches[:, None].copy())).numpy()
        model.encoder.fc1.weight.copy_(naive)
    assert np.abs(bad - ref).max() > 1e-3


def test_port_rejects_a_wrong_file(ported, tmp_path):
    mod, _ = ported
    from caelo_graph.errors import WeightsError

    with pytest.raises(WeightsError, match="EncoderModel4VoxelPatch.h5"):
        mod.port_cae2d(ANCHORS / "EncoderModel4VoxelPatch.h5")
    with pytest.raises(WeightsError, match="not found"):
        mod.read_keras_weights(tmp_path / "missing.h5")
