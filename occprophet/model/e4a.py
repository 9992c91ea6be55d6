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


def _border_slices(size: int, keep: int | None = None) -> tuple[slice, slice, slice]:
    """The positions of an axis by which 3-tap neighbours exist: first, interior, last; with
    ``keep``, only those before it (a class wholly past it is an empty slice)."""
    keep = size if keep is None else keep
    return tuple(slice(min(a, keep), min(b, keep))
                 for a, b in ((0, 1), (1, size - 1), (size - 1, size)))


def _border_classes(size: int, like: torch.Tensor) -> torch.Tensor:
    """(size, 3) indicator: which border class (first / interior / last) each position of an
    axis (size >= 2) is in, in ``like``'s dtype and device."""
    classes = torch.ones(size, dtype=torch.long, device=like.device)
    classes[0], classes[-1] = 0, 2
    return F.one_hot(classes, 3).to(like.dtype)


class _BorderClassSum(torch.autograd.Function):
    """out[n, o, x, y, z] = plane[n, cz, o, x, y] + line[n, cx, cy, o, z], c* the border class
    (first / interior / last) of each position of the full (X, Y, Z) volume, written only for
    the positions before ``keep`` (a high-end crop; the whole volume when None).

    plane (N, 3, Co, X, Y), line (N, 3, 3, Co, Z) -> out (N, Co, *keep), NCDHW contiguous.
    Written block by block (27 broadcast adds into one buffer) instead of a gather and
    in-place slice adds: the forward writes the volume once, and the backward is two
    reductions of the gradient with no zero-filled or cloned volume (what autograd made of
    ``index_select`` + ``out[rows] += ...``: a third of the branch's copies and fills).
    """

    @staticmethod
    def forward(ctx, plane, line, keep=None):
        n, _, co, x, y = plane.shape
        z = line.shape[-1]
        keep = (x, y, z) if keep is None else tuple(keep)
        ctx.full = x, y, z
        out = plane.new_empty(n, co, *keep)
        for i, xs in enumerate(_border_slices(x, keep[0])):
            for j, ys in enumerate(_border_slices(y, keep[1])):
                for k, zs in enumerate(_border_slices(z, keep[2])):
                    torch.add(plane[:, k, :, xs, ys, None], line[:, i, j, :, None, None, zs],
                              out=out[:, :, xs, ys, zs])
        return out

    @staticmethod
    def backward(ctx, grad):
        (x, y, z), keep = ctx.full, grad.shape[2:]
        grad_plane = torch.stack([grad[..., zs].sum(-1) for zs in _border_slices(z, keep[2])], 1)
        if keep[:2] != (x, y):          # the plane's cropped-off rows / columns: no gradient
            grad_plane = _pad_plane(grad_plane, x, y)
        grad_line = torch.stack([torch.stack([grad[:, :, xs, ys].sum((2, 3))
                                              for ys in _border_slices(y, keep[1])], 1)
                                 for xs in _border_slices(x, keep[0])], 1)
        if keep[2] != z:
            grad_line = F.pad(grad_line, (0, z - keep[2]))
        return grad_plane, grad_line, None


def _pad_plane(grad_plane: torch.Tensor, x: int, y: int) -> torch.Tensor:
    """A plane gradient (N, 3, Co, X', Y') zero-padded at the high end to (N, 3, Co, X, Y)."""
    return F.pad(grad_plane, (0, y - grad_plane.shape[-1], 0, x - grad_plane.shape[-2]))


