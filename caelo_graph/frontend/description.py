"""60-D descriptors of keypoints from their voxel patches through the 3D CAE (CAE-LO section 3.3).

Each keypoint's occupancy patches (:mod:`caelo_graph.frontend.patches`) go through a 3D encoder;
the three 20-D codes at ``S = {0.02, 0.16, 0.64}`` m are concatenated into the 60-D descriptor.
The encoder is, by default, the small one distilled from the Table 2 encoder
(``models/distilled.py``, the same codes within ~1 % of their variance), on the CPU in numpy
(:class:`~caelo_graph.models.numpy_inference.DistilledCodes`: no torch), elsewhere in torch; or
the Table 2 encoder itself (``models/cae3d.py``), through its fast torch paths
(:mod:`caelo_graph.frontend.table2`, imported only for it).
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal, Union

import numpy as np

from caelo_graph.config import DescriptionConfig, ModelConfig
from caelo_graph.frontend.compiled import select
from caelo_graph.frontend.patches import PatchLayout, SparsePatches, unique_patches, as_xyz, voxel_patches  # noqa: F401
from caelo_graph.errors import ConfigError, GeometryError
from caelo_graph.models.numpy_inference import DistilledCodes
from caelo_graph.types import Descriptors, Keypoints, Scan

if TYPE_CHECKING:
    from caelo_graph.models.cae3d import CAE3D, Encoder3D
    from caelo_graph.models.distilled import DistilledEncoder3D

logger = logging.getLogger(__name__)

CODE_DIM = 20
#: A 3D encoder: the distilled one in numpy (the CPU default) or in torch, or the Table 2 one.
Encoder = Union[DistilledCodes, "DistilledEncoder3D", "Encoder3D"]

#: The Table 2 paths' names, read from :mod:`caelo_graph.frontend.table2` (torch) when asked for.
_TABLE2 = ("SHAPE_STEP", "layer1_pooled", "encode_dense", "_tap_tables", "_derived", "_float_tail")


def __getattr__(name: str) -> Any:
    if name in _TABLE2:
        from caelo_graph.frontend import table2

        return getattr(table2, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _encoder_of(model: Any) -> Encoder:
    """The encoder of ``model``: a :class:`DistilledCodes`, a torch Encoder3D or DistilledEncoder3D
    as it is, a torch CAE3D's encoder (torch is imported only for the torch ones)."""
    if isinstance(model, DistilledCodes):
        return model
    from caelo_graph.models.cae3d import CAE3D, Encoder3D
    from caelo_graph.models.distilled import DistilledEncoder3D

    if isinstance(model, CAE3D):
        return model.encoder
    if isinstance(model, (Encoder3D, DistilledEncoder3D)):
        return model
    raise ConfigError("model must be a CAE3D, an Encoder3D, a DistilledEncoder3D or DistilledCodes, "
                      f"got {type(model).__name__}")


def _check_dtype(dtype: str) -> None:
    if dtype not in ("auto", "float32", "bfloat16", "int8"):
        raise ConfigError(f"dtype must be 'auto', 'float32', 'bfloat16' or 'int8', got {dtype!r}")


@functools.lru_cache(maxsize=8)
def native_bf16(device: str = "cpu") -> bool:
    """Whether ``device`` computes bfloat16 matrix products natively (so that bf16 is faster).

    CUDA: ``torch.cuda.is_bf16_supported()``. CPU: the x86 flags ``avx512_bf16`` or ``amx_bf16``
    in ``/proc/cpuinfo`` (elsewhere False: oneDNN would emulate bf16, slower than float32).
    """
    kind = str(device).partition(":")[0]
    if kind == "cuda":
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if kind != "cpu":
        return False
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "").split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_dtype(dtype: str, device: str = "cpu") -> Literal["float32", "bfloat16", "int8"]:
    """``"auto"`` -> ``"bfloat16"`` where :func:`native_bf16`, else ``"float32"``; others unchanged."""
    _check_dtype(dtype)
    if dtype == "auto":
        return "bfloat16" if native_bf16(str(device)) else "float32"
    return dtype if dtype in ("bfloat16", "int8") else "float32"  # type: ignore[return-value]


