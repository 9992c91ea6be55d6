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

from .fast import applies as fast_path_applies
from .fast.layouts import conv_norm_act

_CONV = {1: nn.Conv1d, 2: nn.Conv2d, 3: nn.Conv3d}
_NORM = {1: nn.BatchNorm1d, 2: nn.BatchNorm2d, 3: nn.BatchNorm3d}


class ConvNormAct(nn.Sequential):
    """Conv(bias=False) -> BatchNorm -> ReLU for 1-, 2- or 3-D inputs.

    ``fast_path`` (``model.fast_path``): where the speed rewrites apply, the same function runs
    in the memory layout that is faster there (:func:`.fast.layouts.conv_norm_act`)."""

    fast_path: str = "auto"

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
        if fast_path_applies(self.fast_path, x):
            return conv_norm_act(self, x)
        return super().forward(x)                          # conv -> norm -> act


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


def recomputed(module: nn.Module, *inputs: torch.Tensor, enabled: bool = True,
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
    return recomputed_call(_FirstCallUpdatesStats(module, kwargs), *inputs, enabled=enabled)


def recomputed_call(fn, *inputs: torch.Tensor, enabled: bool = True) -> torch.Tensor:
    """``fn(*inputs)`` recomputed in the backward pass (non-reentrant checkpoint) when
    ``enabled`` and autograd is recording, not on the meta device; a plain call otherwise.  For
    a function without BatchNorm (nothing to restore); modules go through :func:`recomputed`."""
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
