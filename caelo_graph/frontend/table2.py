"""The Table 2 3D encoder's inference paths (torch): layer 1 straight from the occupied voxels, the
dense rest in float32, bfloat16 or int8, and the compiled layers 1-2 (CAE-LO section 3.3, Table 2).

:func:`caelo_graph.frontend.description.encode_patches` comes here for a Table 2 encoder
(``--set model.cae3d=cae3d.pt``); the default, distilled encoder needs none of it (nor torch on
the CPU). What the fast path does:

- layer 1 (Conv3D on a binary input) + activation + MaxPool straight from the occupied voxels
  (:func:`layer1_pooled`: sums of precomputed kernel-tap tables, 'same' zero padding at the patch
  borders, only near occupied voxels; the rest is the constant ``act(b1)``), so the
  (K, 8, 16^3) layer-1 output is never built, then the dense rest (layers 3-8,
  :meth:`Encoder3D.tail`, which pools before each activation);
- every distinct occupancy pattern once (identical patches are common at 0.02 m and across scales);
- batches padded to a few fixed sizes (so that oneDNN's per-shape kernel cache stays small: a new
  batch size each frame grows the process and slows it), optionally with the dense layers in
  bfloat16.
"""

from __future__ import annotations

import copy
import functools
import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from caelo_graph.errors import ConfigError
from caelo_graph.frontend.patches import SparsePatches, unique_patches
from caelo_graph.models.cae3d import CAE3D, Encoder3D

logger = logging.getLogger(__name__)

CODE_DIM = 20
SHAPE_STEP = 128  # encoder batches are padded to a multiple of this many patches (see encode)