def encode_patches(
    encoder: Any,
    patches: SparsePatches,
    batch_size: int = 1024,
    dtype: str = "float32",
    device: str = "cpu",
    deduplicate: bool = True,
    *,
    kernels: ModuleType | None = None,
) -> np.ndarray:
    """3D codes of sparse binary patches: (K, 20) float32.

    The distilled encoder (:class:`DistilledCodes` in numpy, or the torch
    :class:`DistilledEncoder3D`) gives its own codes from the occupied cells (``dtype`` does not
    apply; ``kernels`` runs the numpy one's layer 1, the same bits). A Table 2 encoder (a
    :class:`CAE3D` or its :class:`Encoder3D`) goes through :func:`caelo_graph.frontend.table2.encode`:
    the dense ``encoder(torch.from_numpy(patches.to_dense(np.float32))[:, None])`` within float
    tolerance (float32), with layers 1-2 evaluated sparsely (``layer1_pooled``), each distinct
    patch encoded once (``deduplicate``), and :meth:`Encoder3D.tail` for the rest.
    ``dtype="bfloat16"`` (or ``"auto"`` on bf16 hardware, :func:`resolve_dtype`) runs its dense
    layers with bfloat16 weights and activations and float32 accumulation (codes differ from
    float32 by ~2e-2 abs; layers 1-2 stay float32 and exact); ``"int8"`` layers 3-6 in int8 on
    the CPU (:mod:`caelo_graph.models.quantized`). ``device``: where torch runs; the encoder's
    parameters must already be there. kernels: on the CPU the kernels package runs its layers
    1-2 (:func:`caelo_graph.kernels.encode_layer12`), the distinct patterns and bfloat16 layer 4
    (MaxPool + ReLU): the torch path's codes bit for bit; None (or another device) the torch path.
    """
    encoder = _encoder_of(encoder)
    dtype = resolve_dtype(dtype, device)
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if patches.size != 16:
        raise ConfigError(f"the 3D encoder takes 16^3 patches, got {patches.size}^3")
    starts = None
    if isinstance(encoder, DistilledCodes) or type(encoder).__name__ == "DistilledEncoder3D":
        starts = np.searchsorted(patches.patch, np.arange(patches.count + 1))
    if isinstance(encoder, DistilledCodes):  # float32 from the occupied cells: a few ms a scan
        if str(device) != "cpu":
            raise ConfigError(f"the numpy distilled encoder runs on the CPU, not {device}")
        return encoder.codes(patches.flat, starts, batch_size, kernels)
    if starts is not None:
        return encoder.codes(patches.flat, starts, batch_size)
    from caelo_graph.frontend import table2

    return table2.encode(encoder, patches, batch_size, dtype, str(device), deduplicate, kernels)


@functools.lru_cache(maxsize=1)
def _patch_pool() -> ThreadPoolExecutor:
    """Threads for :meth:`Describer.distinct_patches` (one per scale, at most the CPU count)."""
    return ThreadPoolExecutor(max_workers=max(1, min(3, os.cpu_count() or 1)), thread_name_prefix="patches")


if hasattr(os, "register_at_fork"):  # a forked child has none of the parent's threads: new pool
    os.register_at_fork(after_in_child=_patch_pool.cache_clear)


@functools.lru_cache(maxsize=8)
def shipped_encoder(name: str, device: str) -> Encoder:
    """The shipped 3D encoder ``name`` (``models/weights``) for ``device``, loaded once a process
    (:func:`encoder3d_model`)."""
    return encoder3d_model(name, device)


def encoder3d_model(name_or_path: str, device: str = "cpu") -> Encoder:
    """The 3D encoder a weights file holds, for ``device``: a distilled encoder's on the CPU in
    numpy (:class:`DistilledCodes`; torch is not imported), else by
    :func:`~caelo_graph.models.loading.load_encoder3d` (the Table 2 encoder, CUDA, a file numpy
    cannot read; it gives the one-line errors)."""
    if str(device) == "cpu":
        from caelo_graph.models.numpy_inference import load_distilled_codes, weights_arch

        if weights_arch(name_or_path) == "distil3d":
            return load_distilled_codes(name_or_path)
    from caelo_graph.models.loading import load_encoder3d

    return load_encoder3d(name_or_path, device)


