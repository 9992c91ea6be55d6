"""The training loop, independent of Ray.

:class:`TrainRunner` owns everything a checkpoint must hold (model, optimizer, scheduler, grad
scaler, step, epoch, best score, every rank's RNG state) and the loop itself (:meth:`run`): the
steps, the logging and validation cadence and the best-score bookkeeping.  What happens at a
log line or a validation (printing, MLflow, ``ray.train.report`` with a checkpoint) is the
caller's :class:`LoopEvents`: ``occprophet.train.worker`` inside Ray Train workers, tests without.
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from ..collectives import all_gather_object, broadcast_, rank_and_world_size
from ..config import Config
from ..data import build_dataset, collate
from ..data.batch import to_device
from ..data.sampler import ShardedEpochSampler
from ..metric_keys import SCORE_METRIC, VAL, VAL_LOSS, VAL_LOSS_OCCUPANCY
from ..scoring import MODEL, score
from ..storage import local_copy
from .checkpoint import (  # noqa: F401 - read_checkpoint: its old home
    CHECKPOINT_FORMAT, STATE_FILE, WEIGHTS_FILE, read_checkpoint, write_meta,
)
from .errors import CheckpointError
from .model_setup import build_training_model
from .preflight import check_batches_per_worker
from .voxel_init import init_voxel_net
from .optim import build_optimizer, build_scheduler, class_weight_at

@dataclass
class LoopState:
    step: int = 0
    epoch: int = 0
    best_score: float = -math.inf
    best_step: int = -1
    history: list[dict[str, float]] = field(default_factory=list)  # validation results


@dataclass
class Validation:
    """One validation of :meth:`TrainRunner.run`: the step's training stats, the validation
    values (``val/*``), the first sequence's forecast when asked, and whether ``score`` (the
    ~IoU_f GMO) is the run's best so far."""

    step: int
    stats: dict[str, float]
    values: dict[str, Any]
    example: dict | None
    score: float
    improved: bool


class LoopEvents(Protocol):
    """What the caller of :meth:`TrainRunner.run` does at its log lines and validations."""

    def logged(self, step: int, stats: dict[str, float], rates: dict[str, float],
               eta_s: float, validating: bool) -> None:
        """Every ``train.log_every`` steps and at the last; ``validating``: a validation of
        this step follows."""

    def validated(self, validation: Validation) -> None:
        """Every ``val_every`` steps and at the last, after the best score was updated (the
        caller checkpoints here)."""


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


def seed_every_generator(seed: int) -> None:
    """torch's (every device's), NumPy's and Python's generators from one seed."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def make_loader(cfg: Config, dataset, sampler, batch_size: int, epoch: int,
                device: torch.device) -> torch.utils.data.DataLoader:
    """A DataLoader of ``dataset`` in ``sampler``'s order, with its own generator: a new
    iterator must not draw from the global RNG (dropout), or a run restored mid-epoch would
    diverge from the uninterrupted one."""
    workers = cfg.data.num_workers
    generator = torch.Generator().manual_seed(cfg.train.seed + 7919 * epoch)
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
        collate_fn=collate, drop_last=True, persistent_workers=False, generator=generator,
        pin_memory=device.type == "cuda",
        prefetch_factor=cfg.data.prefetch_factor if workers else None)


def schedule_steps(t, samples_per_rank: int) -> tuple[int, int, int]:
    """(steps per epoch, total steps, steps between validations) of a run."""
    steps_per_epoch = samples_per_rank // t.batch_size
    return steps_per_epoch, t.max_steps or t.epochs * steps_per_epoch, t.val_every or steps_per_epoch


class TrainRunner:
    """One worker's share of a training run.  ``wrap`` makes the bare model (``self.model``:
    validation, parameter groups, checkpoints) distributed (DDP, Ray's ``prepare_model``)."""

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
            # SyncBN as upstream (GPUs only: CPU DDP keeps per-worker BatchNorm statistics)
            self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
        self.model.to(self.device)
        self.net = wrap(self.model) if wrap else self.model
        seed_every_generator(t.seed + 1000 * self.rank)

        self.train_set = build_dataset(cfg, "train")
        self.val_set = build_dataset(cfg, "val")
        self.sampler = ShardedEpochSampler(len(self.train_set), self.rank, self.world_size,
                                           seed=t.seed, shuffle=True, drop_last=True)
        check_batches_per_worker(len(self.train_set), self.world_size, t.batch_size)
        self.steps_per_epoch, self.total_steps, self.val_every = schedule_steps(
            t, self.sampler.per_rank)

        self.optimizer = build_optimizer(self.model, t)
        self.scheduler = build_scheduler(self.optimizer, self.steps_per_epoch, self.total_steps, t)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=t.precision == "fp16")
        self.state = LoopState()
        self._epoch_iter = None

    # --------------------------------------------------------------------------- data

    def next_batch(self) -> dict:
        """The next training batch; epochs roll over, and a restored run continues mid-epoch."""
        while True:
            if self._epoch_iter is None:
                done_in_epoch = self.state.step - self.state.epoch * self.steps_per_epoch
                self.sampler.set_position(self.state.epoch, done_in_epoch * self.cfg.train.batch_size)
                if hasattr(self.train_set, "set_epoch"):  # epoch-seeded augmentation (Cam4DOcc)
                    self.train_set.set_epoch(self.state.epoch)
                self._epoch_iter = iter(make_loader(self.cfg, self.train_set, self.sampler,
                                                    self.cfg.train.batch_size, self.state.epoch,
                                                    self.device))
            try:
                return next(self._epoch_iter)
            except StopIteration:
                self.state.epoch += 1
                self._epoch_iter = None

    # --------------------------------------------------------------------------- the loop

    def validates_at(self, step: int) -> bool:
        return step % self.val_every == 0 or step == self.total_steps

    def logs_at(self, step: int) -> bool:
        return step % self.cfg.train.log_every == 0 or step == self.total_steps

    def run(self, events: LoopEvents, keep_example: bool = False) -> None:
        """Train from the current step to ``total_steps``, telling ``events`` at each log line
        and validation; ``keep_example``: validations keep a forecast to draw."""
        t = self.cfg.train
        watch, started, first_step = Stopwatch(), time.perf_counter(), self.state.step
        while self.state.step < self.total_steps:
            t0 = time.perf_counter()
            batch = self.next_batch()
            t1 = time.perf_counter()
            stats = self.train_step(batch)
            watch.add(t1 - t0, time.perf_counter() - t0)
            step = self.state.step
            if self.logs_at(step):
                done = step - first_step
                eta = (time.perf_counter() - started) / max(done, 1) * (self.total_steps - step)
                events.logged(step, stats, watch.rates(t.batch_size, self.world_size), eta,
                              self.validates_at(step))
                watch = Stopwatch()
            if self.validates_at(step):
                events.validated(self.validate_and_record(stats, keep_example))

    def validate_and_record(self, stats: dict[str, float], keep_example: bool = False) -> Validation:
        """:meth:`validate`, then the best score, its step and the history updated."""
        values, example = self.validate(keep_example=keep_example)
        step, score = self.state.step, values.get(SCORE_METRIC, float("nan"))
        improved = score == score and score > self.state.best_score
        if improved:
            self.state.best_score, self.state.best_step = score, step
        self.state.history.append({"step": step, **{k: v for k, v in values.items()
                                                     if isinstance(v, float) and v == v}})
        return Validation(step, stats, values, example, score, improved)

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
        loader = make_loader(self.cfg, self.val_set, sampler, 1, self.state.epoch, self.device)
        scores = score(self.cfg, zip(sampler, loader), [MODEL],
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
            write_meta(directory, self.cfg, self.state.step, self.state.epoch, self.world_size,
                   extra_meta)
        return directory

    def save_weights(self, directory: str | Path, extra_meta: dict[str, Any] | None = None) -> Path:
        """Model weights + ``meta.json`` only (rank 0): what evaluation and MLflow artifacts need."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        torch.save(self.model.state_dict(), directory / WEIGHTS_FILE)
        write_meta(directory, self.cfg, self.state.step, self.state.epoch,
                       self.world_size, extra_meta)
        return directory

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
