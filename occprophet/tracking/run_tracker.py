"""MLflow tracking: one run per training job, child runs per sweep trial, fail-fast store checks.

Plain ``mlflow`` client calls (no Ray MLflow integration; Train V2 has none).  Rank 0 of a
training run owns a :class:`RunTracker`; the driver calls :func:`check_tracking` before it
starts any worker, so a wrong URI, a dead server or rejected credentials fail in seconds with a
message that says what to do, instead of in every worker after the data loaded.

Tracking URI (:func:`resolve_tracking_uri`), precedence **explicit argument > environment
variable ``MLFLOW_TRACKING_URI`` > default** ``sqlite:///<absolute workdir>/mlflow.db``:

* ``sqlite:///relative.db`` is made absolute against ``workdir``: inside a Ray worker the current
  directory is a per-trial scratch directory, and a relative path would silently give every
  trial its own database.  Pass the result to the workers (``runtime_env`` env vars or config).
* ``http(s)://host:port`` (an ``mlflow server``) and other database URIs pass unchanged.
* ``file:`` URIs and plain directories are rejected: MLflow 3.13+ no longer supports the
  file store (``mlflow migrate-filestore`` converts an old ``mlruns`` tree to sqlite).

Artifacts of a sqlite store go next to the database, ``<db dir>/mlartifacts/<experiment>``, for
experiments this module creates (MLflow's own default is ``./mlruns`` relative to whichever
process created the experiment).  A server decides its artifact store itself.

Runs (:class:`RunTracker`):

* Run names are deterministic (the trainer derives them from the config / sweep trial); the name
  is stored in the tag ``occprophet.run_name`` and :meth:`RunTracker.start` re-opens the latest
  run with that name (and the same parent, when one is given) instead of creating a duplicate, so
  one MLflow run spans fault-tolerant restarts and ``--resume`` re-runs.  Re-opening checks the
  logged params against the new config first and refuses a changed config
  (:class:`ConfigMismatchError`) before it touches the old run.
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

Metrics: keys with ``/`` (``iou_f/gmo``) are fine.  NaN and +-inf values are dropped, not logged:
MLflow would store them, but they break sorting in the runs table and the scale of the charts
(an undefined IoU is NaN by design, see :mod:`occprophet.metrics`).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import re
import shutil
import socket
import ssl
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from base64 import b64encode
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

log = logging.getLogger(__name__)

DEFAULT_EXPERIMENT = "occprophet"
DB_NAME = "mlflow.db"
RUN_NAME_TAG = "occprophet.run_name"
STARTS_TAG = "occprophet.starts"
PARENT_TAG = "mlflow.parentRunId"
TERMINAL_STATUSES = ("FINISHED", "FAILED", "KILLED")
_MAX_PARAMS_PER_BATCH = 100  # mlflow.utils.validation.MAX_PARAMS_TAGS_PER_BATCH
_MAX_METRICS_PER_BATCH = 1000
_MAX_PARAM_LENGTH = 6000

__all__ = [
    "TrackingError", "ConfigMismatchError", "RunTracker", "resolve_tracking_uri",
    "check_tracking", "find_runs", "latest_run_by_name", "mlflow_ui_command", "variant_of",
    "default_tags", "sqlite_path", "mlflow_ui_url", "existing_experiment_id", "check_port_free",
    "serve_ui",
]


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message names the URI and what to do."""


class ConfigMismatchError(TrackingError):
    """A re-opened run was logged with a different configuration (params are immutable)."""


# ------------------------------------------------------------------------------------ URIs

_FILE_STORE_HELP = (
    "the MLflow file store (a directory such as ./mlruns) is no longer supported by MLflow 3 "
    "(an error since 3.13). Use a sqlite database, e.g. 'sqlite:////abs/path/mlflow.db' (or "
    "leave the URI unset for sqlite:///<workdir>/mlflow.db), or a tracking server "
    "'http://host:5000' (see `occprophet.tracking.mlflow_ui_command`). An existing mlruns tree "
    "converts with `mlflow migrate-filestore --source <dir> --target sqlite:////abs/path/mlflow.db`.")


