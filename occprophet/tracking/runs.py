"""Finding runs and experiments in the store: by run name (and parent), by filter, by name.

Run names are deterministic (the trainer derives them from the config / sweep trial) and kept in
the tag ``occprophet.run_name``, so the newest run of a name is the one a resume re-opens.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from typing import Any

from ..metric_keys import eval_key
from .errors import TrackingError, first_line
from .params import flat_config, log_batches, params_to_log
from .tags import PARENT_TAG, RUN_NAME_TAG, STARTS_TAG, default_tags
from .uri import resolve_tracking_uri, sqlite_path

log = logging.getLogger("occprophet.tracking")

DEFAULT_EXPERIMENT = "occprophet"


def quote(value: str) -> str:
    if "'" in value and '"' in value:
        raise ValueError(f"{value!r}: a run name / id may not contain both quote characters")
    return f'"{value}"' if "'" in value else f"'{value}'"


def run_name_filter(run_name: str, parent_run_id: str | None = None) -> str:
    text = f"tags.`{RUN_NAME_TAG}` = {quote(run_name)}"
    if parent_run_id:
        text += f" and tags.`{PARENT_TAG}` = {quote(parent_run_id)}"
    return text


def find_runs(uri: str | None, experiment: str = DEFAULT_EXPERIMENT, filter_string: str = "",
              order_by: list[str] | None = None, max_results: int = 1000) -> list:
    """Runs of ``experiment`` matching an MLflow filter string, newest first ([] if no experiment).

    Example: ``find_runs(uri, "occprophet", "tags.preset = 'cpu-smoke' and metrics.loss < 1")``.
    """
    from mlflow import MlflowClient
    client = MlflowClient(resolve_tracking_uri(uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    return list(client.search_runs([exp.experiment_id], filter_string=filter_string,
                                   order_by=order_by or ["attributes.start_time DESC"],
                                   max_results=max_results))


def latest_run_by_name(uri: str | None, experiment: str, run_name: str,
                       parent_run_id: str | None = None):
    """The newest run whose ``occprophet.run_name`` tag is ``run_name`` (and parent), or None."""
    runs = find_runs(uri, experiment, run_name_filter(run_name, parent_run_id), max_results=1)
    return runs[0] if runs else None


def ensure_experiment(client: Any, uri: str, experiment: str) -> str:
    """The id of the active ``experiment``, created when missing (artifacts: :func:`artifact_location`)."""
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        try:
            return client.create_experiment(experiment, artifact_location=artifact_location(uri, experiment))
        except MlflowException:  # another process created it in between
            exp = client.get_experiment_by_name(experiment)
            if exp is None:
                raise
    if exp.lifecycle_stage != "active":
        raise TrackingError(
            f"experiment {experiment!r} in {uri} is deleted; restore it "
            f"(`mlflow experiments restore --experiment-id {exp.experiment_id}`) or use another name")
    return exp.experiment_id


def artifact_location(uri: str, experiment: str) -> str | None:
    """``<db dir>/mlartifacts/<experiment>`` for a sqlite store (MLflow's own default is ``./mlruns``
    of whichever process created the experiment); None: a server picks its own root."""
    db = sqlite_path(uri)
    if db is None:
        return None
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", experiment).strip("._") or "experiment"
    if name.isdigit():  # keep clear of a server's mlflow-artifacts:/<experiment id> folders
        name = f"exp-{name}"
    return (db.parent / "mlartifacts" / name).as_uri()


def open_run(client: Any, uri: str, experiment_id: str, experiment: str, run_name: str,
             cfg: Any | None, tags: Mapping[str, Any] | None, parent_run_id: str | None,
             resume: bool) -> tuple[str, bool]:
    """(run id, re-opened?): the newest run of ``run_name`` (and parent) re-opened when ``resume``
    and one exists (its params checked against ``cfg`` first), else a new run."""
    if parent_run_id:
        client.get_run(parent_run_id)  # fail fast on a wrong parent id
    existing = None
    if resume:
        runs = client.search_runs([experiment_id], run_name_filter(run_name, parent_run_id),
                                  order_by=["attributes.start_time DESC"], max_results=1)
        existing = runs[0] if runs else None
    if existing is not None and cfg is not None:
        params_to_log(existing, flat_config(cfg), experiment, run_name)
    all_tags = {**default_tags(cfg), **{k: str(v) for k, v in (tags or {}).items()},
                RUN_NAME_TAG: run_name}
    if existing is not None:
        run_id = existing.info.run_id
        starts = int(existing.data.tags.get(STARTS_TAG, "1")) + 1
        client.update_run(run_id, status="RUNNING")
        log_batches(client, run_id, tags={**all_tags, STARTS_TAG: str(starts)})
        log.info("MLflow: re-opened run %r (%s, start %d) in %s", run_name, run_id, starts, uri)
        return run_id, True
    if parent_run_id:
        all_tags[PARENT_TAG] = parent_run_id
    run = client.create_run(experiment_id, run_name=run_name, tags={**all_tags, STARTS_TAG: "1"})
    log.info("MLflow: created run %r (%s) in %s", run_name, run.info.run_id, uri)
    return run.info.run_id, False


def register_checkpoint(client: Any, run_id: str, name: str, artifact_path: str = "best_checkpoint",
                        tags: Mapping[str, Any] | None = None) -> str | None:
    """Register the run's artifacts under ``artifact_path`` as a new version of model ``name``.

    Returns the version, or None (with a warning) when the store has no model registry or
    registration fails.
    """
    from mlflow.exceptions import MlflowException
    try:
        if not client.list_artifacts(run_id, artifact_path):
            raise FileNotFoundError(f"the run has no artifacts under {artifact_path!r} "
                                    "(log_checkpoint() first)")
        source = f"{client.get_run(run_id).info.artifact_uri.rstrip('/')}/{artifact_path}"
        try:
            client.create_registered_model(name)
        except MlflowException as err:
            if "RESOURCE_ALREADY_EXISTS" not in str(err.error_code) and "already exists" not in str(err):
                raise
        version = client.create_model_version(
            name, source=source, run_id=run_id,
            tags={k: str(v) for k, v in (tags or {}).items()} or None)
        return str(version.version)
    except Exception as err:  # noqa: BLE001 - a registry is optional
        log.warning("MLflow: model %r not registered for run %s (%s: %s); the checkpoint stays "
                    "a run artifact", name, run_id, type(err).__name__, first_line(err))
        return None


def download_artifact_dir(run_id: str, artifact_path: str, uri: str) -> str:
    """Download a run's artifact directory (e.g. ``best_checkpoint``); returns the local path."""
    import mlflow

    return mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=artifact_path,
                                               tracking_uri=uri)


def log_evaluation(uri: str, run_id: str, split: str, metrics: dict) -> None:
    """``eval/<split>/<key>`` metrics on an existing run (``occprophet evaluate --log-mlflow``)."""
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    for key, value in metrics.items():
        if isinstance(value, float) and value == value:  # NaN (empty class) is not logged
            client.log_metric(run_id, eval_key(split, key), value)
