"""One unshared forecasting branch (occupancy or flow): Observer -> Forecaster -> Refiner.

The official model builds two of these with identical architecture and separate weights; they
share only the image side and F_motion.  Each component can be switched off for the paper's
component ablation ("w/o All" = observer off, linear forecaster, refiner off).  The spatial
representation (E4A by default, or the BEV / TPV styles of :mod:`.styles`; chosen in
:mod:`.variants`) is injected as a factory so the branch does not depend on any one of them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from .e4a import make_e4a_factory
from .forecaster import Forecaster
from .layers import ConvNormAct, fold_time, recomputed

#: representation_factory(in_channels, timesteps) -> module whose ``forward(x, last=None)`` maps
#: (B, T, Cin, ...) -> (B, T, C, ...), with ``last`` only its last ``last`` frames
RepresentationFactory = Callable[[int, int], nn.Module]


class ForecastBranch(nn.Module):
    """F_motion (B, T, Cin, X, Y, Z) -> V (B, T', C, X, Y, Z).

    observer on: O_obs = repr(Cin, T)(F_motion); off: a per-frame 1x1x1 conv+BN+ReLU (Cin -> C),
    the official ``in_proj`` fallback.  F_future = Forecaster(O_obs).  refiner on:
    V = repr(C, T+T')(cat_t[O_obs, F_future])[:, T:] (observed slots are discarded; with causal
    temporal attention they never see the forecast slots anyway); off: V = F_future.
    ``representation_factory=None`` means E4A with its paper defaults at width ``channels``.
    ``recompute_stages`` (any of "observer", "forecaster", "refiner") are recomputed in the
    backward pass instead of keeping their activations (``train.recompute``).
    """

    def __init__(self, in_channels: int, channels: int, in_frames: int, out_frames: int,
                 observer: bool = True, forecaster: str = "conditional", refiner: bool = True,
                 representation_factory: RepresentationFactory | None = None,
                 recompute_stages: frozenset[str] = frozenset(),
                 forecaster_kernel_size: int = 1) -> None:
        super().__init__()
        self.recompute_stages = frozenset(recompute_stages)
        factory = representation_factory or make_e4a_factory(channels)
        self.in_frames, self.out_frames = in_frames, out_frames
        self.observer = (factory(in_channels, in_frames) if observer
                         else ConvNormAct(in_channels, channels, kernel_size=1, dims=3))
        self.observer_enabled = observer
        self.forecaster = Forecaster(forecaster, channels, in_frames, out_frames,
                                     kernel_size=forecaster_kernel_size)
        self.refiner = factory(channels, in_frames + out_frames) if refiner else None

    def forward(self, motion: torch.Tensor) -> torch.Tensor:
        if self.observer_enabled:
            obs = self._stage("observer", self.observer, motion)         # (B, T, C, X, Y, Z)
        else:
            frames, b, t = fold_time(motion)                             # (BT, Cin, X, Y, Z)
            obs = self.observer(frames).view(b, t, -1, *frames.shape[2:])
        future = self._stage("forecaster", self.forecaster, obs)         # (B, T', C, X, Y, Z)
        if self.refiner is None:
            return future
        slots = torch.cat([obs, future], dim=1)                          # (B, T+T', C, ...)
        return self._stage("refiner", self.refiner, slots, last=self.out_frames)  # (B, T', C, ...)

    def _stage(self, name: str, module: nn.Module, x: torch.Tensor, **kwargs) -> torch.Tensor:
        return recomputed(module, x, enabled=name in self.recompute_stages, **kwargs)
