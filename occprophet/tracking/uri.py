"""Tracking URIs and fail-fast store checks (the driver runs them before any worker starts).

Tracking URI (:func:`resolve_tracking_uri`), precedence **explicit argument > environment
variable ``MLFLOW_TRACKING_URI`` > default** ``sqlite:///<absolute workdir>/mlflow.db``:

* ``sqlite:///relative.db`` is made absolute against ``workdir``: inside a Ray worker the current
  directory is a per-trial scratch directory, and a relative path would silently give every
  trial its own database.  Pass the result to the workers (``runtime_env`` env vars or config).
* ``http(s)://host:port`` (an ``mlflow server``) and other database URIs pass unchanged.
* ``file:`` URIs and plain directories are rejected: MLflow 3.13+ no longer supports the
  file store (``mlflow migrate-filestore`` converts an old ``mlruns`` tree to sqlite).

:func:`check_tracking` fails in seconds with a message that says what to do on a wrong URI, a
dead server or rejected credentials, instead of in every worker after the data loaded.
"""

from __future__ import annotations

import json
import os
import re
import socket
import ssl
import tempfile
import urllib.error
import urllib.request
from base64 import b64encode
from pathlib import Path

from .errors import TrackingError, first_line

DB_NAME = "mlflow.db"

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


def is_http(uri: str) -> bool:
    """A tracking server's URI (``http(s)://``), not a database."""
    return uri.lower().startswith(("http://", "https://"))


def auth_headers() -> dict[str, str]:
    """The Authorization header MLflow's client would send (token, else basic auth), or none."""
    token = os.environ.get("MLFLOW_TRACKING_TOKEN")
    if token:
        return {"Authorization": f"Bearer {token}"}
    user, password = os.environ.get("MLFLOW_TRACKING_USERNAME"), os.environ.get("MLFLOW_TRACKING_PASSWORD")
    if user is not None and password is not None:
        return {"Authorization": "Basic " + b64encode(f"{user}:{password}".encode()).decode()}
    return {}


def http_get(url: str, timeout_s: float, headers: dict[str, str]) -> int:
    """The HTTP status of ``GET url`` (``MLFLOW_TRACKING_INSECURE_TLS`` honoured); raises on errors."""
    context = None
    if url.lower().startswith("https") and os.environ.get("MLFLOW_TRACKING_INSECURE_TLS", "").lower() == "true":
        context = ssl._create_unverified_context()
    request = urllib.request.Request(url, headers=headers)
    with urllib.request.urlopen(request, timeout=timeout_s, context=context) as response:
        return response.status


def _check_http(uri: str, timeout_s: float) -> None:
    headers = auth_headers()
    for path, what in (("/health", "health check"),
                       ("/api/2.0/mlflow/experiments/search?max_results=1", "API probe")):
        url = uri + path
        try:
            status = http_get(url, timeout_s, headers)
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
    if is_http(uri):
        _check_http(uri, timeout_s)
        return
    if sqlite_path(uri) is not None:
        _check_sqlite(uri)
    from mlflow import MlflowClient
    try:
        MlflowClient(uri).search_experiments(max_results=1)
    except Exception as err:  # noqa: BLE001 - any store failure becomes one clear message
        raise TrackingError(f"tracking URI {uri}: the store cannot be opened: "
                            f"{type(err).__name__}: {first_line(err)}") from err
