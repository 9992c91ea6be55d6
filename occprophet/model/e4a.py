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

from .factored import upsample_block_factored
from .layers import (ConvNormAct, crop_add, drop_leading, fast_conv_format, fold_time,
                     pad_and_pick, pad_high_end)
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


def _factorizable(up: nn.Sequential) -> bool:
    """``up`` is trilinear x2 (half-pixel) -> the plain 3x3x3 / stride 1 / padding 1 conv that
    :func:`.factored.upsample_conv_factored` rewrites (every upsampled axis then has >= 2
    positions)."""
    upsample, (conv, *_) = up
    return (upsample.mode == "trilinear" and float(upsample.scale_factor) == 2.0
            and not upsample.align_corners and isinstance(conv, nn.Conv3d)
            and conv.bias is None and conv.groups == 1 and conv.kernel_size == (3, 3, 3)
            and conv.stride == (1, 1, 1) and conv.padding == (1, 1, 1)
            and conv.dilation == (1, 1, 1) and conv.padding_mode == "zeros")


def _upsample_conv(up: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``up(x)`` (trilinear x2 -> ConvNormAct) in the memory formats that are fast on CPU.

    ``x`` is TAF's output, channels_last_3d per frame.  On CPU the upsample and the 3x3x3 conv
    both take their channels-last kernels (the upsample's forward is several times faster, the
    conv ~20 % at these widths), and the conv output is made contiguous before the norm: the
    channels-last BatchNorm kernel accumulates its statistics less accurately, and the skip add
    and the next TAF expect NCDHW.  Elsewhere (CUDA: not measured; meta) the input is made
    NCDHW first, which is what the upsample did internally before.  Same modules and the same
    function as ``up(x)``; only float rounding differs (tests/test_speed_equivalence.py).
    """
    upsample, block = up
    if x.device.type != "cpu" or not isinstance(block[0], nn.Conv3d):
        return block(upsample(x.contiguous()))
    conv, *norm_act = block
    x = conv(upsample(x)).contiguous()
    for layer in norm_act:
        x = layer(x)
    return x


class E4A(nn.Module):
    """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z), C = ``embed_dims``.

    Encoder: L levels of stride-2 3x3x3 convs (C -> 2C each).  Decoder, from the bottom level:
    ``x = TAF(x)`` (E_i = C*2^(L-i) channels, E_i/channels_per_head heads), trilinear x2 ->
    3x3x3 conv (E_i -> E_i/2), ``x = x + skip``.  The input is zero-padded at the high end so
    every axis is divisible by 2^L and cropped back at the end; padded voxels are not masked in
    the convolutions / means (as in the official code).

    ``exact_rewrites`` (default on) skips work whose result is known without doing it: the
    input projection is not run over the all-zero padding beyond its receptive field (it is 0
    there: bias-free conv), and each decoder level upsamples and convolves TAF's two factors
    (plane + line) instead of their broadcast volume
    (:func:`.factored.upsample_conv_factored`), and with an identity input projection the padded
    input is never built: the first down-sampling conv runs only as far as its outputs read real
    voxels (:func:`_conv_of_zero_padded`); on large volumes each decoder level's norm works on
    those factors, so the top level writes only the kept (cropped; with ``forward(..., last=k)``
    the last k frames') voxels (:func:`.factored.upsample_block_factored`).  The function is the
    same, only float rounding differs.  Off, and always on the ``meta`` device (where
    ``profiling`` counts FLOPs), the literal formulation runs, so the counted MACs stay the
    architecture's (the figure the paper reports), not the smaller executed ones.
    """

    #: class default, so modules unpickled from older checkpoints get the fast path too
    exact_rewrites: bool = True

    def __init__(self, in_channels: int, embed_dims: int = 32, timesteps: int = 3,
                 downsample_layers: int = 3, in_proj_kernel_size: int = 3, window_size: int = 7,
                 channels_per_head: int = 32, height_kernel_size: int = 3,
                 exact_rewrites: bool = True) -> None:
        super().__init__()
        self.exact_rewrites = exact_rewrites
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

    def forward(self, feats: torch.Tensor, last: int | None = None) -> torch.Tensor:
        """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z); with ``last``, only the last ``last``
        frames of the output (B, last, C, X, Y, Z): the Refiner's observed slots are
        discarded, so the full-resolution top level is written for the forecast slots only
        (its norm's statistics still cover every frame)."""
        x, b, t = fold_time(feats)                                   # (BT, Cin, X, Y, Z)
        dropped = 0 if last is None else t - last                    # leading frames cut
        rewrite = self.exact_rewrites and x.device.type != "meta"
        size = x.shape[-3:]
        pad = [padded_size(s, self.divisor) - s for s in size]
        # identity in-projection of a padded grid: the padded input is never built; the first
        # conv reads the real voxels (+ the zeros it needs), the top skip is cropped anyway
        lazy_pad = rewrite and isinstance(self.in_proj, nn.Identity) and any(pad)
        x = x if lazy_pad else self._padded_in_proj(x, pad, rewrite)  # (BT, C, Xp, Yp, Zp)

        top = len(self.decoder) - 1
        # only the kept frames of the top level are written (factored top level, below)
        pick_at_top = (dropped > 0 and rewrite and not self.fusions[top].residual
                       and _factorizable(self.decoder[top]))
        skips, picked = [], False                    # picked: skips[0] holds the kept frames
        for level, down in enumerate(self.encoder):
            skips.append(x)
            if level == 0 and lazy_pad:
                first = _conv_of_zero_padded(down, x, pad, (b, dropped) if pick_at_top else None)
                if first is None:
                    x = down(F.pad(x, (0, pad[2], 0, pad[1], 0, pad[0])))
                else:
                    x, skips[0] = first
                    picked = pick_at_top
            else:
                x = down(x)                                          # (BT, 2C', X'/2, ...)

        levels = zip(self.fusions, self.decoder, reversed(skips))
        for level, (fusion, up, skip) in enumerate(levels):
            u = x.view(b, t, *x.shape[1:])                           # (B, T, E_i, X', Y', Z')
            if rewrite and not fusion.residual and _factorizable(up):
                # TAF's output is plane[x, y] + line[z]: never broadcast it to the volume
                plane, line = fusion.views(u)                 # (B, T, X', Y', E), (B, T, Z', E)
                at_top = level == top and pick_at_top
                x = upsample_block_factored(up[1], plane.flatten(0, 1).permute(0, 3, 1, 2),
                                            line.flatten(0, 1).transpose(1, 2),
                                            keep=size if level == top else None,
                                            samples=(lambda v: _frames_from(v, b, dropped))
                                            if at_top else None)
                if at_top:                                           # (B * last, E_i/2, ...)
                    skip = skip if picked else _frames_from(skip, b, dropped)
                    dropped = 0
            else:                                                    # (BT, E_i/2, 2X', ...)
                x = _upsample_conv(up, fusion(u).flatten(0, 1))      # (BT, E_i/2, 2x ...)
            if level == top:                # unpad before the last skip: no padded sum to crop
                x = crop_add(x, skip, size)                          # (BT, C, X, Y, Z)
            else:
                x = x + skip

        x = x.reshape(b, -1, *x.shape[1:])                           # (B, T, C, X, Y, Z)
        return drop_leading(x, dropped) if dropped else x            # (B, last, C, ...)

    def _padded_in_proj(self, x: torch.Tensor, pad: list[int], rewrite: bool) -> torch.Tensor:
        """``in_proj(zero_pad_high_end(x, pad))``; (BT, Cin, X, Y, Z) -> (BT, C, Xp, Yp, Zp).

        With ``rewrite`` the conv runs only on the voxels whose receptive field reaches
        real input (up to ``kernel // 2`` past each high end); beyond that a bias-free conv of
        zeros is exactly 0, so those voxels are zero-filled before the norm (which, in training,
        still sees the whole padded volume, as before).  At the paper grid (Z 10 -> 16) this is
        5/16 of the Observer's largest conv.
        """
        block = self.in_proj
        conv = block[0] if isinstance(block, ConvNormAct) else None
        if (not rewrite or conv is None or conv.bias is not None
                or conv.stride != (1,) * 3 or conv.dilation != (1,) * 3
                or conv.padding_mode != "zeros" or conv.padding != (conv.kernel_size[0] // 2,) * 3
                or not any(pad)):
            return block(F.pad(x, (0, pad[2], 0, pad[1], 0, pad[0])))
        reach = conv.padding[0]
        inner = [min(p, reach) for p in pad]                         # zeros the conv must see
        # padded straight into the conv's fast layout, and its output padded straight back
        x = conv(pad_high_end(x, inner, fast_conv_format(conv, x)))
        rest = [p - i for p, i in zip(pad, inner)]
        x = pad_high_end(x, rest)                                    # exact zeros beyond reach
        for layer in list(block)[1:]:                                # norm, act
            x = layer(x)
        return x


def _frames_from(x: torch.Tensor, b: int, first: int) -> torch.Tensor:
    """(B*T, ...) time-folded -> (B*(T - first), ...): each sequence's frames from ``first`` on
    (its backward writes zeros only into the dropped frames)."""
    return drop_leading(x.unflatten(0, (b, -1)), first).flatten(0, 1)


def _conv_outputs(length: int, conv: nn.Conv3d, axis: int) -> int:
    """How many outputs ``conv`` makes along ``axis`` from an input ``length`` long."""
    return (length + 2 * conv.padding[axis] - conv.kernel_size[axis]) // conv.stride[axis] + 1


def _live_length(size: int, padded: int, conv: nn.Conv3d, axis: int) -> int:
    """The input length (real voxels + the zeros after them) over which ``conv`` yields every
    output of the ``padded``-long zero-padded axis whose receptive field reaches real input;
    the outputs after those read only zeros (exactly 0 for a bias-free conv)."""
    k, s, p = conv.kernel_size[axis], conv.stride[axis], conv.padding[axis]
    live = min(_conv_outputs(padded, conv, axis), (size - 1 + p) // s + 1)  # last reading real
    return min(padded, max(size, s * (live - 1) + k - 2 * p))


def _conv_of_zero_padded(down: nn.Module, unpadded: torch.Tensor, pad: list[int],
                         frames: tuple[int, int] | None = None,
                         ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(down(zero_pad_high_end(unpadded, pad)), skip)`` for a bias-free ConvNormAct, with the
    conv run only as far as its outputs read real voxels: the rest are exact zeros, padded in
    before the norm (which, in training, still sees the whole padded volume).  The conv's input,
    kept for the backward, is the real volume plus the few zeros its live outputs read (at the
    paper grid: the Refiner's first down-sampling conv on Z 11 instead of 16, and no 16-deep copy
    at all).  ``skip`` is ``unpadded``, or with ``frames`` = (B, dropped) each sequence's frames
    from ``dropped`` on (:func:`.layers.pad_and_pick`).  None if ``down`` is not such a block."""
    conv, *norm_act = down
    if (not isinstance(conv, nn.Conv3d) or conv.bias is not None or conv.padding_mode != "zeros"
            or conv.dilation != (1, 1, 1)):
        return None
    size = unpadded.shape[-3:]
    padded = [n + p for n, p in zip(size, pad)]
    live = [_live_length(n, full, conv, axis) for axis, (n, full) in enumerate(zip(size, padded))]
    # the pad is a copy anyway, so it writes channels-last on CPU, where this conv's backward
    # is then ~2x faster and skips a reorder copy of its input-sized gradient (NCDHW does both)
    layout = torch.channels_last_3d if unpadded.device.type == "cpu" else torch.contiguous_format
    zeros = [n - s for n, s in zip(live, size)]
    if frames is None:
        x, skip = pad_high_end(unpadded, zeros, layout), unpadded
    else:
        x, skip = pad_and_pick(unpadded, zeros, layout, *frames)
    x = conv(x)                                                      # (BT, C', live outputs)
    outputs = [_conv_outputs(full, conv, a) for a, full in enumerate(padded)]
    x = pad_high_end(x, [n - s for n, s in zip(outputs, x.shape[2:])])  # NCDHW for the norm
    for layer in norm_act:
        x = layer(x)
    return x, skip


def make_e4a_factory(embed_dims: int = 32, downsample_layers: int = 3,
                     in_proj_kernel_size: int = 3, window_size: int = 7,
                     channels_per_head: int = 32, height_kernel_size: int = 3,
                     ) -> Callable[[int, int], nn.Module]:
    """A ``representation_factory(in_channels, timesteps)`` building E4A modules for a branch."""

    def factory(in_channels: int, timesteps: int) -> nn.Module:
        return E4A(in_channels, embed_dims, timesteps, downsample_layers=downsample_layers,
                   in_proj_kernel_size=in_proj_kernel_size, window_size=window_size,
                   channels_per_head=channels_per_head, height_kernel_size=height_kernel_size)

    return factory
