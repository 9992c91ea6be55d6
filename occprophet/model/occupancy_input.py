"""The world-model input: F_motion from the observed frames' ground-truth occupancy.

Occupancy world models (OccWorld, OccSora, DOME) forecast future occupancy from past occupancy;
"perfect perception" is the forecasting literature's upper bound.  With ``model.input:
occupancy`` the image side is not built and the voxel part (OccProphet's Observer -> Forecaster
-> Refiner, or OCFNet's) reads, per feature voxel and observed frame, the fraction of its label
voxels of each class (free, GMO, and GSO where the task has it; ignore voxels count for none).
The labels are already in the present frame (batch contract), so no warp is applied.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class OccupancyInput(nn.Module):
    """(B, T, X, Y, Z) uint8 labels -> (B, T, K, X', Y', Z') class fractions; no parameters."""

    def __init__(self, num_classes: int, feature_stride: int) -> None:
        super().__init__()
        self.num_classes, self.feature_stride = num_classes, feature_stride

    @property
    def out_channels(self) -> int:
        return self.num_classes

    def forward(self, labels: torch.Tensor) -> torch.Tensor:
        frames = labels.flatten(0, 1)                                     # (BT, X, Y, Z)
        onehot = torch.stack([frames == k for k in range(self.num_classes)], dim=1).float()
        fractions = F.avg_pool3d(onehot, self.feature_stride)            # (BT, K, X', Y', Z')
        return fractions.unflatten(0, labels.shape[:2])                   # (B, T, K, X', Y', Z')
