"""A small 3D encoder distilled from the Table 2 encoder: the same 20-D code at ~1/40 of the cost.

The Table 2 encoder (:mod:`caelo_graph.models.cae3d`) costs ~8 MFLOP a patch, ~24 GFLOP a scan of
1,024 keypoints at three scales, and is most of a frame's time on a CPU. This encoder is trained
without labels to give the Table 2 encoder's own code for each patch (knowledge distillation: the
teacher's codes of the patches around detected interest points are the targets, the mean squared
error over the 20 code values the loss; ``caelo-graph train distil3d``), so that descriptor
matching, RANSAC and everything after them see the same descriptors, within the student's error.

| layer | op                                                          | out | activation |
|-------|-------------------------------------------------------------|-----|------------|
| 1     | Dense 4096 -> H on the flattened 16^3 occupancy, plus bias  | H   | ReLU       |
| 2     | Dense H -> H                                                | H   | ReLU       |
| 3     | Dense H -> 20 (the code)                                    | 20  | linear     |

Layer 1 on a binary patch is the sum of the weight rows of its occupied cells, so it is evaluated
from the occupied cells alone (``torch.nn.EmbeddingBag``, mode sum): ~90 occupied cells of 4,096
on average (5 at 0.02 m, 115 at 0.16 m, 190 at 0.64 m), ~0.2 MFLOP a patch at H = 256.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

#: Cells of a 16^3 patch.
CELLS = 16**3
CODE_DIM = 20


class DistilledEncoder3D(nn.Module):
    """(B, 1, 16, 16, 16) binary occupancy -> (B, 20), the Table 2 encoder's code (see the module
    docstring); :meth:`encode_cells` is the same map from the occupied cells."""

    activation = "relu"

    def __init__(self, hidden: int = 256) -> None:
        super().__init__()
        self.hidden = hidden
        self.cells = nn.EmbeddingBag(CELLS, hidden, mode="sum")
        self.bias = nn.Parameter(torch.zeros(hidden))
        self.fc1 = nn.Linear(hidden, hidden)
        self.fc2 = nn.Linear(hidden, CODE_DIM)
        nn.init.normal_(self.cells.weight, 0.0, 0.05)

    def head(self, h: torch.Tensor) -> torch.Tensor:
        """Layers 2-3 from layer 1's pre-activation (B, H)."""
        return self.fc2(torch.relu(self.fc1(torch.relu(h + self.bias))))

    def encode_cells(self, flat: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Codes (B, 20) of B patches given as their occupied cells: ``flat`` (M,) int64 cell
        indices ``x * 256 + y * 16 + z`` of all patches in patch order, ``offsets`` (B,) int64 where
        each patch's cells start (an empty patch has none)."""
        return self.head(self.cells(flat, offsets))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Codes (B, 20) of dense patches (B, 1, 16, 16, 16) (any values: the dense layer 1)."""
        return self.head(x.flatten(1) @ self.cells.weight)

    def codes(self, flat: np.ndarray, starts: np.ndarray, batch_size: int = 1024) -> np.ndarray:
        """(K, 20) float32 codes of K patches given as occupied cells: ``flat`` (M,) cell indices
        grouped by patch, ``starts`` (K + 1,) where each patch's cells start (and the end);
        ``batch_size`` patches a pass, on the encoder's device, under ``torch.inference_mode()``.
        Equals the dense :meth:`forward` within float tolerance."""
        K = len(starts) - 1
        out = np.empty((K, CODE_DIM), dtype=np.float32)
        dev = next(self.parameters()).device
        flat = np.ascontiguousarray(flat, dtype=np.int64)
        starts = np.asarray(starts, dtype=np.int64)
        with torch.inference_mode():
            for a in range(0, K, batch_size):
                e = min(a + batch_size, K)
                cells = torch.from_numpy(flat[starts[a] : starts[e]]).to(dev)
                offsets = torch.from_numpy(starts[a:e] - starts[a]).to(dev)
                out[a:e] = self.encode_cells(cells, offsets).float().cpu().numpy()
        return out