class Describer:
    """60-D multi-resolution 3D CAE descriptors (section 3.3) with a fixed encoder and config.

    model: a :class:`CAE3D`, :class:`Encoder3D` or :class:`DistilledEncoder3D` (moved to
        ``device``), a :class:`DistilledCodes` (CPU), or ``None`` for the default shipped encoder
        (``model.cae3d``'s default, ``cae3d_distilled.pt``, cached per device: numpy on the CPU).
    cfg: voxel sizes (scale order of the descriptor), patch size, batch size, dtype (``self.dtype``
        is what ``"auto"`` resolved to on ``device``).
    patch_layout, max_voxels: see :func:`voxel_patches` (not yet fields of DescriptionConfig).
    use_numba: the compute path of the patches and layers 1-2, chosen here once
        (:func:`caelo_graph.frontend.compiled.select`; the same descriptors either way): None
        (default) the kernels where numba is available, from the describer's second scan on, so
        that a one-scan run does not pay numba's start-up; False: numpy / torch; True: the kernels.
    """

    def __init__(
        self,
        model: CAE3D | Encoder3D | DistilledEncoder3D | DistilledCodes | None = None,
        cfg: DescriptionConfig = DescriptionConfig(),  # noqa: B008 - frozen
        device: str = "cpu",
        patch_layout: PatchLayout = "centred",
        max_voxels: int | None = None,
        use_numba: bool | None = None,
    ) -> None:
        _check_dtype(cfg.dtype)
        if patch_layout not in ("centred", "wrapped"):
            raise ConfigError(f"patch_layout must be 'centred' or 'wrapped', got {patch_layout!r}")
        if cfg.patch_size != 16:
            raise ConfigError(
                f"the Table 2 encoder takes 16^3 patches, got patch_size {cfg.patch_size}"
            )
        if len(cfg.voxel_sizes_m) == 0:
            raise ConfigError("voxel_sizes_m is empty")
        if model is None:
            self.encoder = shipped_encoder(ModelConfig().cae3d, str(device))
        else:
            enc = _encoder_of(model)
            self.encoder = enc if isinstance(enc, DistilledCodes) else enc.to(device)
        self.cfg = cfg
        self.device = str(device)
        self.dtype = resolve_dtype(cfg.dtype, self.device)  # what "auto" chose here
        self.patch_layout: PatchLayout = patch_layout
        self.max_voxels = max_voxels
        self.path = select(use_numba)
        self._scans = 0  # scans described so far (see use_numba; the count races harmlessly)

    def _kernels_now(self, n: int) -> ModuleType | None:
        first = self._scans == 0
        self._scans += n
        return self.path.kernels(first)

    @property
    def dim(self) -> int:
        """Descriptor length: 20 per scale (60 for the paper's three scales)."""
        return CODE_DIM * len(self.cfg.voxel_sizes_m)

    def patches(self, points: np.ndarray, centers: np.ndarray) -> list[SparsePatches]:
        """One :class:`SparsePatches` per voxel size, in ``cfg.voxel_sizes_m`` order."""
        return [
            voxel_patches(
                points, centers, s, self.cfg.patch_size, self.patch_layout, self.max_voxels,
                kernels=self.path.kernels(),
            )
            for s in self.cfg.voxel_sizes_m
        ]

    def _distinct_centers(self, xyz: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints with distinct patches at voxel size ``size``: (centres (U, 3), (K,) inverse).

        Without ``max_voxels`` a patch depends only on its keypoint's voxel ``floor(p / s)``
        (:func:`voxel_patches`), so keypoints sharing a voxel share a patch: at 0.64 m about
        half of them do. One keypoint per voxel is built; ``max_voxels`` ranks voxels by the
        distance to the keypoint itself, so then every keypoint keeps its own patch.
        """
        xyz = as_xyz(xyz, "keypoints")
        if self.max_voxels is not None or len(xyz) == 0 or not np.isfinite(xyz).all():
            return xyz, np.arange(len(xyz), dtype=np.int64)
        vc = np.floor(xyz / size).astype(np.int64)
        _, first, inverse = np.unique(vc, axis=0, return_index=True, return_inverse=True)
        return xyz[first], inverse.ravel().astype(np.int64)

    def distinct_patches(
        self, points: np.ndarray, centers: np.ndarray, *, kernels: ModuleType | None = None
    ) -> list[tuple[SparsePatches, np.ndarray]]:
        """Per voxel size: (patches of the distinct keypoint voxels, (K,) inverse), so that
        ``patches.select(inverse)`` equals :meth:`patches`; what :meth:`describe` encodes.
        ``kernels``: see :func:`voxel_patches`."""
        def one_scale(size: float) -> tuple[SparsePatches, np.ndarray]:
            uniq, inverse = self._distinct_centers(centers, size)
            patches = voxel_patches(
                points, uniq, size, self.cfg.patch_size, self.patch_layout, self.max_voxels,
                kernels=kernels,
            )
            return patches, inverse

        # The scales are independent numpy work that mostly releases the GIL: two threads
        # build them ~1.3x faster on 2 cores (measured 33 -> 25 ms a scan). Same results.
        return list(_patch_pool().map(one_scale, self.cfg.voxel_sizes_m))

    def describe(self, scan: Scan, keypoints: Keypoints) -> Descriptors:
        """Descriptors of ``keypoints`` in ``scan``: values (K, 20 * n_scales) float32, finite."""
        return self.describe_batch([scan], [keypoints])[0]

    def describe_batch(
        self, scans: Sequence[Scan], keypoints_list: Sequence[Keypoints]
    ) -> list[Descriptors]:
        """Several scans at once: all their patches (every scale) go through one encoder pass."""
        if len(scans) != len(keypoints_list):
            raise ConfigError(f"{len(scans)} scans but {len(keypoints_list)} keypoint sets")
        n_s = len(self.cfg.voxel_sizes_m)
        use = self._kernels_now(len(scans))
        parts: list[SparsePatches] = []
        rows: list[np.ndarray] = []  # per (scan, scale): each keypoint's row in the codes
        pos = 0
        for scan, kp in zip(scans, keypoints_list):
            for patches, inverse in self.distinct_patches(scan.points, kp.xyz, kernels=use):
                parts.append(patches)
                rows.append(pos + inverse)
                pos += patches.count
        codes = encode_patches(self.encoder, SparsePatches.concatenate(parts), self.cfg.batch_size,
                               self.dtype, self.device, kernels=use)
        out: list[Descriptors] = []
        for b, kp in enumerate(keypoints_list):
            K = len(kp.xyz)
            blocks = [codes[rows[b * n_s + i]] for i in range(n_s)]
            values = np.ascontiguousarray(np.concatenate(blocks, axis=1), dtype=np.float32)
            if not np.isfinite(values).all():
                raise GeometryError("descriptor values are not finite (bad encoder weights?)")
            out.append(Descriptors(values.reshape(K, CODE_DIM * n_s)))
        return out


def describe(scan: Scan, keypoints: Keypoints, model: Any = None,
             cfg: DescriptionConfig = DescriptionConfig(),  # noqa: B008 - frozen
             device: str = "cpu", patch_layout: PatchLayout = "centred", max_voxels: int | None = None) -> Descriptors:
    """60-D descriptors (section 3.3) of ``keypoints`` in ``scan``: ``Describer(...).describe``;
    values (K, 60) float32, the 20-D codes at 0.02, 0.16 and 0.64 m in that order; K = 0 gives
    (0, 60). ``model=None``: the default shipped encoder (see :class:`Describer`)."""
    return Describer(model, cfg, device, patch_layout, max_voxels).describe(scan, keypoints)