def upsample_conv_factored(conv: nn.Conv3d, plane: torch.Tensor,
                           line: torch.Tensor) -> torch.Tensor:
    """``conv(trilinear_x2(V))`` for V[n, :, x, y, z] = plane[n, :, x, y] + line[n, :, z].

    plane (N, E, X, Y), line (N, E, Z) -> (N, Cout, 2X, 2Y, 2Z), NCDHW contiguous.

    Why it is exact: trilinear interpolation is separable with weights summing to 1 per axis,
    so it maps plane + line to bilinear(plane) + linear(line).  A 3x3x3 conv (stride 1, zero
    padding 1) of P[x, y] + L[z] is a 3x3 2-D conv of P whose kernel is W summed over the taps
    dz that land inside the volume -- that depends on z only through "first / interior / last"
    -- plus a 3-tap 1-D conv of L whose kernel is W summed over the in-volume (dx, dy) taps, 3x3
    border classes of (x, y).  So 3 2-D convs and 9 1-D convs replace the 3-D conv: Z' times
    fewer MACs (16 at the paper's top level) and no upsampled E-channel volume in memory.  Only
    float rounding differs from ``conv(upsample(plane + line))`` (tests/test_speed_equivalence.py).
    """
    return _BorderClassSum.apply(*_factored_conv(conv, plane, line))  # (N, Co, X', Y', Z')