def resolve_tracking_uri(uri: str | None = None, workdir: str | Path = ".") -> str:
    """The absolute tracking URI to use everywhere (driver and workers).

    Precedence: ``uri`` if given, else ``$MLFLOW_TRACKING_URI``, else
    ``sqlite:///<absolute workdir>/mlflow.db``.  Relative sqlite paths are made absolute against
    ``workdir``; ``file:`` URIs and plain paths raise :class:`TrackingError`.
    """
    source = "argument"
    if uri is None or not str(uri).strip():
        uri, source = os.environ.get("MLFLOW_TRACKING_URI", "").strip() or None, "MLFLOW_TRACKING_URI"
    base = Path(workdir).expanduser().resolve()
    if uri is None:
        return f"sqlite:///{base / DB_NAME}"
    uri = str(uri).strip()
    scheme = uri.split(":", 1)[0].lower() if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", uri) else ""
    if scheme in ("http", "https"):
        return uri.rstrip("/")
    if scheme == "sqlite":
        if not uri.lower().startswith("sqlite:///"):
            raise TrackingError(f"tracking URI {uri!r} ({source}): a sqlite URI needs three slashes "
                                "and a path, 'sqlite:///relative.db' or 'sqlite:////abs/path.db'")
        path = uri[len("sqlite:///"):]
        path, _, query = path.partition("?")
        if not path or path == ":memory:":
            raise TrackingError(f"tracking URI {uri!r} ({source}): an in-memory sqlite store "
                                "cannot be shared with Ray workers; give a file path")
        absolute = (base / Path(path).expanduser()).resolve()
        return f"sqlite:///{absolute}" + (f"?{query}" if query else "")
    if scheme == "file" or not scheme or len(scheme) == 1:  # no scheme, or a Windows drive letter
        raise TrackingError(f"tracking URI {uri!r} ({source}): {_FILE_STORE_HELP}")
    return uri  # postgresql://, mysql://, databricks, ...: the store validates it


def sqlite_path(uri: str) -> Path | None:
    """The database file of a resolved ``sqlite:///`` URI, else None."""
    if not uri.lower().startswith("sqlite:///"):
        return None
    return Path(uri[len("sqlite:///"):].partition("?")[0])


def _is_http(uri: str) -> bool:
    return uri.lower().startswith(("http://", "https://"))


# ------------------------------------------------------------------------------- checking

def _auth_headers() -> dict[str, str]:
    token = os.environ.get("MLFLOW_TRACKING_TOKEN")
    if token:
        return {"Authorization": f"Bearer {token}"}
    user, password = os.environ.get("MLFLOW_TRACKING_USERNAME"), os.environ.get("MLFLOW_TRACKING_PASSWORD")
    if user is not None and password is not None:
        return {"Authorization": "Basic " + b64encode(f"{user}:{password}".encode()).decode()}
    return {}


def _http_get(url: str, timeout_s: float, headers: dict[str, str]) -> int:
    context = None
    if url.lower().startswith("https") and os.environ.get("MLFLOW_TRACKING_INSECURE_TLS", "").lower() == "true":
        context = ssl._create_unverified_context()
    request = urllib.request.Request(url, headers=headers)
    with urllib.request.urlopen(request, timeout=timeout_s, context=context) as response:
        return response.status


def _check_http(uri: str, timeout_s: float) -> None:
    headers = _auth_headers()
    for path, what in (("/health", "health check"),
                       ("/api/2.0/mlflow/experiments/search?max_results=1", "API probe")):
        url = uri + path
        try:
            status = _http_get(url, timeout_s, headers)
        except urllib.error.HTTPError as err:
            if err.code in (401, 403):
                have = "set" if headers else "not set"
                raise TrackingError(
                    f"MLflow server {uri}: credentials rejected (HTTP {err.code} on {path}). Set "
                    "MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD (basic auth) or "
                    f"MLFLOW_TRACKING_TOKEN (bearer) for the driver and the workers (they are {have} "
                    "here; pass them to the workers through runtime_env env_vars).") from None
            if err.code >= 500 and path != "/health":  # /health never touches the database
                raise TrackingError(
                    f"MLflow server {uri} is up (health check passed) but its API fails: {what} "
                    f"{url} answered HTTP {err.code} ({_http_error_detail(err)}). Its backend store "
                    "(database) is probably down or misconfigured; see the server's log.") from None
            raise TrackingError(f"MLflow server {uri}: {what} {url} answered HTTP {err.code} "
                                f"{err.reason}; is this an MLflow tracking server?") from None
        except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError, OSError) as err:
            reason = getattr(err, "reason", err)
            if path != "/health" and isinstance(reason, TimeoutError):
                raise TrackingError(
                    f"MLflow server {uri} is up (health check passed) but its API did not answer "
                    f"within {timeout_s:g} s ({what} {url}). Its backend store (database) may be "
                    "unreachable: a server process that first opens the store while the database "
                    "is down retries for about 100 s; see the server's log.") from None
            raise TrackingError(
                f"MLflow server {uri} is not reachable ({what} {url}: {reason}; timeout "
                f"{timeout_s:g} s). Start it (e.g. `mlflow server --backend-store-uri "
                "sqlite:////abs/path/mlflow.db --host 127.0.0.1 --port 5000`), "
                "check host and port, or use a local store: leave the tracking URI unset for "
                "sqlite:///<workdir>/mlflow.db.") from None
        if status != 200:
            raise TrackingError(f"MLflow server {uri}: {what} {url} answered HTTP {status}, expected 200")


