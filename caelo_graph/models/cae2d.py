"""The 2D convolutional auto-encoder of CAE-LO, Table 1 (tensors in, tensors out, no I/O).

Input: (B, 3, 64, 1792) float32, the (x, y, z) channels of the spherical ring crop [0:64, 0:1792].

| layer | op                | out channels | activation |
|-------|-------------------|--------------|------------|
| 1     | Conv 3x3, same    | 32           | ReLU       |  \\ response layer: its 8-D output
| 2     | Conv 1x1          | 8            | ReLU       |  /  is the per-pixel response of eq. 3
| 3     | MaxPool 2         |              |            |
| 4     | Conv 3x3, same    | 16           | ReLU       |
| 5     | MaxPool 2         |              |            |
| 6     | Conv 3x3, same    | 16           | ReLU       |
| 7     | UpSample 2        |              |            |
| 8     | Conv 3x3, same    | 8            | ReLU       |
| 9     | UpSample 2        |              |            |
| 10    | Conv 1x1          | 3            | linear     |
"""

from __future__ import annotations

import torch
from torch import nn


class CAE2D(nn.Module):
    """Table 1. ``response(x)`` -> (B, 8, H, W); ``forward(x)`` -> reconstruction (B, 3, H, W)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 32, 3, padding=1)
        self.conv2 = nn.Conv2d(32, 8, 1)
        self.conv3 = nn.Conv2d(8, 16, 3, padding=1)
        self.conv4 = nn.Conv2d(16, 16, 3, padding=1)
        self.conv5 = nn.Conv2d(16, 8, 3, padding=1)
        self.conv6 = nn.Conv2d(8, 3, 1)
        self.pool = nn.MaxPool2d(2)
        self.up = nn.Upsample(scale_factor=2, mode="nearest")

    def response(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, 8, H, W): the response layer (layers 1-2)."""
        return torch.relu(self.conv2(torch.relu(self.conv1(x))))

    def response_channels_last(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, H, W, 8): :meth:`response`, channels last, for inference.

        Equal to ``response(x).permute(0, 2, 3, 1)`` within float tolerance, but runs conv 1 on a
        channels-last input and the 1x1 conv 2 as one matrix product over the pixels, without
        the NCHW layout changes (several times faster on the CPU).
        """
        h = torch.relu_(self.conv1(x.contiguous(memory_format=torch.channels_last)))
        b, c, hh, ww = h.shape
        rows = h.permute(0, 2, 3, 1).reshape(b * hh * ww, c)  # a view for channels-last h
        out = torch.addmm(self.conv2.bias, rows, self.conv2.weight.reshape(-1, c).t())
        return torch.relu_(out).view(b, hh, ww, -1)

    def decode(self, r: torch.Tensor) -> torch.Tensor:
        """(B, 8, H, W) response -> (B, 3, H, W) reconstruction (layers 3-10); H, W divisible by 4."""
        h = self.pool(r)
        h = torch.relu(self.conv3(h))
        h = self.pool(h)
        h = torch.relu(self.conv4(h))
        h = self.up(h)
        h = torch.relu(self.conv5(h))
        h = self.up(h)
        return self.conv6(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.response(x))
