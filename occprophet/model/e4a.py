"""Efficient 4D Aggregation (paper Sec. 3.2.1): a 3-D U-Net over frames with TAF on the way up.

Frames are folded into the batch for every convolution (there is no temporal convolution); all
temporal mixing happens inside the TAF modules, which sit on the decoder at every downsampled
level (1/2^L ... 1/2) and never at full resolution.  The top level's skip is the (projected)
input, so the module is residual, E4A(Q) = Q + F(Q) (paper Eq. 7), which is what lets the
Refiner reuse it as a refinement step.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .fast import applies as fast_path_applies
from .fast.e4a import e4a_forward
from .layers import ConvNormAct, fold_time
from .taf import TriplingAttentionFusion


def make_divisible(value: int, divisor: int, min_ratio: float = 0.9) -> int:
    """mmcv/mmdet ``make_divisible``: round to the nearest multiple, bump if that lost > 10 %."""
    new_value = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if new_value < min_ratio * value:
        new_value += divisor
    return new_value


def padded_size(size: int, divisor: int) -> int:
    """Grid size after the E4A high-end padding.

    The official rule is ``make_divisible(size, 2^L, min_ratio=0.9)`` (Z 10 -> 16 for L=3, since
    the nearest multiple 8 is < 0.9*10; X, Y 128 stay 128).  Where that rule would round *down*
    (e.g. 130 -> 128, i.e. crop), we take the next multiple instead: we only ever pad.  In every
    other case the two agree, so this equals the ceiling multiple of ``divisor``.
    """
    return max(make_divisible(size, divisor), -(-size // divisor) * divisor)


class E4A(nn.Module):
    """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z), C = ``embed_dims``.

    Encoder: L levels of stride-2 3x3x3 convs (C -> 2C each).  Decoder, from the bottom level:
    ``x = TAF(x)`` (E_i = C*2^(L-i) channels, E_i/channels_per_head heads), trilinear x2 ->
    3x3x3 conv (E_i -> E_i/2), ``x = x + skip``.  The input is zero-padded at the high end so
    every axis is divisible by 2^L and cropped back at the end; padded voxels are not masked in
    the convolutions / means (as in the official code).

    ``fast_path`` (``model.fast_path``): where the speed rewrites apply, the same function runs
    as :func:`.fast.e4a.e4a_forward` computes it.
    """

    fast_path: str = "auto"

    def __init__(self, in_channels: int, embed_dims: int = 32, timesteps: int = 3,
                 downsample_layers: int = 3, in_proj_kernel_size: int = 3, window_size: int = 7,
                 channels_per_head: int = 32, height_kernel_size: int = 3) -> None:
        super().__init__()
        if downsample_layers < 1:
            raise ValueError(f"downsample_layers must be >= 1, got {downsample_layers}")
        self.timesteps = timesteps
        self.divisor = 2 ** downsample_layers
        self.in_proj = (ConvNormAct(in_channels, embed_dims, kernel_size=in_proj_kernel_size)
                        if in_channels != embed_dims else nn.Identity())
        self.encoder = nn.ModuleList(
            ConvNormAct(embed_dims * 2 ** i, embed_dims * 2 ** (i + 1), kernel_size=3, stride=2)
            for i in range(downsample_layers))
        self.fusions = nn.ModuleList()
        self.decoder = nn.ModuleList()
        for i in range(downsample_layers):
            width = embed_dims * 2 ** (downsample_layers - i)
            if width % channels_per_head:
                raise ValueError(f"E4A level width {width} is not divisible by "
                                 f"channels_per_head {channels_per_head}")
            self.fusions.append(TriplingAttentionFusion(
                width, width // channels_per_head, timesteps, window_size=window_size,
                height_kernel_size=height_kernel_size, residual=False))
            self.decoder.append(nn.Sequential(
                nn.Upsample(scale_factor=2, mode="trilinear", align_corners=False),
                ConvNormAct(width, width // 2, kernel_size=3)))

    def padding(self, size) -> list[int]:
        """Zeros after the last voxel of each axis of ``size`` (X, Y, Z): to ``padded_size``."""
        return [padded_size(n, self.divisor) - n for n in size]

    def forward(self, feats: torch.Tensor, last: int | None = None) -> torch.Tensor:
        """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z); with ``last``, its last ``last`` frames
        (B, last, C, X, Y, Z) (the Refiner keeps the forecast slots only)."""
        if fast_path_applies(self.fast_path, feats):
            return e4a_forward(self, feats, last)
        x, b, t = fold_time(feats)                                   # (BT, Cin, X, Y, Z)
        size = x.shape[-3:]
        pad = self.padding(size)
        x = self.in_proj(F.pad(x, (0, pad[2], 0, pad[1], 0, pad[0])))  # (BT, C, Xp, Yp, Zp)
        skips = []
        for down in self.encoder:                                    # C -> 2C, half the size
            skips.append(x)
            x = down(x)
        for fusion, up, skip in zip(self.fusions, self.decoder, reversed(skips)):
            u = fusion(x.view(b, t, *x.shape[1:]))                   # (B, T, E_i, X', Y', Z')
            x = up(u.flatten(0, 1)) + skip                           # (BT, E_i/2, 2X', ...)
        x = x[..., :size[0], :size[1], :size[2]]                     # (BT, C, X, Y, Z)
        x = x.reshape(b, t, *x.shape[1:])                            # (B, T, C, X, Y, Z)
        return x if last is None else x[:, t - last:]


def make_e4a_factory(embed_dims: int = 32, downsample_layers: int = 3,
                     in_proj_kernel_size: int = 3, window_size: int = 7,
                     channels_per_head: int = 32, height_kernel_size: int = 3,
                     feature_shape: tuple[int, int, int] | None = None,
                     ) -> Callable[[int, int], nn.Module]:
    """A ``representation_factory(in_channels, timesteps)`` building E4A modules for a branch
    (every representation's factory takes these arguments; E4A works at any grid, so it needs
    no ``feature_shape``)."""
    del feature_shape

    def factory(in_channels: int, timesteps: int) -> nn.Module:
        return E4A(in_channels, embed_dims, timesteps, downsample_layers=downsample_layers,
                   in_proj_kernel_size=in_proj_kernel_size, window_size=window_size,
                   channels_per_head=channels_per_head, height_kernel_size=height_kernel_size)

    return factory
