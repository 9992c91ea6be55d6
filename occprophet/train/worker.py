"""What every Ray Train worker runs: restore, train, validate, checkpoint, report, track.

``train_loop_per_worker`` is the function handed to ``TorchTrainer``.  Rank 0 owns the MLflow
run (one run per training run, re-opened after a fault-tolerant restart or a ``--resume``);
every rank takes part in DDP, validation merging and ``ray.train.report``.
"""

from __future__ import annotations

import logging
import sys
import tempfile
from typing import Any

import ray.train
import ray.train.torch
import torch

from ..config import Config
from ..profiling import peak_memory_mb
from ..tracking import RunTracker
from ..metric_keys import BEST_SCORE, BEST_STEP, GMO_KEYS, SCORE_METRIC, TRAIN, VAL, VAL_LOSS
from .model_setup import apply_device_settings
from .resources import format_resources
from .run_spec import RUN_ID_KEY, TRACKING_ERROR_KEY, RunSpec
from .steps import TrainRunner, Validation


def train_loop_per_worker(config: dict[str, Any]) -> None:
    loop = WorkerLoop(config)
    if not loop.spec.verbose:
        quiet_ray_train_reports()
    loop.run()


class _DropReportLines(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Reporting training result")


def quiet_ray_train_reports() -> None:
    """Keep Ray Train's ``Reporting training result N: TrainingReport(<all metrics>)`` INFO line
    (one per ``ray.train.report``, on every rank) off this worker's console.

    Ray logs it on a logger named after its source file, outside ``ray.train``, so
    ``LoggingConfig(log_level)`` does not reach it; a filter on the console handlers does (the
    Ray Train log files keep it).
    """
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
            handler.addFilter(_DropReportLines())
    # and MLflow's system-metrics monitor says "started" / "stopping" / "terminated" on INFO
    logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)