_CORNERS = torch.tensor(
    [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.int64
)


def _block_weight(conv: torch.nn.Conv3d) -> torch.Tensor:
    """(64, 8 * C1) matrix mapping a 4x4x4 input block to layer 1's 2x2x2 outputs.

    A pooled cell ``P`` (per axis) covers the fine outputs ``2P + f``, ``f`` in {0, 1}; with one
    cell of zero padding their inputs are the padded cells ``2P + f + t``, ``t`` in {0, 1, 2}
    (PyTorch's Conv3d is a cross-correlation), i.e. the block of padded cells ``2P .. 2P + 3``.
    Row ``(a, b, c)`` of the block, column ``(f_x, f_y, f_z, channel)`` holds ``W[ch, a - f_x,
    b - f_y, c - f_z]`` where every tap is in {0, 1, 2}, else 0.
    """
    w = conv.weight.detach().to(torch.float32)[:, 0]  # (C1, 3, 3, 3)
    c1 = w.shape[0]
    big = torch.zeros(4, 4, 4, 2, 2, 2, c1, dtype=torch.float32, device=w.device)
    for fx in range(2):
        for fy in range(2):
            for fz in range(2):
                big[fx : fx + 3, fy : fy + 3, fz : fz + 3, fx, fy, fz] = w.permute(1, 2, 3, 0)
    return big.reshape(64, 8 * c1)


_BITS = ((torch.arange(256)[:, None] >> torch.arange(8)[None, :]) & 1).to(torch.float32)  # (256, 8)


def _tap_tables(conv: torch.nn.Conv3d) -> torch.Tensor:
    """(8 * 256, 8 * C1) tables: row ``s * 256 + code`` = layer 1's 2x2x2 pre-activations (no bias)
    due to the occupied cells ``code`` of sub-cube ``s`` of a 4x4x4 block.

    The block is 2x2x2 sub-cubes ``s = (sx, sy, sz)`` of 2x2x2 cells; bit ``a * 4 + b * 2 + c`` of
    ``code`` is cell ``(2 sx + a, 2 sy + b, 2 sz + c)`` of the block (see :func:`_block_weight`).
    """
    wb = _block_weight(conv)  # (64, 8*C1)
    tables = []
    for sx, sy, sz in _CORNERS.tolist():
        rows = [((2 * sx + a) * 4 + 2 * sy + b) * 4 + 2 * sz + c for a, b, c in _CORNERS.tolist()]
        tables.append(_BITS.to(wb.device) @ wb[rows])  # bit a*4+b*2+c is _CORNERS row a*4+b*2+c
    return torch.cat(tables)


@functools.lru_cache(maxsize=8)
def _corner_steps(device: torch.device) -> torch.Tensor:
    """(8,) int64 flat steps ``(dx * 9 + dy) * 9 + dz`` to sub-cube ``s`` in a 9^3 code grid."""
    return torch.tensor(
        [(dx * 9 + dy) * 9 + dz for dx, dy, dz in _CORNERS.tolist()], device=device
    )


@functools.lru_cache(maxsize=8)
def _corner_offsets(device: torch.device) -> torch.Tensor:
    """(8,) int32 ``256 * s``: row offset of sub-cube ``s``'s table in :func:`_tap_tables`."""
    return 256 * torch.arange(8, dtype=torch.int32, device=device)


_DERIVED: dict[tuple[int, str, tuple[int, ...]], tuple[torch.nn.Module, Any]] = {}


def _derived(module: torch.nn.Module, tag: str, build: Callable[[], Any]) -> Any:
    """``build()``, cached per (module, ``tag``) until the module's weights change.

    Keyed by the module's identity and every parameter's version counter (bumped by in-place
    updates such as an optimiser step or ``load_state_dict``), so inference reuses the result.
    Built outside inference mode, so that what it builds can itself key a later ``_derived``.
    """
    key = (id(module), tag, tuple(p._version for p in module.parameters()))
    hit = _DERIVED.get(key)
    if hit is not None and hit[0] is module:
        return hit[1]
    with torch.inference_mode(False), torch.no_grad():
        value = build()
    if len(_DERIVED) >= 16:
        _DERIVED.clear()
    _DERIVED[key] = (module, value)
    return value


def _cached_tap_tables(conv: torch.nn.Conv3d, device: torch.device) -> torch.Tensor:
    """:func:`_tap_tables` of ``conv`` on ``device`` (cached, see :func:`_derived`)."""
    return _derived(conv, f"tap tables {device}", lambda: _tap_tables(conv).to(device))


def _cached_bf16(encoder: Encoder3D) -> Encoder3D:
    """A bfloat16 copy of ``encoder`` for :meth:`Encoder3D.tail` (cached, see :func:`_derived`).

    Casting the weights once is about 2x faster than autocast, which casts them on every call
    (measured: 21 against 47 ms for the tail of 2,345 patches on 2 cores with AMX).
    """
    return _derived(encoder, "bfloat16", lambda: copy.deepcopy(encoder).to(torch.bfloat16).eval())


def _fc1_channels_last(encoder: Encoder3D, channels: int, cells: tuple[int, ...]) -> torch.Tensor:
    """Layer 7's weight (200, 2048) with its columns in the channels-last order (d, h, w, c) of
    layer 5's output instead of Flatten's (c, d, h, w) (cached, see :func:`_derived`)."""
    fc1 = encoder.fc1

    def build() -> torch.Tensor:
        w = fc1.weight.view(fc1.out_features, channels, *cells)
        return w.permute(0, *range(2, 2 + len(cells)), 1).reshape(fc1.out_features, -1).contiguous()

    return _derived(fc1, f"channels-last columns {channels} {cells}", build)


def _tail2_inference(encoder: Encoder3D, p2: torch.Tensor) -> torch.Tensor:
    """:meth:`Encoder3D.tail2` (Table 2 layers 5-8) for inference on a channels-last ``p2``
    (B, 16, 4, 4, 4): the activations in place, and layer 6's Flatten read in the channels-last
    memory order of layer 5's output, with layer 7's columns permuted to match
    (:func:`_fc1_channels_last`), so that no (B, 2048) copy is made. The same function; the
    sums of layer 7 run in another order (the bfloat16 path's codes move by ~1 bfloat16 ulp at
    most, measured 2e-3). Used by both bfloat16 paths of :func:`encode_patches`.
    """
    relu = encoder.activation == "relu"

    def act_(x: torch.Tensor) -> torch.Tensor:
        if not relu:
            return torch.tanh_(x)
        if x.dtype == torch.bfloat16:  # ReLU on the bits: an integer max with 0 (~5x faster)
            x.view(torch.int16).clamp_min_(0)
            return x
        return torch.relu_(x)

    h = act_(encoder.conv3(p2))
    B, C = h.shape[0], h.shape[1]
    flat = h.permute(0, *range(2, h.dim()), 1).reshape(B, -1)  # a view when h is channels-last
    h = torch.nn.functional.linear(flat, _fc1_channels_last(encoder, C, tuple(h.shape[2:])), encoder.fc1.bias)
    code = encoder.fc2(act_(h))
    return code if relu else torch.tanh_(code)


def layer1_pooled(
    encoder: Encoder3D,
    patches: SparsePatches,
    device: str | torch.device = "cpu",
    out_dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Layers 1-2 of Table 2 (Conv3D 3x3x3 'same' + activation, MaxPool 2) on binary patches.

    Computed in float32; ``out_dtype`` (float32 or bfloat16) is only the storage of the result,
    rounded once at the end (as casting the float32 result would).

    Returns (K, C1, 8, 8, 8) ``out_dtype`` on ``device`` (channels-last memory), equal within float
    tolerance to ``encoder.pool(encoder.act(encoder.conv1(dense)))``, without building the
    (K, C1, 16^3) layer-1 output:

    - pooled cell ``P``'s 8 fine outputs read the padded input block ``2P .. 2P + 3`` (per axis),
      which is the 2x2x2 sub-cubes ``P .. P + 1`` of the padded 18^3 patch cut into 9^3 sub-cubes
      of 2^3 cells; each sub-cube's occupancy is one byte;
    - a cell whose 8 sub-cubes are empty sees only layer 1's bias in its 8 fine outputs: it is
      ``act(b1)``;
    - for the others ("active" cells, near occupied voxels) the 8 fine pre-activations are the
      sum of 8 rows of precomputed tap tables (:func:`_tap_tables`, an ``embedding_bag``), then
      max over the 8, plus the bias, then the activation (max commutes with monotone ReLU/tanh).
    """
    conv = encoder.conv1
    S, K = patches.size, patches.count
    if S != 16:
        raise ConfigError(f"the Table 2 encoder takes 16^3 patches, got {S}^3")
    c1 = conv.out_channels
    bias = conv.bias.detach().to(device=device, dtype=torch.float32)
    out = encoder.act(bias).to(out_dtype).expand(K * 512, c1).contiguous()  # channels last
    if len(patches.patch):
        # int32 indices throughout (K * 729 < 2^31 for any batch that fits in memory): ~15 %
        # faster than int64 on the CPU, same values.
        pt = torch.as_tensor(patches.patch.astype(np.int32), device=device)
        sl = torch.as_tensor(patches.slot.astype(np.int32), device=device) + 1  # padded cell
        sub, bit = sl >> 1, sl & 1  # sub-cube in [0, 8], cell in it
        code = torch.zeros(K * 729, dtype=torch.int32, device=device)
        code.index_add_(
            0,
            ((pt * 9 + sub[:, 0]) * 9 + sub[:, 1]) * 9 + sub[:, 2],
            1 << (bit[:, 0] * 4 + bit[:, 1] * 2 + bit[:, 2]),  # distinct bits: the sum is an OR
        )
        code3 = code.view(K, 9, 9, 9)
        occupied = code3 > 0
        # Active: any of the 2x2x2 sub-cubes P .. P + 1 occupied (a separable OR-dilation).
        active = occupied[:, 1:] | occupied[:, :-1]
        active = active[:, :, 1:] | active[:, :, :-1]
        active = active[:, :, :, 1:] | active[:, :, :, :-1]
        cell = active.view(-1).nonzero().squeeze(1)  # (A,) flat k*512 + i*64 + j*8 + l, ascending
        base = (  # the cell's first sub-cube in the 9^3 code grid
            (cell >> 9) * 729 + ((cell >> 6) & 7) * 81 + ((cell >> 3) & 7) * 9 + (cell & 7)
        )
        bag = code[base[:, None] + _corner_steps(code.device)]
        bag += _corner_offsets(code.device)
        tables = _cached_tap_tables(conv, torch.device(device))
        y = torch.nn.functional.embedding_bag(bag, tables, mode="sum")  # (A, 8 fine * C1)
        # Max over the 8 fine outputs by halving (faster on CPU than amax over a middle dim of 8).
        for half in (4 * c1, 2 * c1, c1):
            v = y.view(-1, 2, half)
            y = torch.maximum(v[:, 0], v[:, 1])
        y += bias
        out.index_copy_(0, cell, encoder.act(y).to(out_dtype))
    return out.view(K, 8, 8, 8, c1).permute(0, 4, 1, 2, 3)


def _float_tail(encoder: Encoder3D, dtype: str) -> Any:
    """Layers 3-8 from float32 maps: ``encoder``, or its int8 twin (cached) for ``"int8"``."""
    from caelo_graph.models import quantized  # torch.ao only where int8 is asked for

    return _derived(encoder, "int8", lambda: quantized.int8_tail(encoder)) if dtype == "int8" else encoder


def encode(
    encoder: Encoder3D,
    patches: SparsePatches,
    batch_size: int,
    dtype: str,
    device: str,
    deduplicate: bool = True,
    kernels: Any = None,
) -> np.ndarray:
    """(K, 20) float32 Table 2 codes of ``patches``; see
    :func:`caelo_graph.frontend.description.encode_patches` (which checks the arguments)."""
    dev = torch.device(device)
    pdev = next(encoder.parameters()).device
    if pdev.type != dev.type or (dev.index is not None and pdev.index != dev.index):
        raise ConfigError(f"encoder is on {pdev} but device is {dev}; move it first")
    K = patches.count
    if K == 0:
        return np.zeros((0, CODE_DIM), dtype=np.float32)
    if kernels is not None and dev.type == "cpu":
        return _encode_compiled(kernels, encoder, patches, batch_size, dtype, deduplicate)
    if deduplicate:
        uniq, inverse = unique_patches(patches)
    else:
        uniq, inverse = patches, np.arange(K, dtype=np.int64)
    U, tail = uniq.count, _float_tail(encoder, dtype)
    codes = np.empty((U, CODE_DIM), dtype=np.float32)
    starts = np.searchsorted(uniq.patch, np.arange(0, U + batch_size, batch_size))
    with torch.inference_mode():
        for b, a in enumerate(range(0, U, batch_size)):
            e = min(a + batch_size, U)
            lo, hi = starts[b], starts[b + 1]
            # Pad the batch with empty patches to a multiple of SHAPE_STEP: oneDNN compiles and
            # caches a kernel per input shape, and ever-new shapes cost ~2 MB and ~30 % time each.
            padded = min(-(-(e - a) // SHAPE_STEP) * SHAPE_STEP, max(batch_size, e - a))
            part = SparsePatches(uniq.patch[lo:hi] - a, uniq.slot[lo:hi], padded, uniq.size)
            if dtype == "bfloat16":
                p1 = layer1_pooled(encoder, part, dev, torch.bfloat16)
                tail = _cached_bf16(encoder)
                z = _tail2_inference(tail, tail.act(tail.pool(tail.conv2(p1))))
            else:
                z = tail.tail(layer1_pooled(encoder, part, dev))
            codes[a:e] = z[: e - a].float().cpu().numpy()
    logger.debug("encode_patches: %d patches, %d distinct", K, U)
    return codes[inverse]


def _encode_compiled(
    kernels: Any,
    encoder: Encoder3D,
    patches: SparsePatches,
    batch_size: int,
    dtype: str,
    deduplicate: bool,
) -> np.ndarray:
    """:func:`encode_patches` on the CPU, layers 1-2 in :func:`caelo_graph.kernels.encode_layer12`
    (straight from the occupied cells, in one GIL-free pass; rounded to bfloat16 there for the
    bf16 tail), the distinct patterns from :func:`caelo_graph.kernels.unique_bitmaps`."""
    K = patches.count
    slot = np.ascontiguousarray(patches.slot, dtype=np.int64)
    starts = kernels.patch_starts(np.ascontiguousarray(patches.patch, dtype=np.int64), K)
    if deduplicate:
        reps, inverse = kernels.unique_bitmaps(slot, starts, patches.size)
    else:
        reps = inverse = np.arange(K, dtype=np.int64)
    conv = encoder.conv1
    c1 = conv.out_channels
    tables = _derived(conv, "tap tables numpy", lambda: _tap_tables(conv).cpu().numpy().astype(np.float32))
    b1 = conv.bias.detach().to("cpu", torch.float32)
    v1 = encoder.act(b1).numpy()
    b1 = b1.numpy()
    bf16 = dtype == "bfloat16"
    tail = _cached_bf16(encoder) if bf16 else _float_tail(encoder, dtype)
    U = len(reps)
    codes = np.empty((U, CODE_DIM), dtype=np.float32)
    unused_f = np.empty((0, 512, c1), dtype=np.float32)
    unused_b = np.empty((0, 512, c1), dtype=np.uint16)
    with torch.inference_mode():
        for a in range(0, U, batch_size):
            e = min(a + batch_size, U)
            # Padded to a multiple of SHAPE_STEP (oneDNN's per-shape kernel cache, see above);
            # the padding rows are zeros and their codes are dropped.
            padded = min(-(-(e - a) // SHAPE_STEP) * SHAPE_STEP, max(batch_size, e - a))
            p1 = np.empty((padded, 512, c1), dtype=np.uint16 if bf16 else np.float32)
            p1[e - a :] = 0
            kernels.encode_layer12(
                slot, starts, reps[a:e], tables, b1, v1, encoder.activation == "tanh",
                unused_f if bf16 else p1, p1 if bf16 else unused_b,
            )
            x = torch.from_numpy(p1)
            if bf16:
                x = x.view(torch.bfloat16)
            x = x.view(padded, 8, 8, 8, c1).permute(0, 4, 1, 2, 3)  # channels-last memory
            if bf16 and encoder.activation == "relu":
                # Layer 3 by oneDNN, layer 4 (MaxPool + ReLU, memory-bound: ~1/3 of the bf16
                # dense time in torch) by a compiled integer max on the bfloat16 bits.
                h = tail.conv2(x).permute(0, 2, 3, 4, 1)
                h = h if h.is_contiguous() else h.contiguous()
                pooled = np.empty((padded, 4, 4, 4, h.shape[-1]), dtype=np.int16)
                kernels.pool_relu_bits(h.view(torch.int16).numpy(), pooled)
                p2 = torch.from_numpy(pooled).view(torch.bfloat16).permute(0, 4, 1, 2, 3)
                z = _tail2_inference(tail, p2)
            elif bf16:
                z = _tail2_inference(tail, tail.act(tail.pool(tail.conv2(x))))
            else:
                z = tail.tail(x)  # float32: torch's layers 3-8 (the exact path), or int8
            codes[a:e] = z[: e - a].float().numpy()
    logger.debug("encode_patches: %d patches, %d distinct (compiled layers 1-2)", K, U)
    return codes[inverse]


def encode_dense(
    encoder: Encoder3D | CAE3D, patches: SparsePatches, batch_size: int = 256, device: str = "cpu"
) -> np.ndarray:
    """Reference: the plain dense ``encoder(x)`` on ``patches.to_dense()``; (K, 20) float32."""
    encoder = encoder.encoder if isinstance(encoder, CAE3D) else encoder
    K = patches.count
    out = np.zeros((K, CODE_DIM), dtype=np.float32)
    with torch.inference_mode():
        for a in range(0, K, batch_size):
            e = min(a + batch_size, K)
            sel = (patches.patch >= a) & (patches.patch < e)
            part = SparsePatches(patches.patch[sel] - a, patches.slot[sel], e - a, patches.size)
            x = torch.from_numpy(part.to_dense(np.float32)).to(device)[:, None]
            out[a:e] = encoder(x).float().cpu().numpy()
    return out
