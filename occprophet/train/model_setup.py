"""What training adds to a bare model: the criterion, mixed precision and activation recompute,
and the device settings a training process runs with.

The model is built from what the network is (``cfg.model``, ``cfg.grid``, ``cfg.cameras``);
``cfg.loss`` and ``cfg.train``'s ``precision`` / ``recompute`` / ``tf32`` /
``cudnn_benchmark`` reach it only here.
"""

from __future__ import annotations

import torch

from ..config import Config, TrainConfig
from ..model import OccupancyForecastModel, build_model
from ..model.losses import Criterion

#: ``train.precision`` -> autocast dtype of the image side (fp32: none)
AUTOCAST_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def apply_device_settings(t: TrainConfig) -> dict[str, str | bool]:
    """Set this process's CUDA math as ``train.tf32`` / ``train.cudnn_benchmark`` say (no effect
    on CPU kernels); returns what is now set, as torch reports it."""
    precision = "tf32" if t.tf32 else "ieee"
    matmul, conv = torch.backends.cuda.matmul, torch.backends.cudnn
    if hasattr(matmul, "fp32_precision"):              # torch >= 2.9: the one current API
        matmul.fp32_precision = precision
        conv.conv.fp32_precision = precision
        state = {"matmul": matmul.fp32_precision, "conv": conv.conv.fp32_precision}
    else:
        matmul.allow_tf32 = conv.allow_tf32 = t.tf32
        state = {"matmul": "tf32" if matmul.allow_tf32 else "ieee",
                 "conv": "tf32" if conv.allow_tf32 else "ieee"}
    conv.benchmark = t.cudnn_benchmark
    return {**state, "cudnn_benchmark": conv.benchmark}


def prepare_for_training(model: OccupancyForecastModel, cfg: Config) -> Criterion:
    """Set ``model`` up as ``cfg.train`` trains it and return ``cfg.loss``'s criterion.

    The image side runs under autocast at ``train.precision``, ``train.recompute``
    names the stages recomputed in the backward pass, and the model returns its depth
    distribution when the criterion supervises it.
    """
    criterion = Criterion.from_config(cfg.loss, cfg.model)
    model.image_autocast = AUTOCAST_DTYPES.get(cfg.train.precision)
    model.set_recompute(cfg.train.recompute_stages)
    model.return_depth = criterion.needs_depth
    return criterion


def build_training_model(cfg: Config) -> tuple[OccupancyForecastModel, Criterion]:
    """(model, criterion) of ``cfg``, the model prepared as :func:`prepare_for_training` says."""
    model = build_model(cfg.model, cfg.grid, cfg.cameras)
    return model, prepare_for_training(model, cfg)
