"""The 3D convolutional auto-encoder of CAE-LO, Table 2 (tensors in, tensors out, no I/O).

Input: (B, 1, 16, 16, 16) float32 binary occupancy patch, axes (x, y, z).

Encoder (the paper's activations, ``activation="relu"``):

| layer | op                      | out            | activation |
|-------|-------------------------|----------------|------------|
| 1     | Conv3D 3x3x3, same      | 8 x 16^3       | ReLU       |
| 2     | MaxPool 2               | 8 x 8^3        |            |
| 3     | Conv3D 3x3x3, same      | 16 x 8^3       | ReLU       |
| 4     | MaxPool 2               | 16 x 4^3       |            |
| 5     | Conv3D 3x3x3, same      | 32 x 4^3       | ReLU       |
| 6     | Flatten                 | 2048           |            |
| 7     | Dense                   | 200            | ReLU       |
| 8     | Dense (the code)        | 20             | linear     |

Decoder (mirror): Dense 200 ReLU, Dense 2048 ReLU, reshape 32 x 4^3, Conv3D 32 ReLU, UpSample 2,
Conv3D 16 ReLU, UpSample 2, Conv3D 8 ReLU, Conv3D 1 sigmoid; trained with binary cross-entropy.

``activation="tanh"`` gives the authors' released encoder (tanh everywhere, the code included),
used only to run their ported weights as a reference.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

Activation = Literal["relu", "tanh"]


class Encoder3D(nn.Module):
    """Table 2 encoder: (B, 1, 16, 16, 16) -> (B, 20)."""

    def __init__(self, activation: Activation = "relu") -> None:
        super().__init__()
        self.activation = activation
        self.conv1 = nn.Conv3d(1, 8, 3, padding=1)
        self.conv2 = nn.Conv3d(8, 16, 3, padding=1)
        self.conv3 = nn.Conv3d(16, 32, 3, padding=1)
        self.fc1 = nn.Linear(2048, 200)
        self.fc2 = nn.Linear(200, 20)
        self.pool = nn.MaxPool3d(2)

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x) if self.activation == "tanh" else torch.relu(x)

    def head(self, h1: torch.Tensor) -> torch.Tensor:
        """From the pre-activation output of layer 1, (B, 8, 16, 16, 16), to the (B, 20) code."""
        return self.tail(self.pool(self.act(h1)))

    def tail(self, p1: torch.Tensor) -> torch.Tensor:
        """From the first pooled map (B, 8, 8, 8, 8) to the (B, 20) code (layers 3-8).

        Split out so that the sparse evaluation of layers 1-2 in ``description.py`` can feed it.
        The MaxPool runs before the activation: ``pool(act(x)) == act(pool(x))`` for the
        non-decreasing ReLU and tanh, with the activation on 1/8 of the values.
        """
        return self.tail2(self.act(self.pool(self.conv2(p1))))

    def tail2(self, p2: torch.Tensor) -> torch.Tensor:
        """From the second pooled map, activated, (B, 16, 4, 4, 4), to the (B, 20) code (layers 5-8).

        Split out so that ``description.py`` can pool layer 3's output itself (a compiled kernel).
        """
        h = self.act(self.conv3(p2))
        h = self.act(self.fc1(h.flatten(1)))
        code = self.fc2(h)
        return torch.tanh(code) if self.activation == "tanh" else code

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv1(x))


class Decoder3D(nn.Module):
    """Table 2 decoder: (B, 20) -> (B, 1, 16, 16, 16) occupancy probabilities."""

    def __init__(self) -> None:
        super().__init__()
        self.fc1 = nn.Linear(20, 200)
        self.fc2 = nn.Linear(200, 2048)
        self.conv1 = nn.Conv3d(32, 32, 3, padding=1)
        self.conv2 = nn.Conv3d(32, 16, 3, padding=1)
        self.conv3 = nn.Conv3d(16, 8, 3, padding=1)
        self.conv4 = nn.Conv3d(8, 1, 3, padding=1)
        self.up = nn.Upsample(scale_factor=2, mode="nearest")

    def logits(self, code: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.fc2(torch.relu(self.fc1(code))))
        h = h.view(-1, 32, 4, 4, 4)
        h = self.up(torch.relu(self.conv1(h)))
        h = self.up(torch.relu(self.conv2(h)))
        h = torch.relu(self.conv3(h))
        return self.conv4(h)

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(code))


class CAE3D(nn.Module):
    """Table 2 auto-encoder. ``encode`` -> (B, 20); ``forward`` -> reconstruction logits (B, 1, 16, 16, 16)."""

    def __init__(self, activation: Activation = "relu") -> None:
        super().__init__()
        self.encoder = Encoder3D(activation)
        self.decoder = Decoder3D()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits; train with ``BCEWithLogitsLoss`` (= sigmoid output + binary cross-entropy)."""
        return self.decoder.logits(self.encoder(x))