def _factored_conv(conv: nn.Conv3d, plane: torch.Tensor,
                   line: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two factors of ``conv(trilinear_x2(plane + line))`` (:func:`upsample_conv_factored`):
    plane (N, E, X, Y), line (N, E, Z) -> (N, 3, Co, X', Y') per z border class and
    (N, 3, 3, Co, Z') per (x, y) border class, out = plane_out[cz] + line_out[cx, cy]."""
    w = conv.weight                                                    # (Co, E, 3, 3, 3)
    co = w.shape[0]
    plane = F.interpolate(plane, scale_factor=2, mode="bilinear", align_corners=False)
    line = F.interpolate(line, scale_factor=2, mode="linear", align_corners=False)
    n = plane.shape[0]

    # which of the 3 taps exist, per border class (first / interior / last): (taps, classes)
    taps = torch.tensor([[0, 1, 1], [1, 1, 1], [1, 1, 0]], dtype=w.dtype, device=w.device).T

    # 2-D part: one conv with the 3 z-border kernels stacked on the output channels
    plane_kernels = torch.einsum("oixyz,zc->coixy", w, taps).reshape(3 * co, *w.shape[1:4])
    plane_out = F.conv2d(plane, plane_kernels, padding=1).unflatten(1, (3, co))  # (N,3,Co,X',Y')

    # 1-D part: one conv with the 3x3 (x, y)-border kernels stacked on the output channels
    line_kernels = torch.einsum("oixyz,xa,yb->aboiz", w, taps, taps).reshape(9 * co, w.shape[1], 3)
    line_out = F.conv1d(line, line_kernels, padding=1).view(n, 3, 3, co, -1)  # (N,3,3,Co,Z')
    return plane_out, line_out


#: the smallest outputs (Z' deep, X'Y'Z' voxels per sample) whose norm runs on the factors: each
#: of its ~12 passes over the plane factor (N, 3, Co, X', Y') costs 3 / Z' of a pass over the
#: volume, against the ~6 volume passes of the norm it replaces, so it pays from Z' ~ 6; and its
#: ~40 small ops cost more than a small volume's passes (measured, cpu-smoke train step with the
#: factored norm at its 16 x 16 x 8 top level: 6-12 % slower; the paper's 64 x 64 x 8 and
#: 128 x 128 x 16 levels: faster)
FACTORED_NORM_MIN_DEPTH = 8
FACTORED_NORM_MIN_VOXELS = 32768


def upsample_block_factored(block: nn.Sequential, plane: torch.Tensor, line: torch.Tensor,
                            keep: tuple[int, int, int] | None = None,
                            samples: Callable[[torch.Tensor], torch.Tensor] | None = None,
                            ) -> torch.Tensor:
    """``block(trilinear_x2(plane + line))[..., :keep]`` for the decoder's ConvNormAct ``block``
    (3x3x3 conv -> BatchNorm3d / GroupNorm -> activation), never building the pre-norm volume.

    plane (N, E, X, Y), line (N, E, Z) -> (N', Co, *keep) (``keep`` None: (2X, 2Y, 2Z)),
    NCDHW; on the fallback path (last sentence) the whole (N', Co, 2X, 2Y, 2Z) volume, for the
    caller to crop.
    ``samples`` (N, ...) -> (N', ...) picks the samples that are written (default: all); the
    norm's statistics still cover all N, as a norm of the whole batch followed by the pick does.

    Why: the conv's output is plane_out[cz] + line_out[cx, cy] (:func:`_factored_conv`), so the
    norm's statistics over the whole volume follow from sums over the two factors
    (:func:`_factored_moments`), and the norm's per-channel affine map applies to the factors
    too.  The volume is then written once, already normalised, and only where it is kept: at the
    top level the Z 16 -> 10 crop happens before anything is written, and the norm's backward
    runs on the factors, not on two full-volume passes (what the native BatchNorm backward and
    the crop's zero-filled gradient cost).  The statistics still cover the whole padded volume,
    as the literal ``crop(norm(conv(...)))`` computes them, and training-mode BatchNorm updates
    its running statistics as ``nn.BatchNorm3d`` does.  Any other norm (e.g. SyncBatchNorm
    under DDP), and volumes below ``FACTORED_NORM_MIN_DEPTH`` / ``FACTORED_NORM_MIN_VOXELS``,
    run the block's own layers on the factored conv's whole volume.
    """
    conv, *rest = block
    plane_out, line_out = _factored_conv(conv, plane, line)
    norm = rest[0] if rest else None
    if (type(norm) not in (nn.BatchNorm3d, nn.GroupNorm)
            or line_out.shape[-1] < FACTORED_NORM_MIN_DEPTH
            or _volume(plane_out, line_out) < FACTORED_NORM_MIN_VOXELS):
        x = _BorderClassSum.apply(plane_out, line_out)                 # (N, Co, X', Y', Z')
        for layer in rest:
            x = layer(x)
        return x if samples is None else samples(x)  # the whole volume: the caller crops
    scale, shift = _norm_affine(norm, plane_out, line_out)             # (N, Co) each
    plane_out = torch.addcmul(shift[:, None, :, None, None], plane_out,
                              scale[:, None, :, None, None])
    line_out = line_out * scale[:, None, None, :, None]
    if samples is not None:
        plane_out, line_out = samples(plane_out), samples(line_out)
    x = _BorderClassSum.apply(plane_out, line_out, keep)               # (N, Co, *keep)
    for layer in rest[1:]:                                             # the activation
        x = layer(x)
    return x


def _norm_affine(norm: nn.Module, plane: torch.Tensor,
                 line: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``norm(v) = v * scale + shift`` per (sample, channel) for v = plane[cz] + line[cx, cy]
    (:class:`_BorderClassSum`'s volume), with ``norm`` a BatchNorm3d or GroupNorm in its current
    mode; (N, 3, Co, X, Y), (N, 3, 3, Co, Z) -> scale, shift (N, Co).  A training BatchNorm
    updates its running statistics here, the way ``nn.BatchNorm3d.forward`` does."""
    n, _, co = plane.shape[:3]
    if isinstance(norm, nn.GroupNorm):
        groups = norm.num_groups

        def pool(v):                                   # (N, Co) -> (N, Co): the group's total
            return v.view(n, groups, -1).sum(-1, keepdim=True).expand(n, groups, co // groups
                                                                      ).reshape(n, co)
        mean, var = _factored_moments(plane, line, pool, co // groups)
    else:
        mean, var = _batch_norm_statistics(norm, plane, line)
    invstd = torch.rsqrt(var + norm.eps)
    scale = invstd if norm.weight is None else invstd * norm.weight
    shift = -mean * scale if norm.bias is None else norm.bias - mean * scale
    return scale, shift


def _batch_norm_statistics(bn: nn.BatchNorm3d, plane: torch.Tensor,
                           line: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance (N, Co) that ``bn`` normalises the factored volume with, and its
    running-statistics update, following ``nn.modules.batchnorm._BatchNorm.forward``."""
    n = plane.shape[0]
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        factor = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
    batch_stats = bn.training or (bn.running_mean is None and bn.running_var is None)
    if not batch_stats:
        return bn.running_mean.expand(n, -1), bn.running_var.expand(n, -1)

    def pool(v):                                       # (N, Co) -> (N, Co): the batch's total
        return v.sum(0, keepdim=True).expand_as(v)

    mean, var = _factored_moments(plane, line, pool, n)
    if bn.training and bn.running_mean is not None:
        count = n * _volume(plane, line)
        with torch.no_grad():
            bn.running_mean.mul_(1 - factor).add_(mean[0], alpha=factor)
            bn.running_var.mul_(1 - factor).add_(var[0] * (count / max(count - 1, 1)),
                                                 alpha=factor)
    return mean, var


def _volume(plane: torch.Tensor, line: torch.Tensor) -> int:
    """Voxels per (sample, channel) of the factored volume."""
    return plane.shape[-2] * plane.shape[-1] * line.shape[-1]


def _factored_moments(plane: torch.Tensor, line: torch.Tensor, pool,
                      members: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and biased variance of v = plane[cz] + line[cx, cy] over each statistics group.

    plane (N, 3, Co, X, Y), line (N, 3, 3, Co, Z) -> mean, var (N, Co), each entry the value
    of its (sample, channel)'s group.  ``pool`` sums an (N, Co) tensor over a group and
    broadcasts the total back (BatchNorm: over the batch; GroupNorm: over the group's
    channels); ``members`` (N, Co) entries make up a group.

    Sums over the volume are sums over the factors weighted by how many voxels each border
    class covers.  The variance is taken about the group's mean of each factor separately, so
    that a large offset shared by plane and line (cancelling in v) does not cancel in fp32:
    sum (p + l)^2 = sum p^2 + sum l^2 + 2 sum_{k, i, j} (sum_{x, y in class i, j} p_k)
    (sum_{z in class k} l_ij).
    """
    x, y, z = plane.shape[-2], plane.shape[-1], line.shape[-1]
    in_x, in_y, in_z = (_border_classes(n, plane) for n in (x, y, z))  # (n, 3) indicators
    wz, wxy = in_z.sum(0), in_x.sum(0)[:, None] * in_y.sum(0)          # voxels per class
    count = members * x * y * z

    plane_sum = torch.einsum("nkc,k->nc", plane.sum((-2, -1)), wz)
    line_sum = torch.einsum("nijc,ij->nc", line.sum(-1), wxy)
    plane_mean, line_mean = pool(plane_sum) / count, pool(line_sum) / count
    p = plane - plane_mean[:, None, :, None, None]                     # (N, 3, Co, X, Y)
    q = line - line_mean[:, None, None, :, None]                       # (N, 3, 3, Co, Z)

    square = (torch.einsum("nkc,k->nc", p.square().sum((-2, -1)), wz)
              + torch.einsum("nijc,ij->nc", q.square().sum(-1), wxy))
    # block sums as products with the class indicators (their backward writes each gradient
    # once; slices' backward would zero-fill one plane-sized gradient per block)
    p_blocks = torch.einsum("nkcxy,xi,yj->nkcij", p, in_x, in_y)       # (N, 3k, Co, 3i, 3j)
    q_blocks = torch.einsum("nijcz,zk->nijck", q, in_z)                # (N, 3i, 3j, Co, 3k)
    cross = torch.einsum("nkcij,nijck->nc", p_blocks, q_blocks)
    return plane_mean + line_mean, pool(square + 2 * cross) / count


def _factorizable(up: nn.Sequential) -> bool:
    """``up`` is trilinear x2 (half-pixel) -> the plain 3x3x3 / stride 1 / padding 1 conv that
    :func:`upsample_conv_factored` rewrites (every upsampled axis then has >= 2 positions)."""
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
    (plane + line) instead of their broadcast volume (:func:`upsample_conv_factored`), and with
    an identity input projection the padded input is never built: the first down-sampling conv
    runs only as far as its outputs read real voxels (:func:`_conv_of_zero_padded`); on large
    volumes each decoder level's norm works on those factors, so the top level writes only the
    kept (cropped; with ``forward(..., last=k)`` the last k frames') voxels
    (:func:`upsample_block_factored`).  The function is the same, only float rounding differs.
    Off,
    and always on the ``meta`` device (where ``profiling`` counts FLOPs), the literal
    formulation runs, so the counted MACs stay the architecture's (the figure the paper
    reports), not the smaller executed ones.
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
