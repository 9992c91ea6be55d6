"""Small building blocks shared by every model part.

``ConvNormAct`` is the plain-PyTorch stand-in for mmcv's ``ConvModule``: a bias-free conv, a
BatchNorm (converted to SyncBatchNorm under DDP by the trainer, never here) and a ReLU, with
kaiming-normal (fan_out) init.  Keeping it in one place means every conv in the model is
initialised the same way.
"""

from __future__ import annotations

import torch
from torch import nn
from torchvision.ops import DeformConv2d

_CONV = {1: nn.Conv1d, 2: nn.Conv2d, 3: nn.Conv3d}
_NORM = {1: nn.BatchNorm1d, 2: nn.BatchNorm2d, 3: nn.BatchNorm3d}


class ConvNormAct(nn.Sequential):
    """Conv(bias=False) -> BatchNorm -> ReLU for 1-, 2- or 3-D inputs."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        padding: int | None = None,
        dims: int = 3,
        act: bool = True,
        groups: int = 1,
        dilation: int = 1,
    ) -> None:
        if padding is None:
            padding = dilation * (kernel_size // 2)
        conv = _CONV[dims](
            in_channels, out_channels, kernel_size, stride=stride, padding=padding,
            groups=groups, dilation=dilation, bias=False,
        )
        nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        norm = _NORM[dims](out_channels)
        layers: list[nn.Module] = [conv, norm]
        if act:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, *norm_act = self
        x = conv_in_fast_layout(conv, x)
        for layer in norm_act:
            x = layer(x)
        return x


def conv_in_fast_layout(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)`` with an NCDHW result; on CPU a stride-1 3-D conv (kernel > 1) runs
    channels-last.

    Why: the contiguous CPU kernels' backward is several times slower (measured with 2 threads,
    (9, 8 -> 8, 64x64x8): 7.6 s vs 0.35 s; (3, 70 -> 32, 128x128x11): 5.0 s vs 4.2 s).  A
    stride-2 conv runs faster channels-last too (forward and input gradient ~2x at
    (9, 32 -> 64, 128x128x11)), but converting its input and gradient costs as much, so only a
    producer that writes its input anyway (:func:`pad_high_end`) runs it so; 1x1x1 convs were
    not measured.  The result is made contiguous again because the channels-last BatchNorm /
    GroupNorm kernels accumulate their statistics in plain fp32 sums (relative error ~1e-4 at
    786k voxels against ~1e-7 contiguous), and the two copies cost little next to the conv.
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


def group_norm_groups(channels: int, max_groups: int = 32, min_group_size: int = 4) -> int:
    """Groups of the GroupNorm that replaces a BatchNorm: the most groups (<= ``max_groups``)
    that divide ``channels`` and keep at least ``min_group_size`` channels each (1 at worst)."""
    limit = max(1, min(max_groups, channels // min_group_size))
    return max(g for g in range(1, limit + 1) if channels % g == 0)


def batch_norm_to_group_norm(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm1d/2d/3d under ``module`` by a GroupNorm of the same width.

    Why: with one sample per worker (our CPU runs; no SyncBatchNorm on gloo), BatchNorm over
    B*T = 3 frames of one sequence learns within-sequence statistics that its running averages
    do not reproduce at eval time; the scene/condition vectors (spatial size 1) are hit hardest.
    GroupNorm has no batch dependence.  The affine parameters are the same (2 per channel), so
    parameter counts and MACs do not change; only the running-statistics buffers go.
    """
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm):
            c = child.num_features
            norm = nn.GroupNorm(group_norm_groups(c), c, eps=child.eps, affine=child.affine)
            setattr(module, name, norm)
        else:
            batch_norm_to_group_norm(child)
    return module


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of parameters (the paper's N_p counts trainable ones)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def fold_time(x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """(B, T, ...) -> (B*T, ...), returning B and T to unfold later."""
    b, t = x.shape[:2]
    return x.reshape(b * t, *x.shape[2:]), b, t


class DeformableConv2d(DeformConv2d):
    """A deformable conv that predicts its own offsets (mmcv ``DeformConv2dPack``).

    The offset conv is zero-initialised, so at init this equals a plain conv with the same
    weight.  The deformable op always runs in fp32: torchvision has no bf16 kernel for it, and
    under mixed precision upstream also keeps it in fp32.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3,
                 padding: int = 1, groups: int = 1, deform_groups: int = 1, bias: bool = False) -> None:
        super().__init__(in_channels, out_channels, kernel_size, padding=padding, groups=groups,
                         bias=bias)
        self.offset = nn.Conv2d(in_channels, 2 * deform_groups * kernel_size * kernel_size,
                                kernel_size, padding=padding)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        offset = self.offset(x)                                   # (B, 2*k*k*dg, H, W)
        return super().forward(x.float(), offset.float())         # (B, Cout, H, W), fp32


def run_checkpointed(module: nn.Module, *inputs: torch.Tensor, enabled: bool = True,
                     **kwargs) -> torch.Tensor:
    """``module(*inputs, **kwargs)``, recomputed in the backward pass instead of keeping its activations.

    Non-reentrant ``torch.utils.checkpoint`` (works under DDP and autocast, and with inputs that
    do not require grad).  Off outside autograd (eval / no_grad, the meta device): a plain call.
    The recomputation would update every training-mode BatchNorm's running statistics a second
    time with the same batch (an effective momentum of ~2x); :class:`_FirstCallUpdatesStats`
    restores them after the recompute, so with checkpointing on the running statistics, like
    the outputs and gradients, equal those of the plain call.
    """
    if not (enabled and module.training):
        return module(*inputs, **kwargs)
    return checkpoint_call(_FirstCallUpdatesStats(module, kwargs), *inputs, enabled=enabled)


def checkpoint_call(fn, *inputs: torch.Tensor, enabled: bool = True) -> torch.Tensor:
    """``fn(*inputs)`` recomputed in the backward pass (non-reentrant checkpoint) when
    ``enabled`` and autograd is recording, not on the meta device; a plain call otherwise.  For
    a function without BatchNorm (nothing to restore); modules go through :func:`run_checkpointed`."""
    if not (enabled and torch.is_grad_enabled() and inputs[0].device.type != "meta"):
        return fn(*inputs)
    from torch.utils.checkpoint import checkpoint

    return checkpoint(fn, *inputs, use_reentrant=False)


class _FirstCallUpdatesStats:
    """Calls ``module``; from the second call on (the backward's recompute) every BatchNorm's
    running buffers are put back as they were, so the batch updates them only once."""

    def __init__(self, module: nn.Module, kwargs: dict | None = None) -> None:
        self.module, self.kwargs, self.calls = module, kwargs or {}, 0

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        if self.calls == 1:
            return self.module(*inputs, **self.kwargs)
        norms = [m for m in self.module.modules()
                 if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training
                 and m.track_running_stats]
        saved = [[b.clone() for b in (m.running_mean, m.running_var, m.num_batches_tracked)
                  if b is not None] for m in norms]
        try:
            return self.module(*inputs, **self.kwargs)
        finally:   # also when the recompute stops early (non-reentrant checkpoint does)
            with torch.no_grad():
                for m, buffers in zip(norms, saved):
                    live = [b for b in (m.running_mean, m.running_var, m.num_batches_tracked)
                            if b is not None]
                    for b, s in zip(live, buffers):
                        b.copy_(s)
