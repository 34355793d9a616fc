"""An int8 twin of the 3D CAE encoder's dense layers 3-6 (``description.dtype = "int8"``, opt-in).

Layers 3 and 5 (the two dense 3x3x3 convolutions, most of the description time) run as oneDNN
int8 convolutions with the ReLU fused, layer 4's MaxPool on the uint8 values; layers 7-8 (the
fully connected ones) stay float32. Weights: int8, one scale per output channel. Activations:
uint8 with fixed scales, calibrated once per encoder on the bundled KITTI sample's patches (a
seeded choice of points of its first scan at the paper's three voxel sizes), so that a patch's
code never depends on the other patches of a run; values above the calibrated range saturate.

Measured on AVX2 (no VNNI), one thread, 256 patches: layer 3 12.6 -> 4.7 ms, layer 5 5.9 -> 1.8
ms against float32 oneDNN; torch's fbgemm / x86 engines are slower than float32 there, so the
twin always uses the oneDNN engine. Codes move by a few per cent of their range; the nearest
-neighbour matches the odometry uses are held to >= 97 % of float32's in tests/test_description.py.
ReLU encoders only (tanh has no fused int8 form here).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
import torch

from caelo_graph.errors import ConfigError
from caelo_graph.models.cae3d import Encoder3D

CALIBRATION_PATCHES = 128  # per voxel size
CALIBRATION_SEED = 0
CALIBRATION_VOXELS_M = (0.02, 0.16, 0.64)


def _uint8_scale(x: torch.Tensor) -> float:
    return max(float(x.max()), 1e-6) / 255.0


class Int8Tail:
    """``tail`` as :meth:`Encoder3D.tail`'s: the first pooled map (B, 8, 8, 8, 8) float32 -> (B, 20)
    codes float32, through int8 layers 3-6. ``p1``: calibration maps (float32, as the tail takes)."""

    def __init__(self, encoder: Encoder3D, p1: torch.Tensor) -> None:
        import torch.ao.nn.intrinsic.quantized as nniq

        if next(encoder.parameters()).device.type != "cpu":
            raise ConfigError("description.dtype int8 runs on the CPU only")
        if encoder.activation != "relu":
            raise ConfigError("description.dtype int8 needs a ReLU encoder, this one is tanh")
        torch.backends.quantized.engine = "onednn"
        self.encoder = encoder
        with torch.inference_mode():
            h3 = torch.relu(encoder.conv2(p1))
            p2 = encoder.pool(h3)
            h5 = torch.relu(encoder.conv3(p2))
        self.in_scale = _uint8_scale(p1)
        with warnings.catch_warnings():  # torch marks the quantized tensor API as deprecated
            warnings.simplefilter("ignore", UserWarning)
            self.conv2 = self._conv(nniq.ConvReLU3d, encoder.conv2, _uint8_scale(h3))
            self.conv3 = self._conv(nniq.ConvReLU3d, encoder.conv3, _uint8_scale(h5))

    @staticmethod
    def _conv(kind: Callable, conv: torch.nn.Conv3d, out_scale: float) -> torch.nn.Module:
        w = conv.weight.detach().float()
        scales = (w.abs().amax(dim=(1, 2, 3, 4)) / 127.0).clamp_min(1e-12).double()
        zeros = torch.zeros(w.shape[0], dtype=torch.long)
        q = kind(conv.in_channels, conv.out_channels, conv.kernel_size, padding=conv.padding)
        q.set_weight_bias(torch.quantize_per_channel(w, scales, zeros, 0, torch.qint8), conv.bias.detach().float())
        q.scale, q.zero_point = out_scale, 0
        return q.eval()

    def tail(self, p1: torch.Tensor) -> torch.Tensor:
        enc = self.encoder
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            x = torch.quantize_per_tensor(p1.float(), self.in_scale, 0, torch.quint8)
            h = self.conv3(torch.nn.functional.max_pool3d(self.conv2(x), 2)).dequantize()
        h = torch.relu(enc.fc1(h.flatten(1)))
        return enc.fc2(h)


def calibration_maps(encoder: Encoder3D) -> torch.Tensor:
    """Layer 2's pooled maps (N, 8, 8, 8, 8) of the calibration patches (see the module notes)."""
    from caelo_graph.frontend.description import SparsePatches, layer1_pooled, voxel_patches
    from caelo_graph.io.kitti import SAMPLE_ROOT, KittiSequence

    points = KittiSequence(SAMPLE_ROOT, "00")[0].points
    rng = np.random.default_rng(CALIBRATION_SEED)
    centres = points[rng.choice(len(points), CALIBRATION_PATCHES, replace=False), :3]
    parts = [voxel_patches(points, centres, s) for s in CALIBRATION_VOXELS_M]
    with torch.inference_mode():
        return layer1_pooled(encoder, SparsePatches.concatenate(parts), torch.device("cpu"))


def int8_tail(encoder: Encoder3D) -> Int8Tail:
    """The int8 twin of ``encoder`` (calibrated on the bundled sample; not cached here)."""
    return Int8Tail(encoder, calibration_maps(encoder))
