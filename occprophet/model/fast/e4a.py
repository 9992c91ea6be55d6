"""E4A and TAF on the fast path (:mod:`occprophet.model.fast`): the same functions as
``E4A.forward`` and ``TriplingAttentionFusion.forward`` with the work that is known to be zero
skipped, the decoder on TAF's two factors, and CPU-friendly layouts."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..layers import ConvNormAct, fold_time
from .factored import upsample_block_factored
from .layouts import crop_add, drop_leading, fast_conv_format, pad_and_pick, pad_high_end


def taf_forward(m: nn.Module, u: torch.Tensor) -> torch.Tensor:
    """``TriplingAttentionFusion.forward`` of ``m``: U (B, T, E, X, Y, Z) -> (B, T, E, X, Y, Z),
    laid out (B, T, X, Y, Z, E): ``out.flatten(0, 1)`` is a channels_last_3d (B*T, E, X, Y, Z)
    view (what the channels-last upsample and conv after it read without a copy)."""
    plane, line = taf_factors(m, u)                              # (B, T, X, Y, E), (B, T, Z, E)
    out = plane[:, :, :, :, None, :] + line[:, :, None, None, :, :]     # (B, T, X, Y, Z, E)
    out = out.permute(0, 1, 5, 2, 3, 4)              # no copy          # (B, T, E, X, Y, Z)
    return out + u if m.residual else out


def e4a_forward(m: nn.Module, feats: torch.Tensor, last: int | None = None) -> torch.Tensor:
    """``E4A.forward`` of ``m`` on the fast path: the same (B, T, C, X, Y, Z) (with ``last``,
    (B, last, C, X, Y, Z)), computed with the rewrites of the package docstring; with ``last``
    the full-resolution top level is written for the kept frames only (its norm's statistics
    still cover every frame)."""
    x, b, t = fold_time(feats)                                   # (BT, Cin, X, Y, Z)
    dropped = 0 if last is None else t - last                    # leading frames cut
    size = x.shape[-3:]
    pad = m.padding(size)                                        # zeros after X, Y, Z
    # identity in-projection of a padded grid: the padded input is never built; the first
    # conv reads the real voxels (+ the zeros it needs), the top skip is cropped anyway
    lazy_pad = isinstance(m.in_proj, nn.Identity) and any(pad)
    x = x if lazy_pad else _padded_in_proj(m.in_proj, x, pad)  # (BT, C, Xp, Yp, Zp)

    top = len(m.decoder) - 1
    # only the kept frames of the top level are written (factored top level, below)
    pick_at_top = (dropped > 0 and not m.fusions[top].residual
                   and _factorizable(m.decoder[top]))
    skips, picked = [], False                    # picked: skips[0] holds the kept frames
    for level, down in enumerate(m.encoder):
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

    levels = zip(m.fusions, m.decoder, reversed(skips))
    for level, (fusion, up, skip) in enumerate(levels):
        u = x.view(b, t, *x.shape[1:])                           # (B, T, E_i, X', Y', Z')
        if not fusion.residual and _factorizable(up):
            # TAF's output is plane[x, y] + line[z]: never broadcast it to the volume
            plane, line = taf_factors(fusion, u)                 # (B, T, X', Y', E), (B, T, Z', E)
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
            x = _upsample_conv(up, taf_forward(fusion, u).flatten(0, 1))      # (BT, E_i/2, 2x ...)
        if level == top:                # unpad before the last skip: no padded sum to crop
            x = crop_add(x, skip, size)                          # (BT, C, X, Y, Z)
        else:
            x = x + skip

    x = x.reshape(b, -1, *x.shape[1:])                           # (B, T, C, X, Y, Z)
    return drop_leading(x, dropped) if dropped else x            # (B, last, C, ...)


def _padded_in_proj(block: nn.Module, x: torch.Tensor, pad: list[int]) -> torch.Tensor:
    """``in_proj(zero_pad_high_end(x, pad))``; (BT, Cin, X, Y, Z) -> (BT, C, Xp, Yp, Zp).

    The conv runs only on the voxels whose receptive field reaches
    real input (up to ``kernel // 2`` past each high end); beyond that a bias-free conv of
    zeros is exactly 0, so those voxels are zero-filled before the norm (which, in training,
    still sees the whole padded volume, as before).  At the paper grid (Z 10 -> 16) this is
    5/16 of the Observer's largest conv.
    """
    conv = block[0] if isinstance(block, ConvNormAct) else None
    if (conv is None or conv.bias is not None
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

    ``x`` is TAF's output (:func:`taf_forward`), channels_last_3d per frame.  On CPU the
    upsample and the 3x3x3 conv both take their channels-last kernels, and the conv output is
    made contiguous before the norm: the channels-last BatchNorm kernel accumulates its
    statistics less accurately, and the skip add and the next TAF expect NCDHW.  Elsewhere the
    input is made NCDHW first.  Same modules and the same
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
    from ``dropped`` on (:func:`.layouts.pad_and_pick`).  None if ``down`` is not such a block."""
    conv, *norm_act = down
    if (not isinstance(conv, nn.Conv3d) or conv.bias is not None or conv.padding_mode != "zeros"
            or conv.dilation != (1, 1, 1)):
        return None
    size = unpadded.shape[-3:]
    padded = [n + p for n, p in zip(size, pad)]
    live = [_live_length(n, full, conv, axis) for axis, (n, full) in enumerate(zip(size, padded))]
    # the pad is a copy anyway, so it writes channels-last on CPU, where this conv's backward
    # is then faster and skips a reorder copy of its input-sized gradient (NCDHW does both)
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


def taf_factors(m: nn.Module, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two factors of TAF ``m``'s (residual-free) output: ``out = plane[x, y] + line[z]``,
    ``plane`` = BEV + scene (B, T, X, Y, E) and ``line`` = height (B, T, Z, E), both contiguous.

    The E4A decoder consumes these instead of the broadcast volume: upsampling and the 3x3x3
    conv of a sum of a plane and a line factor into 2-D and 1-D ops
    (:func:`.factored.upsample_conv_factored`), which is where most of the branch's time went.
    """
    scene, bev, height = m.views(u, means=view_means)   # (B, T, E), (B, T, X, Y, E), (B, T, Z, E)
    plane = bev.contiguous() + scene[:, :, None, None, :]
    return plane, height.contiguous()


def view_means(frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, E, X, Y, Z) -> its means over X, Y, Z (N, E), over Z (N, E, X, Y), over X, Y (N, E, Z).

    Why not three ``mean`` calls: autograd would write one full-volume gradient per mean and
    then add them up; here the backward writes the volume once (one broadcast sum).
    """
    return _ViewMeans.apply(frames)


class _ViewMeans(torch.autograd.Function):
    @staticmethod
    def forward(ctx, frames):
        ctx.shape = frames.shape
        return frames.mean(dim=(2, 3, 4)), frames.mean(dim=4), frames.mean(dim=(2, 3))

    @staticmethod
    def backward(ctx, grad_scene, grad_plane, grad_line):
        n, e, x, y, z = ctx.shape      # unused outputs' gradients arrive as zeros (materialized)
        plane = grad_plane / z + (grad_scene / (x * y * z))[:, :, None, None]   # (N, E, X, Y)
        line = grad_line / (x * y)                                               # (N, E, Z)
        # written NCDHW-contiguous: the broadcast sum alone would take its strides from the
        # incoming BEV gradient (channels-last after the Swin block's permute)
        out = plane.new_empty(n, e, x, y, z)
        return torch.add(plane[..., None], line[:, :, None, None, :], out=out)  # (N, E, X, Y, Z)
