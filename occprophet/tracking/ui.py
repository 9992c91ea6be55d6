"""The MLflow dashboard: its command line, its address (model-training view) and serving it."""

from __future__ import annotations

import math
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
from collections.abc import Callable
from pathlib import Path

from .errors import TrackingError
from .runs import DEFAULT_EXPERIMENT
from .uri import http_get, is_http, resolve_tracking_uri, sqlite_path


def mlflow_executable() -> list[str]:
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
    if is_http(uri):
        raise TrackingError(f"{uri} is already a tracking server: open it in a browser")
    cmd = [*mlflow_executable(), "server", "--backend-store-uri", uri, "--host", host, "--port", str(port)]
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


def open_dashboard(uri: str, host: str, port: int, print_only: bool,
                   log: Callable[[str], None]) -> int:
    """``occprophet mlflow-ui``: serve the dashboard of ``uri`` until Ctrl-C (``print_only``: say
    the command and the address, start nothing); a busy port is refused before anything starts."""
    command = mlflow_ui_command(uri, host=host, port=port)
    url = mlflow_ui_url(host, port, existing_experiment_id(uri))
    log("$ " + " ".join(command))
    if print_only:
        print(" ".join(command))
        log(f"then open {url}")
        return 0
    check_port_free(host, port)
    log(f"starting the MLflow UI on {host}:{port} (it answers after it loaded the store)")
    return serve_ui(command, host, port, url, log=lambda msg: print(msg, flush=True))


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
                if http_get(health_url, 2.0, {}) == 200:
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
