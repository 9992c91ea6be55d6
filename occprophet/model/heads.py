"""Predictor heads: small 3-D conv stacks applied per output slot.

Both follow the official trunk 3x3x3 C->C, 1x1x1 C->16 (conv+BN+ReLU each), then a 1x1x1
projection.  The official OccHead also carries a single-level "voxel soft weight" branch whose
softmax over one channel is identically 1: it changes nothing and its parameters only ever get
zero gradient, so it is dropped here (it matters only for multi-level OCFNet heads).
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import ConvNormAct, fold_time


class _SlotHead(nn.Module):
    """(B, T', C, X, Y, Z) -> (B, T', K, X, Y, Z) with slots folded into the batch."""

    def __init__(self, channels: int, out_channels: int, hidden_channels: int, bias: bool) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            ConvNormAct(channels, channels, kernel_size=3),
            ConvNormAct(channels, hidden_channels, kernel_size=1))
        self.out = nn.Conv3d(hidden_channels, out_channels, kernel_size=1, bias=bias)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        x, b, t = fold_time(feats)                                       # (BT', C, X, Y, Z)
        x = self.out(self.trunk(x))                                      # (BT', K, X, Y, Z)
        return x.view(b, t, *x.shape[1:])                                # (B, T', K, X, Y, Z)


class OccupancyHead(_SlotHead):
    """Occupancy logits per slot; the last 1x1x1 conv has no bias (official)."""

    def __init__(self, channels: int, num_classes: int, hidden_channels: int = 16) -> None:
        super().__init__(channels, num_classes, hidden_channels, bias=False)


class FlowHead(_SlotHead):
    """3-D flow per slot (feature-voxel units); the output bias starts at zero (official)."""

    def __init__(self, channels: int, hidden_channels: int = 16) -> None:
        super().__init__(channels, 3, hidden_channels, bias=True)
        nn.init.zeros_(self.out.bias)