def _http_error_detail(err: urllib.error.HTTPError) -> str:
    """``ERROR_CODE: first line of the message`` of an MLflow error response, else its status."""
    try:
        body = err.read(4000).decode("utf-8", "replace")
        payload = json.loads(body)
        text = f"{payload.get('error_code', '')}: {payload.get('message', '')}".strip(": ")
    except (OSError, ValueError, AttributeError):
        text = ""
    return (text.splitlines()[0][:300] if text else "") or str(err.reason)


def _check_sqlite(uri: str) -> None:
    path = sqlite_path(uri)
    assert path is not None
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".mlflow-write-check-"):
            pass
    except OSError as err:
        raise TrackingError(
            f"tracking URI {uri}: the database directory {parent} cannot be created or written "
            f"({err.strerror or err}). Choose a writable location (shared by all nodes for a "
            "multi-node cluster, or run an MLflow server).") from None
    if path.exists() and not os.access(path, os.R_OK | os.W_OK):
        raise TrackingError(f"tracking URI {uri}: the database {path} is not readable and writable")


def check_tracking(uri: str | None = None, timeout_s: float = 10.0) -> None:
    """Fail fast with :class:`TrackingError` if the tracking store cannot be used.

    http(s): ``GET <uri>/health`` then one authenticated API call (credentials from
    ``MLFLOW_TRACKING_USERNAME``/``PASSWORD`` or ``MLFLOW_TRACKING_TOKEN``); refused, timed out
    or non-200 is an error, 401/403 says the credentials were rejected.  sqlite: the database
    directory must be creatable and writable, then one query through MLflow creates or migrates
    the schema here (seconds, once) rather than in every worker at once.
    """
    uri = resolve_tracking_uri(uri)
    if _is_http(uri):
        _check_http(uri, timeout_s)
        return
    if sqlite_path(uri) is not None:
        _check_sqlite(uri)
    from mlflow import MlflowClient
    try:
        MlflowClient(uri).search_experiments(max_results=1)
    except Exception as err:  # noqa: BLE001 - any store failure becomes one clear message
        raise TrackingError(f"tracking URI {uri}: the store cannot be opened: "
                            f"{type(err).__name__}: {_first_line(err)}") from err


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0][:500] if text else type(err).__name__


# ---------------------------------------------------------------------------- tags & helpers

def variant_of(cfg: Any) -> str:
    """Short variant string, e.g. ``occprophet/e4a/obs+fc=conditional+ref/r18/ds3``."""
    m = cfg.model
    if m.architecture == "ocfnet":
        return f"ocfnet/{m.backbone}"
    parts = (["obs"] if m.observer else []) + [f"fc={m.forecaster}"] + (["ref"] if m.refiner else [])
    return f"{m.architecture}/{m.representation}/{'+'.join(parts)}/{m.backbone}/ds{m.downsample_layers}"


