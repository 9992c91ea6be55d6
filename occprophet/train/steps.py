"""The training loop's state and steps, independent of Ray.

:class:`TrainRunner` owns everything a checkpoint must hold (model, optimizer, scheduler, grad
scaler, step, epoch, best score, every rank's RNG state) and the two operations of the loop:
``train_step`` and ``validate``.  ``occprophet.train.worker`` drives it inside Ray Train workers;
tests drive it directly.
"""

from __future__ import annotations

import json
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..collectives import all_gather_object, broadcast_, rank_and_world_size
from ..config import Config
from ..data import build_dataset, collate
from ..data.batch import to_device
from ..data.sampler import ShardedEpochSampler
from ..metric_keys import SCORE_METRIC, VAL, VAL_LOSS, VAL_LOSS_OCCUPANCY  # noqa: F401 - SCORE_METRIC: its old home
from ..scoring import MODEL, score
from ..storage import local_copy
from .checkpoint import (  # noqa: F401 - CHECKPOINT_FORMAT, read_checkpoint: their old home
    CHECKPOINT_FORMAT, META_FILE, STATE_FILE, WEIGHTS_FILE, architecture_fingerprint, digest,
    read_checkpoint,
)
from .errors import CheckpointError
from .model_setup import build_training_model
from .voxel_init import init_voxel_net
from .optim import build_optimizer, build_scheduler, class_weight_at

@dataclass
class LoopState:
    step: int = 0
    epoch: int = 0
    best_score: float = -math.inf
    best_step: int = -1
    history: list[dict[str, float]] = field(default_factory=list)  # validation results


def rng_state(device: torch.device) -> dict[str, Any]:
    """Every random generator a training process draws from: torch's CPU generator, the
    accelerator's generator of ``device`` (dropout on a GPU draws from it, not from the CPU's),
    NumPy's and Python's."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
             "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    """Put back what :func:`rng_state` saved.  A checkpoint of a CPU run resumed on a GPU has
    no CUDA state: that generator keeps its seed (the run continues, its dropout stream is new)."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def schedule_steps(t, samples_per_rank: int) -> tuple[int, int, int]:
    """(steps per epoch, total steps, steps between validations) of a run."""
    steps_per_epoch = samples_per_rank // t.batch_size
    return steps_per_epoch, t.max_steps or t.epochs * steps_per_epoch, t.val_every or steps_per_epoch


