"""The official optimisation recipe, in plain PyTorch.

AdamW (lr 3e-4, wd 0.01 on every parameter), the ResNet trunk at lr x0.1, grad-clip 35, and
mmcv's schedule: cosine annealing stepped **per epoch** down to ``min_lr_ratio * lr``, with a
per-iteration linear warm-up from ``warmup_ratio * lr`` over the first ``warmup_iters``.
"""

from __future__ import annotations

import math

import torch

from ..config import TrainConfig


def build_optimizer(model: torch.nn.Module, t: TrainConfig) -> torch.optim.AdamW:
    return torch.optim.AdamW(model.parameter_groups(t.lr, t.backbone_lr_mult, t.weight_decay),
                             lr=t.lr, weight_decay=t.weight_decay)


def lr_factor(iteration: int, iters_per_epoch: int, t: TrainConfig) -> float:
    """Multiplier of each group's base lr at a (0-based) iteration."""
    epoch = min(iteration // max(iters_per_epoch, 1), t.epochs)
    cosine = t.min_lr_ratio + 0.5 * (1 - t.min_lr_ratio) * (1 + math.cos(math.pi * epoch / t.epochs))
    if iteration < t.warmup_iters:
        warm = 1 - (1 - iteration / t.warmup_iters) * (1 - t.warmup_ratio)
        return cosine * warm
    return cosine


def build_scheduler(optimizer: torch.optim.Optimizer, iters_per_epoch: int,
                    t: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda it: lr_factor(it, iters_per_epoch, t))
