"""Non-learned reference forecasts (Cam4DOcc section 5): sanity anchors for the metric and data.

Every baseline maps a batch (the contract of :mod:`occprophet.data.batch`) to predicted labels
``(B, T', X, Y, Z)`` uint8 on the label grid, one slot per network output slot (t-1, t,
t+1..t+F; T' = ``cfg.model.output_frames``), ready for
:meth:`occprophet.metrics.OccupancyMetric.update_labels`.

================  ===============================================================================
all-free          everything free: GMO IoU 0 (checks the plumbing: a metric that reports >0 is wrong)
oracle-static-    the ground-truth present frame (sequence index past_frames-1) copied into every
world             slot: the upper bound of the static-world assumption.  No warp: labels are
                  already in the present frame.  Ignore voxels (255) of that frame become free.
static-world      a given present-frame prediction copied forward (the benchmark's "identity
                  hypothesis"): pass ``present_prediction=(B, X, Y, Z)`` or put it in
                  ``batch["present_prediction"]``.
================  ===============================================================================

New baselines register with :func:`register_baseline` (signature ``fn(batch, cfg, **kwargs)``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from .config import Config
from .data.batch import IGNORE_LABEL

BaselineFn = Callable[..., torch.Tensor]
BASELINES: dict[str, BaselineFn] = {}


def register_baseline(name: str) -> Callable[[BaselineFn], BaselineFn]:
    """Decorator: ``@register_baseline("constant-velocity")`` on ``fn(batch, cfg, **kwargs)``."""
    def deco(fn: BaselineFn) -> BaselineFn:
        if name in BASELINES and BASELINES[name] is not fn:
            raise ValueError(f"baseline {name!r} is already registered")
        BASELINES[name] = fn
        return fn
    return deco


def _occupancy(batch: dict) -> torch.Tensor:
    if "occupancy" not in batch:
        raise KeyError("batch has no 'occupancy' (B, S, X, Y, Z) labels")
    occ = batch["occupancy"]
    if occ.dim() != 5:
        raise ValueError(f"batch['occupancy'] must be (B, S, X, Y, Z), got {tuple(occ.shape)}")
    return occ


def static_world(present_prediction: torch.Tensor, cfg: Config) -> torch.Tensor:
    """(B, X, Y, Z) present-frame labels -> the same labels in all T' slots (B, T', X, Y, Z) uint8."""
    if present_prediction.dim() != 4:
        raise ValueError(f"present_prediction must be (B, X, Y, Z), got {tuple(present_prediction.shape)}")
    if present_prediction.is_floating_point():
        raise TypeError("present_prediction must be integer labels (argmax the logits first)")
    t_out = cfg.model.output_frames
    labels = present_prediction.to(torch.uint8)
    return labels.unsqueeze(1).expand(-1, t_out, -1, -1, -1).contiguous()


@register_baseline("all-free")
def all_free(batch: dict, cfg: Config, **_: Any) -> torch.Tensor:
    """Everything free: zeros (B, T', X, Y, Z) uint8."""
    occ = _occupancy(batch)
    b, _, x, y, z = occ.shape
    return torch.zeros(b, cfg.model.output_frames, x, y, z, dtype=torch.uint8, device=occ.device)


@register_baseline("oracle-static-world")
def oracle_static_world(batch: dict, cfg: Config, ignore_index: int = IGNORE_LABEL, **_: Any) -> torch.Tensor:
    """The ground-truth present frame (index past_frames-1) in every slot; its ignore voxels -> free."""
    occ = _occupancy(batch)
    present_index = cfg.model.past_frames - 1
    if occ.shape[1] <= present_index:
        raise ValueError(f"sequence has {occ.shape[1]} frames; the present is index {present_index}")
    present = occ[:, present_index].clone()
    present[present == ignore_index] = 0
    return static_world(present, cfg)


@register_baseline("static-world")
def _static_world_from_batch(batch: dict, cfg: Config, present_prediction: torch.Tensor | None = None,
                             **_: Any) -> torch.Tensor:
    """Registry form of :func:`static_world`: the present prediction from kwargs or the batch."""
    if present_prediction is None:
        present_prediction = batch.get("present_prediction")
    if present_prediction is None:
        raise ValueError("baseline 'static-world' needs a present-frame prediction (B, X, Y, Z): pass "
                         "present_prediction=... or set batch['present_prediction']")
    return static_world(present_prediction, cfg)


@register_baseline("constant-velocity")
def constant_velocity(batch: dict, cfg: Config, tracks=None, **_: Any) -> torch.Tensor:
    """Ground-truth agent boxes extrapolated at their last velocity (synthetic world only)."""
    if tracks is None:
        raise ValueError("the constant-velocity baseline needs ground-truth box tracks, which only "
                         "the synthetic world provides (data.dataset=synthetic)")
    from .data.synthetic import constant_velocity_occupancy

    present = batch["occupancy"][0, cfg.model.past_frames - 1].numpy()
    labels = constant_velocity_occupancy(tracks, cfg, present_occupancy=present)
    return torch.from_numpy(np.ascontiguousarray(labels))[None]


def run_baseline(name: str, batch: dict, cfg: Config, **kwargs: Any) -> torch.Tensor:
    """Predicted labels (B, T', X, Y, Z) uint8 of the named baseline."""
    if name not in BASELINES:
        raise KeyError(f"unknown baseline {name!r}; available: {', '.join(sorted(BASELINES))}")
    return BASELINES[name](batch, cfg, **kwargs)


