"""``TinyPairNet``: a small 3D CNN reading the reference and the deformed volume."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["TinyPairNet"]


class TinyPairNet(nn.Module):
    """Two strided 3D convolutions on the pair, global average pooling, a linear head.

    Parameters
    ----------
    pair_shape : tuple of int
        ``(2, Z, Y, X)``, one input pair on the network's grid (set by hybridforce).
    n_outputs : int
        Regression outputs (3: Fx, Fy, Fz; set by hybridforce).
    channels : int
        Channels of the first convolution (the second has twice as many).
    """

    def __init__(self, pair_shape, n_outputs: int = 3, channels: int = 8):
        super().__init__()
        c = int(channels)
        self.body = nn.Sequential(
            nn.Conv3d(pair_shape[0], c, 3, stride=2, padding=1), nn.BatchNorm3d(c), nn.ReLU(),
            nn.Conv3d(c, 2 * c, 3, stride=2, padding=1), nn.BatchNorm3d(2 * c), nn.ReLU())
        self.head = nn.Linear(2 * c, int(n_outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x).mean(dim=(2, 3, 4)))