@functools.lru_cache(maxsize=1)
def _git_state() -> tuple[str | None, bool | None]:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None, None
    try:
        dirty = bool(subprocess.run(["git", "-C", str(here), "status", "--porcelain", "-uno"],
                                    capture_output=True, text=True, timeout=5, check=True).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        dirty = None
    return commit or None, dirty


def _ray_job_id() -> str | None:
    if os.environ.get("RAY_JOB_ID"):
        return os.environ["RAY_JOB_ID"]
    ray = sys.modules.get("ray")  # never import (or start) Ray just for a tag
    try:
        if ray is not None and ray.is_initialized():
            return ray.get_runtime_context().get_job_id()
    except Exception:  # noqa: BLE001
        return None
    return None


def default_tags(cfg: Any | None = None) -> dict[str, str]:
    """preset, variant, architecture, git commit (+dirty), Ray job / submission id, host."""
    tags: dict[str, str] = {"host": socket.gethostname()}
    if cfg is not None:
        tags["preset"] = str(cfg.preset)
        tags["variant"] = variant_of(cfg)
        tags["architecture"] = str(cfg.model.architecture)
    commit, dirty = _git_state()
    if commit:
        tags["git_commit"] = commit
        tags["mlflow.source.git.commit"] = commit  # shown by the MLflow UI
        if dirty is not None:
            tags["git_dirty"] = str(dirty).lower()
    if job_id := _ray_job_id():
        tags["ray_job_id"] = job_id
    if submission := os.environ.get("RAY_JOB_SUBMISSION_ID"):
        tags["ray_submission_id"] = submission
    return tags


def _param_str(value: Any) -> str:
    text = str(value)  # what MLflow itself stores for a param value
    return text if len(text) <= _MAX_PARAM_LENGTH else text[: _MAX_PARAM_LENGTH - 3] + "..."


def _flat_config(cfg: Any) -> dict[str, Any]:
    if hasattr(cfg, "to_flat_dict"):
        return cfg.to_flat_dict()
    if isinstance(cfg, Mapping):
        from .config import flatten
        return flatten(dict(cfg))
    raise TypeError(f"expected a Config or a mapping, got {type(cfg).__name__}")


def _finite(value: Any) -> float | None:
    try:
        number = float(value.item() if hasattr(value, "item") else value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _quote(value: str) -> str:
    if "'" in value and '"' in value:
        raise ValueError(f"{value!r}: a run name / id may not contain both quote characters")
    return f'"{value}"' if "'" in value else f"'{value}'"


def _run_name_filter(run_name: str, parent_run_id: str | None = None) -> str:
    text = f"tags.`{RUN_NAME_TAG}` = {_quote(run_name)}"
    if parent_run_id:
        text += f" and tags.`{PARENT_TAG}` = {_quote(parent_run_id)}"
    return text


def _chunks(items: list, size: int) -> Iterable[list]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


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
    runs = find_runs(uri, experiment, _run_name_filter(run_name, parent_run_id), max_results=1)
    return runs[0] if runs else None


def _mlflow_executable() -> list[str]:
    """``mlflow`` if it is on PATH, else this interpreter's script (an unactivated venv)."""
    if shutil.which("mlflow"):
        return ["mlflow"]
    sibling = Path(sys.executable).parent / "mlflow"
    return [str(sibling)] if sibling.is_file() else [sys.executable, "-m", "mlflow"]


def mlflow_ui_command(uri: str | None = None, host: str = "127.0.0.1", port: int = 5000,
                      artifacts_destination: str | Path | None = None) -> list[str]:
    """``mlflow server`` command line for the dashboard over a database store (loopback default).

    The executable is ``mlflow`` when it is on PATH, else the one installed next to this Python.

    For a sqlite store the artifacts destination defaults to ``<db dir>/mlartifacts``, where this
    module puts artifacts, so the UI finds them.  Expose on a network only behind
    ``--allowed-hosts`` / a reverse proxy with auth.
    """
    uri = resolve_tracking_uri(uri)
    if _is_http(uri):
        raise TrackingError(f"{uri} is already a tracking server: open it in a browser")
    cmd = [*_mlflow_executable(), "server", "--backend-store-uri", uri, "--host", host, "--port", str(port)]
    db = sqlite_path(uri)
    if artifacts_destination is None and db is not None:
        artifacts_destination = db.parent / "mlartifacts"
    if artifacts_destination is not None:
        cmd += ["--artifacts-destination", str(artifacts_destination)]
    return cmd


#: the MLflow UI's model-training view (its default is the GenAI view, which lists our runs
#: under "Evaluations"); the experiment tag ``mlflow.experimentKind`` does not switch it
UI_VIEW_QUERY = "workflowType=machine_learning"


def ui_address(host: str, port: int) -> str:
    """``http://host:port`` of a dashboard bound to ``host`` (every interface: via loopback)."""
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '::', '') else host}:{port}"


