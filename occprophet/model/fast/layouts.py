"""Memory layouts and copy-free autograd helpers of the fast path (:mod:`occprophet.model.fast`).

Each function computes what a plain expression computes (named in its docstring) with fewer
copies or in a layout whose kernels are faster on the CPU; ``tests/test_speed_equivalence.py``
holds them to the plain expressions.  Where each gain was measured: docs/performance.md.
"""

from __future__ import annotations

import torch
from torch import nn


def conv_norm_act(block: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``block(x)`` for a ConvNormAct (conv -> norm [-> act]), its conv in the fast layout."""
    conv, *norm_act = block
    x = conv_in_fast_layout(conv, x)
    for layer in norm_act:
        x = layer(x)
    return x


def conv_in_fast_layout(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)`` with an NCDHW result; on CPU a stride-1 3-D conv (kernel > 1) runs
    channels-last.

    Why: the contiguous CPU kernels' backward is several times slower.  A stride-2 conv runs
    faster channels-last too, but converting its input and gradient costs as much, so only a
    producer that writes its input anyway (:func:`pad_high_end`) runs it so.  The result is made
    contiguous again because the channels-last BatchNorm / GroupNorm kernels accumulate their
    statistics less accurately, and the two copies cost little next to the conv.  The figures:
    docs/performance.md, "Why each layout".
    """
    memory_format = fast_conv_format(conv, x)
    if memory_format == torch.contiguous_format:
        return conv(x)
    return conv(x.contiguous(memory_format=memory_format)).contiguous()


def fast_conv_format(conv: nn.Module, x: torch.Tensor) -> torch.memory_format:
    """The layout :func:`conv_in_fast_layout` runs ``conv`` on ``x`` in (for a producer that
    can write it directly): channels-last-3d for a stride-1 3-D conv (kernel > 1) on CPU."""
    if (x.device.type == "cpu" and isinstance(conv, nn.Conv3d) and conv.stride == (1, 1, 1)
            and conv.kernel_size != (1, 1, 1)):
        return torch.channels_last_3d
    return torch.contiguous_format


def pad_high_end(x: torch.Tensor, pad: list[int],
                 memory_format: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
    """``F.pad(x, zeros after the last X, Y, Z voxel)`` for (N, C, X, Y, Z), written once in
    ``memory_format``: (N, C, X, Y, Z) -> (N, C, X + pad[0], Y + pad[1], Z + pad[2]).

    Why: padding and changing the layout are then one pass instead of two (``F.pad`` and then
    ``contiguous(memory_format=...)``), and the backward is a view of the incoming gradient,
    not a copy: whoever needs another layout converts it once.
    """
    return _PadHighEnd.apply(x, _padded_shape(x, pad), memory_format)


def pad_and_pick(x: torch.Tensor, pad: list[int], memory_format: torch.memory_format,
                 batch: int, dropped: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pad_high_end(x, pad, memory_format), frames of x)`` for a time-folded (B*T, C, X, Y, Z)
    ``x`` read twice: zero-padded (a conv's input) and as each sequence's frames from
    ``dropped`` on (a skip; a view when ``batch`` is 1).

    Why one function: the backward writes x's gradient once -- the padded gradient cropped
    into one NCDHW buffer, the frames' gradient added in place -- where autograd would make the
    frames' full-size zero-padded gradient and then a third buffer for the sum of the two.
    """
    return _PadAndPick.apply(x, _padded_shape(x, pad), memory_format, batch, dropped)


def crop_add(a: torch.Tensor, b: torch.Tensor, size: tuple[int, int, int]) -> torch.Tensor:
    """``a[..., :X, :Y, :Z] + b[..., :X, :Y, :Z]`` (X, Y, Z = ``size``), NCDHW.

    Why: the backward of a plain crop zero-fills the whole uncropped gradient and then copies
    into it; here each cropped input's gradient is written once (zeros only in the cropped-off
    tail).
    """
    return _CropAdd.apply(a, b, tuple(size))


def drop_leading(x: torch.Tensor, count: int, dim: int = 1) -> torch.Tensor:
    """``x.narrow(dim, count, x.shape[dim] - count)`` (a view) whose backward writes zeros only
    into the dropped slots, instead of zero-filling the whole gradient and copying into it."""
    return _DropLeading.apply(x, count, dim)


def _padded_shape(x: torch.Tensor, pad: list[int]) -> tuple[int, ...]:
    """The shape of (N, C, X, Y, Z) ``x`` after ``pad`` more voxels at the high end of X, Y, Z."""
    return (*x.shape[:-3], *(n + p for n, p in zip(x.shape[-3:], pad)))


def _zero_padded(x: torch.Tensor, shape: tuple[int, ...],
                 memory_format: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
    """``x`` (N, C, X, Y, Z) at the low-index corner of a new ``shape`` tensor, zeros after."""
    x_size = x.shape[-3:]
    out = torch.empty(shape, dtype=x.dtype, device=x.device, memory_format=memory_format)
    out[..., :x_size[0], :x_size[1], :x_size[2]].copy_(x)
    out[..., x_size[0]:, :, :].zero_()     # the three trailing slabs (corners twice, cheaply)
    out[..., :, x_size[1]:, :].zero_()
    out[..., :, :, x_size[2]:].zero_()
    return out


class _PadHighEnd(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, shape, memory_format):
        ctx.size = x.shape[-3:]
        return _zero_padded(x, shape, memory_format)

    @staticmethod
    def backward(ctx, grad):
        x, y, z = ctx.size
        return grad[..., :x, :y, :z], None, None


class _PadAndPick(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, shape, memory_format, batch, dropped):
        ctx.shape, ctx.batch, ctx.dropped = x.shape, batch, dropped
        picked = x.unflatten(0, (batch, -1))[:, dropped:].flatten(0, 1)
        return _zero_padded(x, shape, memory_format), picked

    @staticmethod
    def backward(ctx, grad_padded, grad_picked):
        x, y, z = ctx.shape[-3:]
        out = grad_picked.new_empty(ctx.shape)                     # NCDHW
        out.copy_(grad_padded[..., :x, :y, :z])
        out.unflatten(0, (ctx.batch, -1))[:, ctx.dropped:].add_(
            grad_picked.unflatten(0, (ctx.batch, -1)))
        return out, None, None, None, None


class _CropAdd(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b, size):
        ctx.shapes = a.shape, b.shape
        x, y, z = size
        return a[..., :x, :y, :z] + b[..., :x, :y, :z]

    @staticmethod
    def backward(ctx, grad):
        shape_a, shape_b = ctx.shapes
        grad_a = grad if shape_a == grad.shape else _zero_padded(grad, shape_a)
        grad_b = grad if shape_b == grad.shape else _zero_padded(grad, shape_b)
        return grad_a, grad_b, None


class _DropLeading(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, count, dim):
        ctx.count, ctx.dim, ctx.shape = count, dim, x.shape
        return x.narrow(dim, count, x.shape[dim] - count)

    @staticmethod
    def backward(ctx, grad):
        out = grad.new_empty(ctx.shape)
        out.narrow(ctx.dim, 0, ctx.count).zero_()
        out.narrow(ctx.dim, ctx.count, grad.shape[ctx.dim]).copy_(grad)
        return out, None, None
