"""The model's speed rewrites, in one place behind one switch: ``model.fast_path``.

The modules of :mod:`occprophet.model` say what the network is (the paper's formulas, NCDHW,
top-down).  This package computes the same functions with less work or in faster layouts:

* :mod:`.e4a`: E4A without the convolutions of all-zero padding (``in_proj`` and the first
  down-sampling conv run only as far as their outputs read real voxels), its decoder on TAF's
  two factors instead of their broadcast volume (:mod:`.factored`: upsample + 3x3x3 conv + norm
  as 2-D and 1-D ops), the Refiner's top level written for the forecast slots only;
* :mod:`.layouts`: stride-1 3-D convs channels-last (the CPU kernels' backward is several times
  faster), and pads, crops and slices whose backward writes each gradient once.

Only float rounding differs; ``tests/test_speed_equivalence.py`` holds every output and
parameter gradient of the fast path to the plain one for every representation x forecaster.

``fast_path`` is ``auto`` (on where it was measured faster: the CPU; on CUDA the plain path until
a GPU measurement says otherwise, docs/gpu.md), ``on`` or ``off``.  Never on the ``meta``
device: there ``occprophet.profiling`` counts the architecture's nominal MACs, the figure the
paper reports, not the smaller executed ones.  Measurements: docs/performance.md.
"""

from __future__ import annotations

from typing import get_args

import torch

from ...config import FastPath

FAST_PATH_MODES: tuple[str, ...] = get_args(FastPath)
#: the device types on which ``auto`` takes the fast path: where it was measured faster
MEASURED_FASTER_ON = frozenset({"cpu"})


def applies(mode: str, x: torch.Tensor) -> bool:
    """Whether the fast path runs for an input ``x`` under ``mode``."""
    if x.device.type == "meta":
        return False
    return mode == "on" or (mode == "auto" and x.device.type in MEASURED_FASTER_ON)


def set_fast_path(model: torch.nn.Module, mode: str) -> torch.nn.Module:
    """Set ``mode`` on every module of ``model`` that has a fast path; returns ``model``."""
    if mode not in FAST_PATH_MODES:
        raise ValueError(f"fast_path must be one of {', '.join(FAST_PATH_MODES)}, got {mode!r}")
    for module in model.modules():
        if hasattr(type(module), "fast_path"):
            module.fast_path = mode
    return model


__all__ = ["FAST_PATH_MODES", "MEASURED_FASTER_ON", "FastPath", "applies", "set_fast_path"]