def mlflow_ui_url(host: str, port: int, experiment_id: str | None = None) -> str:
    """The dashboard's address in the model-training view, on ``experiment_id``'s runs if given."""
    page = f"experiments/{experiment_id}" if experiment_id else "experiments"
    return f"{ui_address(host, port)}/#/{page}?{UI_VIEW_QUERY}"


def existing_experiment_id(uri: str, experiment: str = DEFAULT_EXPERIMENT) -> str | None:
    """The id of ``experiment`` in the store, or None (a missing sqlite file is not created)."""
    db = sqlite_path(uri)
    if db is not None and not db.exists():
        return None
    from mlflow import MlflowClient
    try:
        exp = MlflowClient(uri).get_experiment_by_name(experiment)
    except Exception:  # noqa: BLE001 - the UI opens on the experiment list instead
        return None
    return exp.experiment_id if exp is not None else None


def check_port_free(host: str, port: int) -> None:
    """:class:`TrackingError` (one line) if something already listens on ``host:port``."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not busy
        try:
            probe.bind((host, port))
        except OSError as err:
            raise TrackingError(
                f"port {port} on {host} is in use ({err.strerror or err}): another `occprophet "
                f"mlflow-ui` may already serve it (open {mlflow_ui_url(host, port)}), or pass "
                "--port N") from None


def serve_ui(command: list[str], host: str, port: int, url: str, log: Callable[[str], None],
             timeout_s: float = 180.0) -> int:
    """Run the dashboard ``command`` until it exits or Ctrl-C; say ``url`` once it answers.

    The server prints its own "running" line well before it answers (it loads the store first),
    so readiness is its ``/health`` answering 200, not its output.
    """
    health_url = f"{ui_address(host, port)}/health"
    process = subprocess.Popen(command)
    try:
        deadline = time.monotonic() + timeout_s
        while process.poll() is None:
            try:
                if _http_get(health_url, 2.0, {}) == 200:
                    log(f"MLflow UI ready: {url}")
                    break
            except (urllib.error.URLError, OSError):
                pass
            if time.monotonic() > deadline:
                log(f"warning: the MLflow UI did not answer {health_url} within {timeout_s:g} s; "
                    f"still waiting for it (then open {url})")
                deadline = math.inf
            time.sleep(0.5)
        return process.wait()
    except KeyboardInterrupt:
        process.terminate()
        process.wait(timeout=30)
        return 130


# --------------------------------------------------------------------------------- tracker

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

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> RunTracker:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.run_id is None or self._ended:
            return
        if exc_type is None:
            self.end("FINISHED")
        else:
            self.end("KILLED" if issubclass(exc_type, KeyboardInterrupt) else "FAILED")

    def _experiment_id(self) -> str:
        from mlflow.exceptions import MlflowException

        exp = self.client.get_experiment_by_name(self.experiment)
        if exp is None:
            try:
                return self.client.create_experiment(self.experiment, artifact_location=self._artifact_location())
            except MlflowException:  # another process created it in between
                exp = self.client.get_experiment_by_name(self.experiment)
                if exp is None:
                    raise
        if exp.lifecycle_stage != "active":
            raise TrackingError(
                f"experiment {self.experiment!r} in {self.uri} is deleted; restore it "
                f"(`mlflow experiments restore --experiment-id {exp.experiment_id}`) or use another name")
        return exp.experiment_id

    def _artifact_location(self) -> str | None:
        db = sqlite_path(self.uri)
        if db is None:
            return None  # a server / database store picks its own artifact root
        name = re.sub(r"[^A-Za-z0-9._-]+", "_", self.experiment).strip("._") or "experiment"
        if name.isdigit():  # keep clear of a server's mlflow-artifacts:/<experiment id> folders
            name = f"exp-{name}"
        return (db.parent / "mlartifacts" / name).as_uri()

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
        _quote(run_name)
        try:
            self.experiment_id = self._experiment_id()
            if parent_run_id:
                self.client.get_run(parent_run_id)  # fail fast on a wrong parent id
            existing = None
            if resume:
                runs = self.client.search_runs([self.experiment_id], _run_name_filter(run_name, parent_run_id),
                                               order_by=["attributes.start_time DESC"], max_results=1)
                existing = runs[0] if runs else None
            if existing is not None and cfg is not None:
                self._check_params(existing, _flat_config(cfg), run_name)
            all_tags = {**default_tags(cfg), **{k: str(v) for k, v in (tags or {}).items()},
                        RUN_NAME_TAG: run_name}
            if existing is not None:
                run_id = existing.info.run_id
                starts = int(existing.data.tags.get(STARTS_TAG, "1")) + 1
                self.client.update_run(run_id, status="RUNNING")
                self._set_tags(run_id, {**all_tags, STARTS_TAG: str(starts)})
                self.resumed = True
                log.info("MLflow: re-opened run %r (%s, start %d) in %s", run_name, run_id, starts, self.uri)
            else:
                if parent_run_id:
                    all_tags[PARENT_TAG] = parent_run_id
                run = self.client.create_run(self.experiment_id, run_name=run_name,
                                             tags={**all_tags, STARTS_TAG: "1"})
                run_id = run.info.run_id
                log.info("MLflow: created run %r (%s) in %s", run_name, run_id, self.uri)
        except ConfigMismatchError:
            raise
        except TrackingError:
            raise
        except Exception as err:
            raise TrackingError(f"MLflow run {run_name!r} could not be started in {self.uri} "
                                f"(experiment {self.experiment!r}): {type(err).__name__}: "
                                f"{_first_line(err)}. Check the store with "
                                "occprophet.tracking.check_tracking().") from err
        self.run_id = run_id
        self._ended = False
        if self.system_metrics:
            self._start_monitor()
        return run_id

    def _start_monitor(self) -> None:
        try:
            from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor
            self._monitor = SystemMetricsMonitor(self.run_id, sampling_interval=self.system_metrics_interval_s,
                                                 resume_logging=self.resumed, tracking_uri=self.uri)
            self._monitor.start()
        except Exception as err:  # noqa: BLE001 - e.g. psutil missing: run without system metrics
            self._monitor = None
            log.warning("MLflow: system metrics disabled for run %s: %s (install psutil, and "
                        "pynvml for GPU metrics)", self.run_id, _first_line(err))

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

    def _degrade(self, where: str, err: BaseException) -> None:
        self.healthy = False
        self.error = f"{where}: {type(err).__name__}: {_first_line(err)}"
        log.warning("MLflow tracking failed in %s for run %s at %s; training continues without "
                    "tracking (later logging calls are skipped)", self.error, self.run_id, self.uri)

    # ------------------------------------------------------------------ params & tags
    def _check_params(self, run: Any, flat: Mapping[str, Any], run_name: str) -> dict[str, str]:
        """Params of ``flat`` not yet logged; raise if a logged one has a different value."""
        logged = run.data.params
        todo: dict[str, str] = {}
        changed: list[str] = []
        for key, value in flat.items():
            text = _param_str(value)
            if key not in logged:
                todo[key] = text
            elif logged[key] != text:
                changed.append(f"{key}: logged {logged[key]!r}, now {text!r}")
        if changed:
            shown = "; ".join(changed[:10]) + (f"; ... ({len(changed)} keys)" if len(changed) > 10 else "")
            raise ConfigMismatchError(
                f"MLflow run {run_name!r} ({run.info.run_id}) in experiment {self.experiment!r} was "
                f"logged with a different configuration: {shown}. A resumed run keeps its "
                "configuration (MLflow params are immutable and the checkpoints belong to the "
                "old one): give the changed configuration a new run name, or start a fresh run "
                "(resume=False).")
        return todo

    def _log_params(self, params: Mapping[str, str]) -> None:
        from mlflow.entities import Param
        items = [Param(k, v) for k, v in params.items()]
        for chunk in _chunks(items, _MAX_PARAMS_PER_BATCH):
            self.client.log_batch(self.run_id, params=chunk)

    def _set_tags(self, run_id: str, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag
        items = [RunTag(k, str(v)) for k, v in tags.items()]
        for chunk in _chunks(items, _MAX_PARAMS_PER_BATCH):
            self.client.log_batch(run_id, tags=chunk)

    @_guarded
    def log_config(self, cfg: Any) -> None:
        """Every flattened config value as a param (``model.backbone`` ...) + ``config.yaml``.

        On a re-opened run, keys already logged with the same value are skipped and a different
        value raises :class:`ConfigMismatchError`.
        """
        run = self.client.get_run(self.run_id)
        name = run.data.tags.get(RUN_NAME_TAG, run.info.run_name)
        todo = self._check_params(run, _flat_config(cfg), name)
        if todo:
            self._log_params(todo)
        tree = cfg.model_dump(mode="json") if hasattr(cfg, "model_dump") else dict(cfg)
        self.client.log_text(self.run_id, yaml.safe_dump(tree, sort_keys=False), "config.yaml")

    @_guarded
    def log_profile(self, report: Mapping[str, Any]) -> None:
        """Complexity from :func:`occprophet.profiling.profile` as params and step-0 metrics.

        ``complexity.params_m/.macs_g/.flops_g`` (+ ``params_all_m``) and per component
        ``complexity.<component>.params_m/.macs_g``.  A re-opened run whose logged complexity
        differs (the counting code changed) keeps its params, warns, and logs the new metrics.
        """
        values: dict[str, float] = {}
        for key in ("params_m", "params_all_m", "macs_g", "flops_g"):
            if report.get(key) is not None:
                values[f"complexity.{key}"] = float(report[key])
        for component, entry in (report.get("breakdown") or {}).items():
            for key in ("params_m", "macs_g"):
                if entry.get(key) is not None:
                    values[f"complexity.{component}.{key}"] = float(entry[key])
        logged = self.client.get_run(self.run_id).data.params
        todo = {k: _param_str(v) for k, v in values.items() if k not in logged}
        differs = [k for k, v in values.items() if k in logged and logged[k] != _param_str(v)]
        if differs:
            log.warning("MLflow run %s: complexity params %s differ from the logged ones; kept the "
                        "logged params, logged the new values as metrics", self.run_id, ", ".join(differs))
        if todo:
            self._log_params(todo)
        self._log_metric_values(values, step=0)

    @_guarded
    def set_tags(self, tags: Mapping[str, Any] | None = None, cfg: Any | None = None) -> None:
        """Tags on the run: the defaults (:func:`default_tags`, with ``cfg``) overlaid by ``tags``."""
        self._set_tags(self.run_id, {**default_tags(cfg), **(tags or {})})

    # ------------------------------------------------------------------ metrics & artifacts
    def _log_metric_values(self, values: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric
        now = int(time.time() * 1000)
        items = [Metric(k, v, now, int(step)) for k, v in values.items()]
        for chunk in _chunks(items, _MAX_METRICS_PER_BATCH):
            self.client.log_batch(self.run_id, metrics=chunk)

    @_guarded
    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> int:
        """Log finite numeric values at ``step``; NaN/inf and non-numbers are dropped.

        Returns how many values were logged (0 also when skipped in degraded mode: None).
        """
        values = {}
        for key, value in metrics.items():
            number = _finite(value)
            if number is None:
                log.debug("MLflow: dropped metric %s=%r at step %s (not a finite number)", key, value, step)
                continue
            values[str(key)] = number
        if values:
            self._log_metric_values(values, step)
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
        self._set_tags(self.run_id, tags)

    def register_model(self, name: str, artifact_path: str = "best_checkpoint",
                       tags: Mapping[str, Any] | None = None) -> str | None:
        """Register the run's checkpoint artifacts as a new version of model ``name``.

        Returns the version, or None (with a warning, ``healthy`` unchanged) when the store has
        no model registry or registration fails; also None in degraded mode.
        """
        if self.run_id is None:
            raise TrackingError("RunTracker.register_model() before start()")
        if not self.healthy:
            return None
        from mlflow.exceptions import MlflowException
        try:
            if not self.client.list_artifacts(self.run_id, artifact_path):
                raise FileNotFoundError(f"the run has no artifacts under {artifact_path!r} "
                                        "(log_checkpoint() first)")
            source = f"{self.client.get_run(self.run_id).info.artifact_uri.rstrip('/')}/{artifact_path}"
            try:
                self.client.create_registered_model(name)
            except MlflowException as err:
                if "RESOURCE_ALREADY_EXISTS" not in str(err.error_code) and "already exists" not in str(err):
                    raise
            version = self.client.create_model_version(
                name, source=source, run_id=self.run_id,
                tags={k: str(v) for k, v in (tags or {}).items()} or None)
            return str(version.version)
        except Exception as err:  # noqa: BLE001 - a registry is optional
            log.warning("MLflow: model %r not registered for run %s (%s: %s); the checkpoint stays "
                        "a run artifact", name, self.run_id, type(err).__name__, _first_line(err))
            return None

    def __repr__(self) -> str:
        state = "healthy" if self.healthy else f"degraded ({self.error})"
        return f"RunTracker(uri={self.uri!r}, experiment={self.experiment!r}, run_id={self.run_id!r}, {state})"
