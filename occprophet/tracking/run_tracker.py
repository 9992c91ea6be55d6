"""One MLflow run of a training job (rank 0), child runs of a sweep, and degraded mode.

Runs (:class:`RunTracker`):

* :meth:`RunTracker.start` re-opens the latest run of the name (tag ``occprophet.run_name``; and
  the same parent, when one is given) instead of creating a duplicate, so one MLflow run spans
  fault-tolerant restarts and ``--resume`` re-runs.  Re-opening checks the logged params against
  the new config first and refuses a changed config (:class:`ConfigMismatchError`) before it
  touches the old run.
* Sweep = parent run, trial = child run via ``parent_run_id`` (works across processes; MLflow's
  ``nested=True`` only nests within one process): the child gets the ``mlflow.parentRunId`` tag.
* System metrics: the monitor MLflow's ``start_run(log_system_metrics=True)`` uses, bound to this
  tracker's URI and run (no process-global active run, so a driver's own fluent run or several
  trackers in one process never collide).  It needs ``psutil`` (and ``pynvml`` for GPU metrics);
  without it the run goes on without system metrics.  ``MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL``
  overrides the interval argument (MLflow's rule).

Degraded mode: once a run is started, a tracking failure never kills training.  Every logging
call catches its exception, logs **one** warning, sets ``healthy = False`` (the reason is in
``error``) and every later logging call is skipped.  The only exception that passes is
:class:`ConfigMismatchError` (a changed config under the same run name is a user error, not a
tracking failure).  Against a server, MLflow retries a failing HTTP request (7 times with
exponential backoff by default) before the call fails; set ``MLFLOW_HTTP_REQUEST_MAX_RETRIES`` /
``MLFLOW_HTTP_REQUEST_TIMEOUT`` in the workers' ``runtime_env`` to degrade sooner.

Metrics: keys with ``/`` (``iou_f/gmo``) are fine; NaN and +-inf are dropped (:mod:`.params`).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import ConfigMismatchError, TrackingError, first_line
from .params import finite, flat_config, log_batches, param_str, params_to_log, profile_values
from .runs import DEFAULT_EXPERIMENT, ensure_experiment, open_run, quote, register_checkpoint
from .tags import RUN_NAME_TAG, default_tags
from .uri import resolve_tracking_uri

log = logging.getLogger("occprophet.tracking")  # one logger for the package (its old module name)

TERMINAL_STATUSES = ("FINISHED", "FAILED", "KILLED")


F = TypeVar("F", bound=Callable[..., Any])


def _guarded(method: F) -> F:
    """Degraded mode: the first failure warns and flips ``healthy``; later calls are skipped."""

    @functools.wraps(method)
    def wrapper(self: RunTracker, *args: Any, **kwargs: Any) -> Any:
        if self.run_id is None:
            raise TrackingError(f"RunTracker.{method.__name__}() before start()")
        if not self.healthy:
            return None
        try:
            return method(self, *args, **kwargs)
        except ConfigMismatchError:
            raise
        except Exception as err:  # noqa: BLE001 - tracking must never kill training
            self._degrade(f"{method.__name__}()", err)
            return None

    return wrapper  # type: ignore[return-value]


def start_system_metrics(run_id: str, interval_s: float, resumed: bool, uri: str) -> Any:
    """MLflow's system-metrics monitor on ``run_id`` at ``uri``, started; None without psutil."""
    try:
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor
        monitor = SystemMetricsMonitor(run_id, sampling_interval=interval_s, resume_logging=resumed,
                                       tracking_uri=uri)
        monitor.start()
        return monitor
    except Exception as err:  # noqa: BLE001 - e.g. psutil missing: run without system metrics
        log.warning("MLflow: system metrics disabled for run %s: %s (install psutil, and "
                    "pynvml for GPU metrics)", run_id, first_line(err))
        return None


