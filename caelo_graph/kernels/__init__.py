"""Numba kernels for the per-frame hot paths: compiled, GIL-free loops, one module per topic.

Each kernel gives the bits of the numpy / torch path it replaces (float32 sums in that path's
order, no fused multiply-adds: numba does not contract without ``fastmath``);
``tests/test_kernels.py`` compares them on real scans. docs/design/kernels.md lists them.

Every kernel is compiled by :func:`~caelo_graph.kernels.jit.kernel`. Importing this package
imports numba (~0.3 s), so the stages reach it lazily, through the compute path chosen when they
are built (:func:`caelo_graph.frontend.compiled.select`), and pass it to the functions they call.
"""

from __future__ import annotations

from .jit import ENV_SWITCH, enabled, kernel, load, nb
from .description import (
    _bf16_bits,
    embedding_sum,
    encode_layer12,
    patch_starts,
    pool_relu_bits,
    unique_bitmaps,
    voxel_keys,
    window_cells,
)
from .detection import eip_pixels, score_map8
from .ground import centroids_by_key, ground_points, voxel_grid_keys
from .icp import gn_accumulate
from .kdtree import kd_build, kd_track
from .kitti import vertical_correction
from .maps import fold_chunk, hash_rows, merge_scan_voxels, scan_voxels
from .normals import normals
from .projection import ring_index, ring_index_rows
from .rigid import cauchy_refit

__all__ = [
    "ENV_SWITCH", "enabled", "kernel", "load", "nb",
    "_bf16_bits", "embedding_sum", "encode_layer12", "patch_starts", "pool_relu_bits", "unique_bitmaps", "voxel_keys",
    "window_cells", "eip_pixels", "score_map8", "centroids_by_key", "ground_points", "voxel_grid_keys",
    "gn_accumulate", "kd_build", "kd_track", "vertical_correction", "fold_chunk", "hash_rows",
    "merge_scan_voxels", "scan_voxels", "normals", "ring_index", "ring_index_rows", "cauchy_refit",
]
