"""The E4A decoder's upsample -> 3x3x3 conv -> norm -> activation on a plane + line volume.

TAF's output is plane[x, y] + line[z]; trilinear x2 and a 3x3x3 conv map such a volume to
plane_out[cz, x, y] + line_out[cx, cy, z] (c* the border class of a position), and the norm's
statistics follow from the two factors, so the decoder never builds the broadcast volume nor
the pre-norm one (:func:`upsample_conv_factored`, :func:`upsample_block_factored`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn


def _border_slices(size: int, keep: int | None = None) -> tuple[slice, slice, slice]:
    """The positions of an axis by which 3-tap neighbours exist: first, interior, last; with
    ``keep``, only those before it (a class wholly past it is an empty slice)."""
    keep = size if keep is None else keep
    return tuple(slice(min(a, keep), min(b, keep))
                 for a, b in ((0, 1), (1, size - 1), (size - 1, size)))


def _border_classes(size: int, like: torch.Tensor) -> torch.Tensor:
    """(size, 3) indicator: which border class (first / interior / last) each position of an
    axis (size >= 2) is in, in ``like``'s dtype and device."""
    position = torch.arange(size, device=like.device)
    first, last = position == 0, position == size - 1
    # comparisons, not one_hot: one_hot checks its input's range on the host (a GPU sync)
    return torch.stack([first, ~(first | last), last], dim=-1).to(like.dtype)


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


def _border_class_taps(w: torch.Tensor, dim: int) -> torch.Tensor:
    """A 3-tap kernel axis ``dim`` summed over the taps that exist in each border class
    (first voxel: taps 1-2, interior: 0-2, last: 0-1), stacked in front: (3, ...)."""
    return torch.stack([w.narrow(dim, 1, 2).sum(dim), w.sum(dim), w.narrow(dim, 0, 2).sum(dim)])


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

    # 2-D part: one conv with the 3 z-border kernels stacked on the output channels
    plane_kernels = _border_class_taps(w, 4).reshape(3 * co, *w.shape[1:4])  # (3 Co, E, 3, 3)
    plane_out = F.conv2d(plane, plane_kernels, padding=1).unflatten(1, (3, co))  # (N,3,Co,X',Y')

    # 1-D part: one conv with the 3x3 (x, y)-border kernels stacked on the output channels
    by_x = _border_class_taps(w, 2)                                    # (3, Co, E, 3, 3)
    line_kernels = _border_class_taps(by_x, 3).transpose(0, 1).reshape(9 * co, w.shape[1], 3)
    line_out = F.conv1d(line, line_kernels, padding=1).view(n, 3, 3, co, -1)  # (N,3,3,Co,Z')
    return plane_out, line_out


#: the smallest outputs (Z' deep, X'Y'Z' voxels per sample) whose norm runs on the factors: each
#: of its ~12 passes over the plane factor (N, 3, Co, X', Y') costs 3 / Z' of a pass over the
#: volume, against the ~6 volume passes of the norm it replaces, so it pays from Z' ~ 6; and its
#: ~40 small ops cost more than a small volume's passes (docs/performance.md, "Why each layout")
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