class WorkerLoop:
    def __init__(self, config: dict[str, Any]) -> None:
        self.cfg = Config.model_validate(config["cfg"])
        self.spec = RunSpec.model_validate(config["run"])  # the driver filled name and storage
        torch.set_num_threads(max(int(self.spec.cpus_per_worker), 1))
        context = ray.train.get_context()
        self.rank, self.world_size = context.get_world_rank(), context.get_world_size()
        self.device = ray.train.torch.get_device()
        apply_device_settings(self.cfg.train)
        self.runner = TrainRunner(
            self.cfg, self.device,
            wrap=lambda m: ray.train.torch.prepare_model(
                m, move_to_device=False, parallel_strategy_kwargs={"find_unused_parameters": False}))
        self.tracker: RunTracker | None = None
        self.resumed_from: int | None = None

    # ------------------------------------------------------------------------------------

    def run(self) -> None:
        # the run's own latest checkpoint (a restart, a resume), else the one it starts from
        checkpoint = ray.train.get_checkpoint()
        if checkpoint is not None or self.spec.resume_from:
            from ..storage import local_copy
            source = (checkpoint.as_directory() if checkpoint is not None
                      else local_copy(self.spec.resume_from))
            with source as directory:
                self.runner.restore(directory)
            self.resumed_from = self.runner.state.step
        if self.rank == 0:
            self._start_tracking()
        try:
            self._train()
        except BaseException:
            if self.tracker is not None:
                self.tracker.end("FAILED")
            raise
        if self.tracker is not None:
            self.tracker.end("FINISHED")

    def _start_tracking(self) -> None:
        spec = self.spec
        if not spec.tracking_uri:
            return
        self.tracker = RunTracker(spec.tracking_uri, experiment=spec.experiment,
                                  system_metrics=spec.system_metrics)
        assigned = ray.get_runtime_context().get_assigned_resources()  # what Ray scheduled us on
        tags = {"occprophet.storage": spec.storage, "occprophet.workers": str(self.world_size),
                "occprophet.worker_resources": format_resources(dict(sorted(assigned.items()))),
                **spec.tags}
        self.tracker.start(spec.name, self.cfg, tags=tags, parent_run_id=spec.parent_run_id)
        self.tracker.log_config(self.cfg)
        if self.resumed_from is None and spec.log_profile:
            from ..profiling import cached_profile
            self.tracker.log_profile(cached_profile(self.cfg))
        if self.resumed_from is not None:
            self.tracker.set_tags({"occprophet.resumed_from_step": str(self.resumed_from)})

    def _say(self, msg: str) -> None:
        if self.rank == 0:
            print(f"[occprophet] {msg}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------------------------

    def _train(self) -> None:
        r = self.runner
        if self.resumed_from is not None:
            self._say(f"resumed from step {self.resumed_from}/{r.total_steps}")
        else:
            self._say(f"training {self.cfg.preset}: {r.total_steps} steps, {r.steps_per_epoch} "
                      f"steps/epoch, {self.world_size} worker(s) on {self.device}")
            for line in r.voxel_init.lines() if r.voxel_init else ():
                self._say(line)
        r.run(self, keep_example=self.rank == 0 and self.cfg.train.figures)
        self._say(f"finished: {r.state.step} steps, best ~IoU_f GMO {r.state.best_score:.2f} "
                  f"at step {r.state.best_step}")

    # LoopEvents: what this worker does at the runner's log lines and validations

    def logged(self, step: int, stats: dict[str, float], rates: dict[str, float], eta_s: float,
               validating: bool) -> None:
        metrics = {TRAIN + k: v for k, v in stats.items()}
        metrics.update(rates)
        metrics.update({"epoch": self.runner.state.epoch, "step": step,
                        "perf/peak_memory_mb": peak_memory_mb(self.device)})
        self._say(f"step {step}/{self.runner.total_steps}  loss {stats['loss']:.4f}  "
                  f"lr {stats['lr']:.2e}  {rates.get('perf/step_time_s', 0):.2f} s/step  "
                  f"data {100 * rates.get('perf/data_wait_fraction', 0):.0f}%  ETA {eta_s:.0f} s")
        if self.tracker is not None:
            self.tracker.log_metrics(metrics, step)
        if not validating:         # a validation's report carries this step's stats
            self._report(metrics)

    def validated(self, v: Validation) -> None:
        r, step = self.runner, v.step
        values = {**v.values, "step": step, "epoch": r.state.epoch}
        if r.state.best_step >= 0:
            values.update({BEST_SCORE: r.state.best_score, BEST_STEP: r.state.best_step})
        self._say(f"validation at step {step}: ~IoU_f GMO {v.score:.2f}  IoU_c "
                  f"{values.get(VAL + GMO_KEYS['iou_c'], float('nan')):.2f}  IoU_f "
                  f"{values.get(VAL + GMO_KEYS['iou_f'], float('nan')):.2f}  "
                  f"val loss {values[VAL_LOSS]:.4f}")
        if v.improved and self.tracker is not None:  # weights only: what evaluation needs
            with tempfile.TemporaryDirectory() as best:
                r.save_weights(best, extra_meta={"metrics": {SCORE_METRIC: v.score}})
                self.tracker.log_checkpoint(best, artifact_path="best_checkpoint")
        if self.tracker is not None:
            self.tracker.log_metrics(values, step)
            if v.example is not None:
                self._log_example(v.example, step)
        with tempfile.TemporaryDirectory() as tmp:
            r.save(tmp, extra_meta={"metrics": {k: x for k, x in values.items()
                                                if isinstance(x, (int, float))}})
            checkpoint = ray.train.Checkpoint.from_directory(tmp) if self.rank == 0 else None
            self._report({**{TRAIN + k: x for k, x in v.stats.items()}, **values},
                         checkpoint=checkpoint, checkpoint_dir_name=f"checkpoint_step={step:07d}")

    def _report(self, metrics: dict[str, Any], **kwargs: Any) -> None:
        """``ray.train.report``; rank 0 adds the id of its MLflow run and, once tracking has
        degraded, why (the driver's summary)."""
        if self.tracker is not None:
            metrics = {**metrics, RUN_ID_KEY: self.tracker.run_id}
            if not self.tracker.healthy:
                metrics[TRACKING_ERROR_KEY] = self.tracker.error
        ray.train.report(metrics, **kwargs)

    def _log_example(self, example: dict, step: int) -> None:
        from ..viz import forecast_figure

        slots = example["pred"].shape[0]
        names = ["t-1", "t"] + [f"t+{k}" for k in range(1, slots - 1)]
        fig = forecast_figure(example["pred"].numpy(), example["target"].numpy(), names,
                              title=f"{example['sequence_id']} at step {step}")
        self.tracker.log_figure(fig, f"forecasts/step_{step:07d}.png")