class TrainRunner:
    """One worker's share of a training run.

    ``wrap`` turns the bare model into its distributed form (DDP through Ray's
    ``prepare_model``); the bare model stays reachable as ``self.model`` for validation,
    parameter groups and checkpoints.
    """

    def __init__(self, cfg: Config, device: torch.device | str = "cpu", wrap=None) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.rank, self.world_size = rank_and_world_size()
        t = cfg.train
        # identical initial weights on every rank, different dropout/augmentation streams
        torch.manual_seed(t.seed)
        self.model, self.criterion = build_training_model(cfg)
        #: what ``model.voxel_init`` loaded (two-stage training), None without it
        self.voxel_init = init_voxel_net(self.model, cfg)
        if self.world_size > 1 and self.device.type == "cuda":
            # SyncBN as upstream; torch supports it on GPUs only, so CPU (gloo) DDP keeps
            # per-worker BatchNorm statistics
            self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
        self.model.to(self.device)
        self.net = wrap(self.model) if wrap else self.model
        torch.manual_seed(t.seed + 1000 * self.rank)
        np.random.seed((t.seed + 1000 * self.rank) % 2**32)
        random.seed(t.seed + 1000 * self.rank)

        self.train_set = build_dataset(cfg, "train")
        self.val_set = build_dataset(cfg, "val")
        self.sampler = ShardedEpochSampler(len(self.train_set), self.rank, self.world_size,
                                           seed=t.seed, shuffle=True, drop_last=True)
        if self.sampler.per_rank < t.batch_size:
            raise ValueError(f"train split has {len(self.train_set)} sequences: fewer than "
                             f"{t.batch_size} per worker for {self.world_size} workers")
        self.steps_per_epoch, self.total_steps, self.val_every = schedule_steps(
            t, self.sampler.per_rank)

        self.optimizer = build_optimizer(self.model, t)
        self.scheduler = build_scheduler(self.optimizer, self.steps_per_epoch, self.total_steps, t)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=t.precision == "fp16")
        self.state = LoopState()
        self._epoch_iter = None

    # --------------------------------------------------------------------------- data

    def _loader(self, dataset, sampler, batch_size: int) -> torch.utils.data.DataLoader:
        workers = self.cfg.data.num_workers
        # its own generator: a new iterator must not draw from the global RNG (dropout), or a
        # run restored mid-epoch would diverge from the uninterrupted one
        generator = torch.Generator().manual_seed(self.cfg.train.seed + 7919 * self.state.epoch)
        return torch.utils.data.DataLoader(
            dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
            collate_fn=collate, drop_last=True, persistent_workers=False, generator=generator,
            pin_memory=self.device.type == "cuda",
            prefetch_factor=self.cfg.data.prefetch_factor if workers else None)

    def next_batch(self) -> dict:
        """The next training batch; epochs roll over, and a restored run continues mid-epoch."""
        while True:
            if self._epoch_iter is None:
                done_in_epoch = self.state.step - self.state.epoch * self.steps_per_epoch
                self.sampler.set_position(self.state.epoch, done_in_epoch * self.cfg.train.batch_size)
                if hasattr(self.train_set, "set_epoch"):  # epoch-seeded augmentation (Cam4DOcc)
                    self.train_set.set_epoch(self.state.epoch)
                self._epoch_iter = iter(self._loader(self.train_set, self.sampler,
                                                     self.cfg.train.batch_size))
            try:
                return next(self._epoch_iter)
            except StopIteration:
                self.state.epoch += 1
                self._epoch_iter = None

    # --------------------------------------------------------------------------- steps

    def train_step(self, batch: dict) -> dict[str, float]:
        t = self.cfg.train
        self.net.train()
        batch = to_device(batch, self.device)
        self.optimizer.zero_grad(set_to_none=True)
        class_weight = class_weight_at(self.state.step, self.total_steps, self.cfg.loss)
        losses = self.criterion(self.net(batch), batch, class_weight)
        self.scaler.scale(losses["loss"]).backward()
        self.scaler.unscale_(self.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.state.step += 1
        if self.state.step % self.steps_per_epoch == 0:
            self.state.epoch = self.state.step // self.steps_per_epoch
            self._epoch_iter = None
        # one device-to-host read a step for everything logged (each float() would wait alone)
        read = torch.stack([v.detach().float() for v in losses.values()] + [grad_norm.float()])
        *values, norm = read.tolist()
        stats = dict(zip(losses, values))
        stats["grad_norm"] = norm
        stats["lr"] = self.optimizer.param_groups[-1]["lr"]
        if class_weight is not None:
            stats["class_weight"] = class_weight
        if not math.isfinite(stats["loss"]):
            raise FloatingPointError(f"loss is {stats['loss']} at step {self.state.step}")
        return stats

    @torch.no_grad()
    def validate(self, keep_example: bool = False) -> tuple[dict[str, float], dict | None]:
        """Streaming metric over this rank's shard of the val split, merged over all ranks."""
        if self.world_size > 1:
            # score the weights the checkpoint holds: rank 0's BatchNorm statistics on every
            # rank (without SyncBN each rank's running stats drift apart between forwards)
            for buffer in self.model.buffers():
                broadcast_(buffer, src=0)
        limit = min(len(self.val_set), self.cfg.train.val_limit or len(self.val_set))
        sampler = ShardedEpochSampler(limit, self.rank, self.world_size, shuffle=False)
        class_weight = class_weight_at(self.state.step, self.total_steps, self.cfg.loss)
        # the bare model: no DDP hooks needed without backward
        scores = score(self.cfg, zip(sampler, self._loader(self.val_set, sampler, 1)), [MODEL],
                       model=self.model, device=self.device, keep_example=keep_example,
                       criterion=lambda out, batch: self.criterion(out, batch, class_weight))
        scores.reduce_()
        values = {VAL + k: v for k, v in scores.metrics[MODEL].compute().items()}
        losses = scores.mean_losses()
        values[VAL_LOSS], values[VAL_LOSS_OCCUPANCY] = losses["loss"], losses["loss_occupancy"]
        return values, scores.example

    # --------------------------------------------------------------------------- checkpoints

    def state_dict(self) -> dict[str, Any]:
        rng = all_gather_object(rng_state(self.device))
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "loop": self.state.__dict__,
            "rng": rng,
        }

    def save(self, directory: str | Path, extra_meta: dict[str, Any] | None = None) -> Path:
        """Write ``state.pt`` + ``meta.json``; every rank must call it (RNG states are gathered)."""
        state = self.state_dict()
        directory = Path(directory)
        if self.rank == 0:
            directory.mkdir(parents=True, exist_ok=True)
            torch.save(state, directory / STATE_FILE)
            self._write_meta(directory, extra_meta)
        return directory

    def save_weights(self, directory: str | Path, extra_meta: dict[str, Any] | None = None) -> Path:
        """Model weights + ``meta.json`` only (rank 0): what evaluation and MLflow artifacts need."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        torch.save(self.model.state_dict(), directory / WEIGHTS_FILE)
        self._write_meta(directory, extra_meta)
        return directory

    def _write_meta(self, directory: Path, extra_meta: dict[str, Any] | None) -> None:
        fingerprint = architecture_fingerprint(self.cfg)
        meta = {"format": CHECKPOINT_FORMAT, "step": self.state.step, "epoch": self.state.epoch,
                "preset": self.cfg.preset, "world_size": self.world_size,
                "architecture_digest": digest(fingerprint), "architecture": fingerprint,
                "config": self.cfg.model_dump(mode="json"), **(extra_meta or {})}
        (directory / META_FILE).write_text(json.dumps(meta, indent=1))

    def restore(self, directory: str | Path) -> dict[str, Any]:
        """Load a checkpoint written by :meth:`save`; refuse incompatible or unreadable ones."""
        meta, state = read_checkpoint(directory, self.cfg)
        if "optimizer" not in state:
            raise CheckpointError(f"checkpoint {directory} holds weights only; training can only "
                                  f"resume from a full checkpoint ({STATE_FILE})")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.state = LoopState(**state["loop"])
        rng = state["rng"]
        if len(rng) == self.world_size:
            set_rng_state(rng[self.rank], self.device)
        # else: the worker count changed; weights and schedule continue, dropout streams restart
        self._epoch_iter = None
        return meta


def load_model(directory: str | Path, device: str | torch.device = "cpu"):
    """(model in eval mode, its Config, meta) from a full or weights-only checkpoint: a local
    directory or a storage URI (``s3://bucket/run/checkpoint_step=N``, downloaded first)."""
    with local_copy(directory) as local:
        try:
            meta, state = read_checkpoint(local)
        except CheckpointError as err:
            if local == Path(directory):
                raise
            # a download: name what the user gave, not the temporary directory
            raise CheckpointError(str(err).replace(str(local), str(directory))) from None
    cfg = Config.model_validate(meta["config"])
    # at the training precision: scored as the in-training validation scored it
    model, _ = build_training_model(cfg)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {directory}: weights do not fit the model: {err}") from err
    return model.to(device).eval(), cfg, meta


class Stopwatch:
    """Wall time split into data wait and compute, for throughput metrics."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.data = self.total = 0.0
        self.steps = 0

    def add(self, data_s: float, step_s: float) -> None:
        self.data += data_s
        self.total += step_s
        self.steps += 1

    def rates(self, batch_size: int, world_size: int) -> dict[str, float]:
        if not self.steps:
            return {}
        return {"perf/step_time_s": self.total / self.steps,
                "perf/samples_per_s": batch_size * world_size * self.steps / max(self.total, 1e-9),
                "perf/data_wait_fraction": self.data / max(self.total, 1e-9)}