class RunTracker:
    """One MLflow run of a training job (rank 0).  See the module docstring for the rules.

    Typical use::

        with RunTracker(uri) as tracker:
            tracker.start("cpu-smoke-e4a-seed2", cfg, parent_run_id=sweep_run_id)
            tracker.log_config(cfg)
            tracker.log_profile(profile(cfg))
            for step ...: tracker.log_metrics({"loss": 0.3, "lr": 1e-4}, step)
        # FINISHED on a clean exit, FAILED on an exception, KILLED on Ctrl-C

    Attributes: ``run_id``; ``resumed`` (the run was re-opened); ``healthy`` (False after a
    tracking failure: logging is then skipped); ``error`` (why, as text).
    """

    def __init__(self, uri: str | None = None, experiment: str = DEFAULT_EXPERIMENT, *,
                 system_metrics: bool = True, system_metrics_interval_s: float = 10.0,
                 workdir: str | Path = "."):
        from mlflow import MlflowClient

        self.uri = resolve_tracking_uri(uri, workdir)
        self.experiment = experiment
        self.system_metrics = system_metrics
        self.system_metrics_interval_s = system_metrics_interval_s
        self.client = MlflowClient(self.uri)
        self.run_id: str | None = None
        self.experiment_id: str | None = None
        self.resumed = False
        self.healthy = True
        self.error: str | None = None
        self._monitor: Any = None
        self._ended = False

    def __enter__(self) -> RunTracker:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.run_id is None or self._ended:
            return
        if exc_type is None:
            self.end("FINISHED")
        else:
            self.end("KILLED" if issubclass(exc_type, KeyboardInterrupt) else "FAILED")

    def start(self, run_name: str, cfg: Any | None = None, tags: Mapping[str, Any] | None = None,
              parent_run_id: str | None = None, resume: bool = True) -> str:
        """Open (``resume`` and a run of this name exists) or create the run; returns its id.

        Failing to reach the store here raises :class:`TrackingError` (fail fast, before
        training).  With ``resume`` and a changed ``cfg`` it raises :class:`ConfigMismatchError`
        without touching the existing run.  ``resume=False`` always creates a new run (the
        newest run of a name is the one a later resume re-opens).
        """
        if self.run_id is not None:
            raise TrackingError(f"RunTracker already started run {self.run_id}; call end() first")
        if not run_name or not run_name.strip():
            raise ValueError("run_name must be a non-empty string")
        quote(run_name)
        try:
            self.experiment_id = ensure_experiment(self.client, self.uri, self.experiment)
            run_id, self.resumed = open_run(self.client, self.uri, self.experiment_id, self.experiment,
                                            run_name, cfg, tags, parent_run_id, resume)
        except TrackingError:  # ConfigMismatchError included: said as it is
            raise
        except Exception as err:
            raise TrackingError(f"MLflow run {run_name!r} could not be started in {self.uri} "
                                f"(experiment {self.experiment!r}): {type(err).__name__}: "
                                f"{first_line(err)}. Check the store with "
                                "occprophet.tracking.check_tracking().") from err
        self.run_id = run_id
        self._ended = False
        if self.system_metrics:
            self._monitor = start_system_metrics(run_id, self.system_metrics_interval_s,
                                                 self.resumed, self.uri)
        return run_id

    def end(self, status: str = "FINISHED") -> None:
        """Stop system metrics and mark the run terminated (best effort, never raises)."""
        status = status.upper()
        if status not in TERMINAL_STATUSES:
            raise ValueError(f"status must be one of {TERMINAL_STATUSES}, got {status!r}")
        if self.run_id is None or self._ended:
            return
        self._ended = True
        if self._monitor is not None:
            try:
                self._monitor.finish()
            except Exception as err:  # noqa: BLE001
                log.debug("system metrics monitor did not stop cleanly: %s", err)
            self._monitor = None
        try:
            self.client.set_terminated(self.run_id, status=status)
        except Exception as err:  # noqa: BLE001
            if self.healthy:
                self._degrade("end()", err)

    def _log_params(self, params: Mapping[str, str]) -> None:
        log_batches(self.client, self.run_id, params=params)

    def _degrade(self, where: str, err: BaseException) -> None:
        self.healthy = False
        self.error = f"{where}: {type(err).__name__}: {first_line(err)}"
        log.warning("MLflow tracking failed in %s for run %s at %s; training continues without "
                    "tracking (later logging calls are skipped)", self.error, self.run_id, self.uri)

    @_guarded
    def log_config(self, cfg: Any) -> None:
        """Every flattened config value as a param (``model.backbone`` ...) + ``config.yaml``.

        On a re-opened run, keys already logged with the same value are skipped and a different
        value raises :class:`ConfigMismatchError`.
        """
        run = self.client.get_run(self.run_id)
        name = run.data.tags.get(RUN_NAME_TAG, run.info.run_name)
        todo = params_to_log(run, flat_config(cfg), self.experiment, name)
        if todo:
            log_batches(self.client, self.run_id, params=todo)
        tree = cfg.model_dump(mode="json") if hasattr(cfg, "model_dump") else dict(cfg)
        self.client.log_text(self.run_id, yaml.safe_dump(tree, sort_keys=False), "config.yaml")

    @_guarded
    def log_profile(self, report: Mapping[str, Any]) -> None:
        """Complexity from :func:`occprophet.profiling.profile` as params and step-0 metrics.

        ``complexity.params_m/.macs_g/.flops_g`` (+ ``params_all_m``) and per component
        ``complexity.<component>.params_m/.macs_g``.  A re-opened run whose logged complexity
        differs (the counting code changed) keeps its params, warns, and logs the new metrics.
        """
        values = profile_values(report)
        logged = self.client.get_run(self.run_id).data.params
        todo = {k: param_str(v) for k, v in values.items() if k not in logged}
        differs = [k for k, v in values.items() if k in logged and logged[k] != param_str(v)]
        if differs:
            log.warning("MLflow run %s: complexity params %s differ from the logged ones; kept the "
                        "logged params, logged the new values as metrics", self.run_id, ", ".join(differs))
        log_batches(self.client, self.run_id, params=todo, metrics=values, step=0)

    @_guarded
    def set_tags(self, tags: Mapping[str, Any] | None = None, cfg: Any | None = None) -> None:
        """Tags on the run: the defaults (:func:`default_tags`, with ``cfg``) overlaid by ``tags``."""
        log_batches(self.client, self.run_id, tags={**default_tags(cfg), **(tags or {})})

    @_guarded
    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> int:
        """Log finite numeric values at ``step``; NaN/inf and non-numbers are dropped.

        Returns how many values were logged (0 also when skipped in degraded mode: None).
        """
        values = {}
        for key, value in metrics.items():
            number = finite(value)
            if number is None:
                log.debug("MLflow: dropped metric %s=%r at step %s (not a finite number)", key, value, step)
                continue
            values[str(key)] = number
        if values:
            log_batches(self.client, self.run_id, metrics=values, step=step)
        return len(values)

    @_guarded
    def log_figure(self, fig: Any, artifact_file: str) -> None:
        """A matplotlib figure as an image artifact, e.g. ``forecasts/step_000500.png``."""
        self.client.log_figure(self.run_id, fig, artifact_file)

    @_guarded
    def log_artifacts(self, local_dir: str | Path, artifact_path: str | None = None) -> None:
        self.client.log_artifacts(self.run_id, str(local_dir), artifact_path)

    @_guarded
    def log_checkpoint(self, checkpoint_dir: str | Path, artifact_path: str = "best_checkpoint",
                       step: int | None = None) -> None:
        """Upload a checkpoint directory (files with the same name are replaced, others stay)."""
        self.client.log_artifacts(self.run_id, str(checkpoint_dir), artifact_path)
        tags = {"occprophet.checkpoint_artifact": artifact_path}
        if step is not None:
            tags["occprophet.checkpoint_step"] = str(step)
        log_batches(self.client, self.run_id, tags=tags)

    def register_model(self, name: str, artifact_path: str = "best_checkpoint",
                       tags: Mapping[str, Any] | None = None) -> str | None:
        """Register the run's checkpoint artifacts as a new version of model ``name``.

        Returns the version, or None (with a warning, ``healthy`` unchanged) when the store has
        no model registry or registration fails; also None in degraded mode.
        """
        if self.run_id is None:
            raise TrackingError("RunTracker.register_model() before start()")
        return register_checkpoint(self.client, self.run_id, name, artifact_path, tags) if self.healthy else None

    def __repr__(self) -> str:
        state = "healthy" if self.healthy else f"degraded ({self.error})"
        return f"RunTracker(uri={self.uri!r}, experiment={self.experiment!r}, run_id={self.run_id!r}, {state})"

