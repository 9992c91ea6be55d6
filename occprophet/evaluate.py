"""Score a trained model or a non-learned baseline on a dataset split with the benchmark metric.

The protocol is Cam4DOcc's (``occprophet.metrics``): logits upsampled to the label grid,
IoU_c on the present slot, IoU_f on the last slot, ~IoU_f pooled over all future slots, plus the
per-horizon IoUs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

from .baselines import BASELINES, run_baseline, static_world
from .config import Config
from .data import build_dataset, collate
from .metrics import OccupancyMetric


def evaluate(cfg: Config, split: str = "val", *, baseline: str | None = None, model=None,
             limit: int | None = None, device: str | torch.device = "cpu",
             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Metric JSON for ``baseline`` (a name in ``BASELINES``) or ``model`` over ``split``.

    ``static-world`` copies the model's present-frame prediction forward when a model is given,
    and the ground-truth present frame otherwise (the result says which).
    """
    if (baseline is None) == (model is None):
        raise ValueError("evaluate needs exactly one of a baseline or a model")
    if baseline is not None and baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; available: {', '.join(sorted(BASELINES))}")
    dataset = build_dataset(cfg, split)
    count = min(len(dataset), limit or len(dataset))
    metric = OccupancyMetric.from_config(cfg)
    wants_tracks = baseline == "constant-velocity"
    if wants_tracks and not hasattr(dataset, "tracks"):
        raise ValueError("the constant-velocity baseline needs the synthetic world's box tracks")
    start = time.perf_counter()
    with torch.no_grad():
        for index in range(count):
            batch = collate([dataset[index]])
            if model is not None:
                gpu_batch = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
                logits = model(gpu_batch)["occupancy"]
                if baseline == "static-world":
                    from .train.runner import predicted_labels
                    present = predicted_labels(logits[0, 1:2], batch["occupancy"].shape[-3:])
                    metric.update_labels(static_world(present, cfg), batch["occupancy"])
                else:
                    metric.update_logits(logits, gpu_batch["occupancy"])
            else:
                extra = {"tracks": dataset.tracks(index)} if wants_tracks else {}
                # without a model, the static world starts from the ground-truth present frame
                name = "oracle-static-world" if baseline == "static-world" else baseline
                metric.update_labels(run_baseline(name, batch, cfg, **extra), batch["occupancy"])
            if progress and ((index + 1) % 10 == 0 or index + 1 == count):
                rate = (index + 1) / (time.perf_counter() - start)
                progress(f"{index + 1}/{count} sequences  {rate:.1f}/s  "
                         f"ETA {(count - index - 1) / rate:.0f} s")
    result = {
        "preset": cfg.preset, "dataset": cfg.data.dataset, "split": split, "task": cfg.data.task,
        "sequences": count, "source": baseline if model is None else "model",
        "metrics": metric.compute(),
    }
    if baseline is not None and model is not None:
        result["source"] = f"{baseline} (present from the model)"
    elif baseline == "static-world":
        result["source"] = "static-world (present from ground truth)"
    return result

