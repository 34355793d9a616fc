#!/usr/bin/env python3
"""Port the CAE-LO authors' released Keras weights into this project's torch modules.

    python scripts/import_keras_weights.py [--src ../shared/anchors/cae-lo-trained] [--out anchors_ported]

Reads, with h5py (Keras 2.2.4 full-model files, ``model_weights/<layer>/<layer>/{kernel:0,bias:0}``):

- ``AE4SphericalRingPC.h5`` (Table 1, the whole 2D CAE) -> :class:`CAE2D`, saved as ``cae2d_authors.pt``.
  ``SphericalRingPCRespondLayer.h5`` (its first two layers) is checked to hold the same response layer.
- ``EncoderModel4VoxelPatch.h5`` (Table 2's encoder, tanh in every layer including the 20-D code) ->
  ``CAE3D(activation="tanh").encoder``, saved as ``cae3d_authors.pt``. The authors released no decoder:
  the decoder in the file is torch's default initialisation under ``torch.manual_seed(seed)``, unused by
  description (``encode`` only).

Conversions (Keras, TensorFlow backend, channels last):

- Conv kernels are stored (kh, kw, [kd,] in, out) and applied as a cross-correlation, as torch does,
  so they are transposed to torch's (out, in, k...) and not flipped.
- 'same' padding with odd kernels and stride 1 is torch's ``padding=k // 2``; 'same' max pooling of
  even sizes (64x1792, 16^3 and their halves) equals torch's ``MaxPool(2)``; ``UpSampling2D`` is
  'nearest', as torch's ``Upsample(mode="nearest")``.
- ``Flatten`` is channels-last: ``dense_1``'s (2048, 200) kernel rows run in (d, h, w, c) order of the
  (4, 4, 4, 32) map, torch flattens (c, d, h, w); the rows are permuted accordingly.
- Dense kernels are (in, out), torch ``Linear.weight`` is (out, in): transposed.

The ported weights are a reference to compare against (the repository states no licence): they are
written outside the package (``--out``, default ``anchors_ported/`` at the repo root, git-ignored) and
must never be shipped. ``tests/test_keras_port.py`` checks the port against a numpy evaluation of the
Keras layers on real KITTI inputs.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from caelo_graph.errors import WeightsError
from caelo_graph.models.cae2d import CAE2D
from caelo_graph.models.cae3d import CAE3D
from caelo_graph.models.loading import save_weights

log = logging.getLogger("import_keras_weights")

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SRC = REPO_ROOT.parent / "shared" / "anchors" / "cae-lo-trained"
DEFAULT_OUT = REPO_ROOT / "anchors_ported"
SOURCE = "CAE-LO authors' release (reference only, not shipped)"

AE2D_FILE = "AE4SphericalRingPC.h5"
RESPONSE_FILE = "SphericalRingPCRespondLayer.h5"
ENCODER3D_FILE = "EncoderModel4VoxelPatch.h5"

# Keras layer name -> (torch attribute path, expected Keras activation)
CAE2D_LAYERS = {
    "conv2d_1": ("conv1", "relu"),
    "conv2d_2": ("conv2", "relu"),
    "conv2d_3": ("conv3", "relu"),
    "conv2d_4": ("conv4", "relu"),
    "conv2d_5": ("conv5", "relu"),
    "conv2d_6": ("conv6", "linear"),
}
ENCODER3D_LAYERS = {
    "conv3d_1": ("encoder.conv1", "tanh"),
    "conv3d_2": ("encoder.conv2", "tanh"),
    "conv3d_3": ("encoder.conv3", "tanh"),
    "dense_1": ("encoder.fc1", "tanh"),
    "dense_2": ("encoder.fc2", "tanh"),
}


def read_keras_weights(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Every layer's arrays of a Keras HDF5 file: ``{layer: {"kernel": ..., "bias": ...}}`` (float32).

    Layers without weights (input, pooling, flatten) are left out.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: Keras weights file not found")
    out: dict[str, dict[str, np.ndarray]] = {}
    with h5py.File(path, "r") as f:
        root = f.get("model_weights", f)
        for layer in root.attrs.get("layer_names", list(root.keys())):
            layer = layer.decode() if isinstance(layer, bytes) else str(layer)
            names = root[layer].attrs.get("weight_names", [])
            arrays: dict[str, np.ndarray] = {}
            for name in names:
                name = name.decode() if isinstance(name, bytes) else str(name)
                key = name.split("/")[-1].split(":")[0]  # "conv2d_1/kernel:0" -> "kernel"
                arrays[key] = np.asarray(root[layer][name][()])
            if arrays:
                out[layer] = arrays
    return out


def keras_layer_configs(path: str | Path) -> dict[str, dict[str, Any]]:
    """``{layer name: {"class_name": ..., **config}}`` from the file's ``model_config`` attribute."""
    with h5py.File(path, "r") as f:
        raw = f.attrs["model_config"]
    cfg = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    return {
        layer["config"]["name"]: {"class_name": layer["class_name"], **layer["config"]}
        for layer in cfg["config"]["layers"]
    }


def conv_kernel_to_torch(kernel: np.ndarray) -> np.ndarray:
    """Keras (k1, ..., kn, in, out) -> torch (out, in, k1, ..., kn); no flip (both cross-correlate)."""
    n = kernel.ndim - 2
    return np.ascontiguousarray(np.transpose(kernel, (n + 1, n, *range(n))))


