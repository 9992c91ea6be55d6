"""A few optimisation steps in this process: the quickstart's proof that the model learns.

The distributed, checkpointed, tracked trainer lives in ``occprophet.train`` on Ray; this is
the dependency-free path used by ``occprophet demo`` and the tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import torch

from ..config import Config
from ..data.batch import random_batch
from ..model import build_model
from .optim import build_optimizer, build_scheduler


def synthetic_batches(cfg: Config, split: str = "train") -> Iterator[dict]:
    """Batches of the embedded synthetic world, or contract-shaped noise if it is unavailable."""
    try:
        from ..data.synthetic import SyntheticDataset, collate
    except ImportError:  # pragma: no cover - the synthetic world ships with the package
        seed = 0
        while True:
            yield random_batch(cfg, cfg.train.batch_size, seed=seed)
            seed += 1
    dataset = SyntheticDataset(cfg, split=split)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.train.batch_size, shuffle=False,
                                         num_workers=0, collate_fn=collate)
    while True:
        yield from loader


def train_step(model, optimizer, scheduler, batch: dict, grad_clip: float) -> dict[str, float]:
    optimizer.zero_grad(set_to_none=True)
    losses = model.loss(model(batch), batch)
    losses["loss"].backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    scheduler.step()
    out = {k: float(v.detach()) for k, v in losses.items()}
    out["grad_norm"] = float(grad_norm)
    return out


def smoke_train(cfg: Config, steps: int = 10,
                progress: Callable[[str], None] | None = None) -> dict:
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg)
    model.train()
    optimizer = build_optimizer(model, cfg.train)
    scheduler = build_scheduler(optimizer, iters_per_epoch=max(steps, 1), t=cfg.train)
    batches = synthetic_batches(cfg)
    history, start = [], time.perf_counter()
    for step in range(1, steps + 1):
        t0 = time.perf_counter()
        batch = next(batches)
        data_s = time.perf_counter() - t0
        stats = train_step(model, optimizer, scheduler, batch, cfg.train.grad_clip)
        stats.update(step=step, step_s=time.perf_counter() - t0, data_s=data_s)
        history.append(stats)
        if progress:
            eta = (time.perf_counter() - start) / step * (steps - step)
            progress(f"step {step}/{steps}  loss {stats['loss']:.4f}  "
                     f"(occ {stats['loss_occupancy']:.4f}, flow {stats['loss_flow']:.4f})  "
                     f"{stats['step_s']:.2f} s/step  ETA {eta:.0f} s")
    wall = time.perf_counter() - start
    return {
        "preset": cfg.preset, "steps": steps, "wall_s": round(wall, 2),
        "mean_step_s": round(wall / max(steps, 1), 3),
        "data_wait_fraction": round(sum(h["data_s"] for h in history) / max(wall, 1e-9), 3),
        "first_loss": round(history[0]["loss"], 4) if history else None,
        "last_loss": round(history[-1]["loss"], 4) if history else None,
        "params_m": round(sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6, 3),
        "threads": torch.get_num_threads(),
    }
