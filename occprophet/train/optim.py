"""The official optimisation recipe, in plain PyTorch.

AdamW (lr 3e-4, wd 0.01 on every parameter), the ResNet trunk at lr x0.1, grad-clip 35, and
mmcv's schedule: cosine annealing stepped **per epoch** down to ``min_lr_ratio * lr``, with a
per-iteration linear warm-up from ``warmup_ratio * lr`` over the first ``warmup_iters``.

The cosine spans the run's real length (``train.max_steps`` when set, else ``epochs``), so a
run cut short or stretched by ``max_steps`` still anneals from lr to ``min_lr_ratio * lr`` over
its own steps.  ``lr_schedule="cosine-step"`` anneals every iteration instead of every epoch: the
same curve without the staircase, which matters when a run has only a few epochs.
"""

from __future__ import annotations

import math

import torch

from ..config import LossConfig, TrainConfig


def build_optimizer(model: torch.nn.Module, t: TrainConfig) -> torch.optim.AdamW:
    # fused: one kernel over all ~1000 parameter tensors (CPU and CUDA); torch's default on CPU
    # is a per-tensor loop.  Measured on the cpu-smoke model, 1 thread: loop 824 ms, foreach
    # 457 ms, fused 132 ms per step (`occprophet profile --measure --part model` times the whole step)
    return torch.optim.AdamW(model.parameter_groups(t.lr, t.backbone_lr_mult, t.weight_decay),
                             lr=t.lr, weight_decay=t.weight_decay, fused=True)


def cosine_between(start: float, end: float, progress: float) -> float:
    """Half a cosine from ``start`` (progress 0) to ``end`` (progress 1)."""
    return end + 0.5 * (start - end) * (1 + math.cos(math.pi * progress))


def lr_factor(iteration: int, iters_per_epoch: int, total_iters: int, t: TrainConfig) -> float:
    """Multiplier of each group's base lr at a (0-based) iteration of a ``total_iters`` run."""
    iters_per_epoch, total_iters = max(iters_per_epoch, 1), max(total_iters, 1)
    if t.lr_schedule == "cosine-step":
        progress = min(iteration / total_iters, 1.0)
    else:  # official: constant within an epoch
        progress = min((iteration // iters_per_epoch) * iters_per_epoch / total_iters, 1.0)
    cosine = cosine_between(1.0, t.min_lr_ratio, progress)
    if iteration < t.warmup_iters:
        warm = 1 - (1 - iteration / t.warmup_iters) * (1 - t.warmup_ratio)
        return cosine * warm
    return cosine


def build_scheduler(optimizer: torch.optim.Optimizer, iters_per_epoch: int, total_iters: int,
                    t: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda it: lr_factor(it, iters_per_epoch, total_iters, t))


def class_weight_at(iteration: int, total_iters: int, loss: LossConfig) -> float | None:
    """The occupied-class weight at an iteration: a per-step cosine from ``class_weight`` to
    ``class_weight_final`` over the run; None (the configured constant) when not annealed."""
    if loss.class_weight_final is None:
        return None
    progress = min(iteration / max(total_iters, 1), 1.0)
    return cosine_between(loss.class_weight, loss.class_weight_final, progress)