def dense1_kernel_to_torch(kernel: np.ndarray, spatial: tuple[int, int, int], channels: int) -> np.ndarray:
    """Keras dense kernel after a channels-last Flatten, (D*H*W*C, out) with rows in (d, h, w, c)
    order -> torch ``Linear.weight`` (out, C*D*H*W) with columns in torch's (c, d, h, w) flatten order."""
    d, h, w = spatial
    k = kernel.reshape(d, h, w, channels, kernel.shape[1])
    k = np.transpose(k, (3, 0, 1, 2, 4)).reshape(channels * d * h * w, kernel.shape[1])
    return np.ascontiguousarray(k.T)


def _module(model: torch.nn.Module, dotted: str) -> torch.nn.Module:
    m = model
    for part in dotted.split("."):
        m = getattr(m, part)
    return m


def _set(param: torch.Tensor, value: np.ndarray, what: str) -> None:
    if tuple(param.shape) != value.shape:
        raise WeightsError(f"{what}: Keras shape {value.shape} does not fit torch {tuple(param.shape)}")
    with torch.no_grad():
        param.copy_(torch.from_numpy(value.astype(np.float32)))


def _check_activations(path: Path, layers: dict[str, tuple[str, str]]) -> None:
    configs = keras_layer_configs(path)
    for name, (_, act) in layers.items():
        got = configs.get(name, {}).get("activation")
        if got != act:
            raise WeightsError(f"{path}: layer {name} has activation {got!r}, the port expects {act!r}")
    for name, c in configs.items():
        if c.get("padding") not in (None, "same"):
            raise WeightsError(f"{path}: layer {name} has padding {c.get('padding')!r}, expected 'same'")
        if c.get("class_name", "").startswith("UpSampling") and c.get("interpolation", "nearest") != "nearest":
            raise WeightsError(f"{path}: layer {name} is not nearest-neighbour upsampling")


def port_cae2d(path: str | Path) -> CAE2D:
    """``AE4SphericalRingPC.h5`` (or the response-layer file, which fills only conv1-2) -> CAE2D."""
    path = Path(path)
    weights = read_keras_weights(path)
    layers = {k: v for k, v in CAE2D_LAYERS.items() if k in weights}
    if "conv2d_1" not in layers or "conv2d_2" not in layers:
        raise WeightsError(f"{path}: no conv2d_1/conv2d_2 layers, not a CAE-LO 2D CAE file")
    _check_activations(path, layers)
    model = CAE2D()
    for name, (attr, _) in layers.items():
        mod = _module(model, attr)
        _set(mod.weight, conv_kernel_to_torch(weights[name]["kernel"]), f"{path}:{name}")
        _set(mod.bias, weights[name]["bias"], f"{path}:{name}")
    return model.eval()


def port_cae3d_encoder(path: str | Path, seed: int = 0) -> CAE3D:
    """``EncoderModel4VoxelPatch.h5`` -> ``CAE3D(activation="tanh")`` with the ported encoder.

    The decoder is torch's default initialisation under ``torch.manual_seed(seed)`` (the authors
    released no decoder); only ``encode`` is meaningful.
    """
    path = Path(path)
    weights = read_keras_weights(path)
    missing = [k for k in ENCODER3D_LAYERS if k not in weights]
    if missing:
        raise WeightsError(f"{path}: missing layers {missing}, not a CAE-LO 3D encoder file")
    _check_activations(path, ENCODER3D_LAYERS)
    torch.manual_seed(seed)
    model = CAE3D(activation="tanh")
    for name, (attr, _) in ENCODER3D_LAYERS.items():
        mod = _module(model, attr)
        k = weights[name]["kernel"]
        if name == "dense_1":
            value = dense1_kernel_to_torch(k, (4, 4, 4), 32)
        elif name.startswith("dense"):
            value = np.ascontiguousarray(k.T)
        else:
            value = conv_kernel_to_torch(k)
        _set(mod.weight, value, f"{path}:{name}")
        _set(mod.bias, weights[name]["bias"], f"{path}:{name}")
    return model.eval()


def import_all(src: str | Path, out: str | Path, seed: int = 0) -> dict[str, Path]:
    """Port the three files of ``src`` and write ``cae2d_authors.pt`` and ``cae3d_authors.pt`` in ``out``."""
    src, out = Path(src), Path(out)
    cae2d = port_cae2d(src / AE2D_FILE)
    response = read_keras_weights(src / RESPONSE_FILE)
    full = read_keras_weights(src / AE2D_FILE)
    for layer in ("conv2d_1", "conv2d_2"):
        for key in ("kernel", "bias"):
            if not np.array_equal(response[layer][key], full[layer][key]):
                raise WeightsError(f"{src / RESPONSE_FILE}: {layer} differs from {AE2D_FILE}")
    cae3d = port_cae3d_encoder(src / ENCODER3D_FILE, seed=seed)
    paths = {
        "cae2d": save_weights(
            cae2d, out / "cae2d_authors.pt", "cae2d",
            meta={"source": SOURCE, "file": AE2D_FILE, "activation": "relu"},
        ),
        "cae3d": save_weights(
            cae3d, out / "cae3d_authors.pt", "cae3d",
            meta={
                "source": SOURCE, "file": ENCODER3D_FILE, "activation": "tanh",
                "decoder": f"untrained (torch default init, seed {seed}); use encode() only",
            },
        ),
    }
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", type=Path, default=DEFAULT_SRC, help="folder with the authors' .h5 files")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (keep it out of the package)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the untrained 3D decoder")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        paths = import_all(a.src, a.out, a.seed)
    except WeightsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    for arch, p in paths.items():
        print(f"{arch}: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
