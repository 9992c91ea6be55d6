"""Forecaster (paper Sec. 3.3, Eq. 5-6): T observed slots -> T' future slots.

The conditional Forecaster turns a per-sample summary of the scene (the condition) into the
weights of a 1x1x1 convolution over the time-folded channels, so that a crowded intersection
and an empty highway are extrapolated with different linear maps.  The "linear" mode is the
paper's "w/o Forecaster" ablation: one static 1x1x1 conv with the same time folding.

Channel index convention (official): input channel = t*C + c, output channel = t'*C + c.
``kernel_size`` (official option, default 1) makes both maps k x k x k convolutions.
"""

from __future__ import annotations

from typing import get_args

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ForecasterMode
from .attention import TemporalAttention
from .layers import ConvNormAct

#: the ``model.forecaster`` names (the config's ``ForecasterMode`` is where they are spelled)
FORECASTER_MODES: tuple[str, ...] = get_args(ForecasterMode)


def dynamic_conv(weight: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """Per-sample k^3 conv: weight (B, O, I, k, k, k), feats (B, I, X, Y, Z) -> (B, O, X, Y, Z)."""
    b, o, i, k = weight.shape[:4]
    if k == 1:
        return torch.einsum("boi,bixyz->boxyz", weight.view(b, o, i), feats)
    # the official grouped-conv trick: the batch becomes the groups (same padding)
    out = F.conv3d(feats.reshape(1, b * i, *feats.shape[2:]), weight.reshape(b * o, i, k, k, k),
                   padding=k // 2, groups=b)
    return out.view(b, o, *feats.shape[2:])


class Forecaster(nn.Module):
    """(B, T, C, X, Y, Z) -> (B, T', C, X, Y, Z).

    conditional: GAP3D per frame -> shared 1x1x1 conv+BN+ReLU -> F_cond (B, T*C) ->
    Linear(T*C -> T'C * TC * k^3) = per-sample W (T'C x TC x k^3) -> dynamic k^3 conv -> BN + ReLU
    (official ``norm_and_act=True``: no dynamic bias).  conditional_ta additionally mixes the T
    scene vectors with a causal TemporalAttention before flattening (official ``use_ta``; the
    official default builds that TA but leaves it unused -- we build it only in this mode).
    linear: Conv3d(T*C -> T'*C, k, bias), no norm/act.

    BatchNorm on the (B*T, C, 1, 1, 1) condition needs B*T >= 2 when training.
    """

    def __init__(self, mode: str, channels: int, in_frames: int, out_frames: int,
                 num_heads: int = 1, kernel_size: int = 1) -> None:
        super().__init__()
        if mode not in FORECASTER_MODES:
            raise ValueError(f"unknown forecaster mode {mode!r}; allowed: "
                             f"{', '.join(FORECASTER_MODES)}")
        if kernel_size % 2 != 1:
            raise ValueError(f"Forecaster kernel_size must be odd, got {kernel_size}")
        self.mode, self.kernel_size = mode, kernel_size
        self.channels, self.in_frames, self.out_frames = channels, in_frames, out_frames
        cin, cout = in_frames * channels, out_frames * channels
        if mode == "linear":
            self.pred_linear = nn.Conv3d(cin, cout, kernel_size=kernel_size,
                                         padding=kernel_size // 2, bias=True)
            return
        self.condition = ConvNormAct(channels, channels, kernel_size=1, dims=3)
        self.temporal = (TemporalAttention(channels, num_heads, in_frames)
                         if mode == "conditional_ta" else None)
        self.pred_kernel = nn.Linear(cin, cout * cin * kernel_size ** 3)
        self.norm = nn.BatchNorm3d(cout)
        self.act = nn.ReLU(inplace=True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        b, t, c, x, y, z = obs.shape
        if t != self.in_frames or c != self.channels:
            raise ValueError(f"Forecaster expects (B, {self.in_frames}, {self.channels}, ...), "
                             f"got {tuple(obs.shape)}")
        folded = obs.reshape(b, t * c, x, y, z)                              # (B, TC, X, Y, Z)
        if self.mode == "linear":
            out = self.pred_linear(folded)                                   # (B, T'C, X, Y, Z)
            return out.view(b, self.out_frames, c, x, y, z)

        # condition generator: GAP3D -> shared Linear+BN+ReLU (as a 1x1x1 conv) per frame
        cond = obs.reshape(b * t, c, x, y, z).mean(dim=(2, 3, 4), keepdim=True)  # (BT, C, 1,1,1)
        cond = self.condition(cond).view(b, t, c)                            # (B, T, C)
        if self.temporal is not None:
            cond = self.temporal(cond)                                       # (B, T, C)
        cond = cond.reshape(b, t * c)                                        # F_cond (B, TC)

        # conditional forecaster: per-sample (T'C x TC x k^3) weights, no dynamic bias
        k = self.kernel_size
        weight = self.pred_kernel(cond).view(b, self.out_frames * c, t * c, k, k, k)
        out = dynamic_conv(weight, folded)                                   # (B, T'C, X, Y, Z)
        out = self.act(self.norm(out))
        return out.view(b, self.out_frames, c, x, y, z)                      # (B, T', C, X, Y, Z)
