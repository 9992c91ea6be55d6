"""The team MLflow tracking server: a database backend store, artifacts proxied by the server.

``occprophet mlflow-server --backend-store-uri postgresql://USER:PASSWORD@HOST:5432/DB`` runs
``mlflow server`` with

* the **backend store** at any SQLAlchemy URI (``postgresql://`` is the documented one; mysql,
  mssql and sqlite work too).  Before the server starts, :func:`check_backend_store` connects
  once (psycopg2 for PostgreSQL) and turns a failure into a :class:`BackendStoreError` that
  names host, port, database and user and says which of *authentication rejected*, *database
  missing* or *server unreachable* it was.  The password is never printed: messages and the
  printed command line show ``***``, and the URI reaches ``mlflow server`` through the
  environment (``MLFLOW_BACKEND_STORE_URI``), not its argv, so ``ps`` does not show it either.
  A password may also come from ``PGPASSWORD`` or ``~/.pgpass`` (libpq reads them).
* the **artifact store** at ``--artifacts-destination`` (a directory, made absolute, or
  ``s3://bucket/prefix``), served through the server (``--serve-artifacts``): clients need
  neither a shared filesystem nor cloud credentials, only the tracking URI.  A bucket is tried
  before the server starts (boto3 installed, bucket, credentials, endpoint: one write, see
  :func:`occprophet.storage.check_storage`); the server reads the standard AWS environment.
* a loopback bind (``127.0.0.1``) by default.  ``--host 0.0.0.0`` exposes it to the network;
  MLflow's security middleware then still only accepts localhost / private-IP Host headers.

PostgreSQL driver: SQLAlchemy 2.1 maps a bare ``postgresql://`` to psycopg 3, which this project
does not install; a bare ``postgresql://`` (or ``postgres://``) is therefore rewritten to
``postgresql+psycopg2://`` when psycopg2 is importable (``pip install 'occprophet[server]'``).
An explicit ``postgresql+driver://`` is left alone.

MLflow's GenAI job runner (about ten Huey worker processes) is switched off unless
``MLFLOW_SERVER_ENABLE_JOB_EXECUTION`` is set: training runs never use it.

Known server behaviour when the database goes away: ``/health`` keeps answering 200 (it does not
touch the database); API calls of a server worker that has already opened the store fail fast
with HTTP 500 and recover when the database is back; but a worker process that opens the store
for the first time while the database is down retries the connection for about 100 s
(``mlflow.store.db.utils.create_sqlalchemy_engine_with_retry``, 10 tries) before it answers 500.
:func:`wait_healthy` therefore also makes one API call (which opens the store), and clients
should keep ``MLFLOW_HTTP_REQUEST_TIMEOUT`` short (training degrades to untracked, see
:mod:`occprophet.tracking`).
"""

from __future__ import annotations

import errno
import getpass
import importlib.util
import os
import shlex
import socket
import sys
import time
import urllib.error
from dataclasses import dataclass, field
from pathlib import Path

from .storage import check_storage
from .tracking import (TrackingError, check_tracking, first_line, mlflow_ui_command,
                       resolve_tracking_uri, sqlite_path)
from .tracking.uri import auth_headers, http_get, is_http

__all__ = ["BackendStoreError", "ServerCommand", "normalize_backend_uri", "redact_uri",
           "check_backend_store", "server_command", "run_server", "wait_healthy"]

BACKEND_ENV = "MLFLOW_BACKEND_STORE_URI"  # read by `mlflow server` itself (click envvar)
JOBS_ENV = "MLFLOW_SERVER_ENABLE_JOB_EXECUTION"
DEFAULT_ARTIFACTS = "./mlartifacts"


class BackendStoreError(TrackingError):
    """The backend database cannot be used.  ``reason``: auth, missing-database, unreachable,
    driver or other."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


# ------------------------------------------------------------------------------------ URIs

def _url(uri: str):
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(uri)
    except (ArgumentError, ValueError) as err:
        # the URI may hold a password: name only its scheme
        scheme = uri.split(":", 1)[0] if ":" in uri else "(none)"
        raise BackendStoreError(f"backend store URI (scheme {scheme!r}) is not a SQLAlchemy URL: "
                                f"{first_line(err).split(':')[0]}; expected e.g. "
                                "postgresql://USER:PASSWORD@HOST:5432/DATABASE", "other") from None


def _is_postgres(url) -> bool:
    return url.get_backend_name() in ("postgresql", "postgres")


def normalize_backend_uri(uri: str) -> str:
    """``uri`` as ``mlflow server`` should get it (see the module docstring for the rules).

    Relative sqlite paths become absolute (as in :func:`occprophet.tracking.resolve_tracking_uri`);
    ``postgres://`` and a bare ``postgresql://`` become ``postgresql+psycopg2://`` when psycopg2 is
    installed.  http(s), ``file:`` and plain directories raise :class:`TrackingError`.
    """
    if not uri or not str(uri).strip():
        raise BackendStoreError(f"no backend store URI: pass --backend-store-uri or set {BACKEND_ENV}, "
                                "e.g. postgresql://USER:PASSWORD@HOST:5432/DATABASE", "other")
    uri = str(uri).strip()
    if uri.lower().startswith("postgres://"):  # Heroku-style alias SQLAlchemy rejects
        uri = "postgresql://" + uri[len("postgres://"):]
    if is_http(uri):
        raise TrackingError(f"{redact_uri(uri)} is a tracking server, not a backend store: give a "
                            "database URI such as postgresql://USER:PASSWORD@HOST:5432/DATABASE")
    uri = resolve_tracking_uri(uri)  # file stores rejected with advice, sqlite made absolute
    url = _url(uri)
    if url.drivername == "postgresql" and importlib.util.find_spec("psycopg2") is not None:
        uri = url.set(drivername="postgresql+psycopg2").render_as_string(hide_password=False)
    return uri


def redact_uri(uri: str) -> str:
    """``uri`` with its password replaced by ``***`` (unchanged when it has none)."""
    try:
        from sqlalchemy.engine import make_url
        url = make_url(uri)
    except Exception:  # noqa: BLE001 - not a SQLAlchemy URL: hide any userinfo wholesale
        scheme, sep, rest = uri.partition("://")
        if sep and "@" in rest.split("/", 1)[0]:
            return f"{scheme}://***@{rest.split('@', 1)[1]}"
        return uri
    return url.render_as_string(hide_password=True) if url.password is not None else uri


# ------------------------------------------------------------------------------- checking

@dataclass
class _Target:
    host: str
    port: int
    database: str
    user: str

    def __str__(self) -> str:
        return f"host {self.host}, port {self.port}, database {self.database!r}, user {self.user!r}"


def _pg_target(url) -> _Target:
    query = dict(url.query)
    user = url.username or os.environ.get("PGUSER") or getpass.getuser()
    host = url.host or query.get("host") or os.environ.get("PGHOST") or "local socket"
    port = url.port or query.get("port") or os.environ.get("PGPORT") or 5432
    return _Target(host=str(host), port=int(port), user=user,
                   database=url.database or os.environ.get("PGDATABASE") or user)


def _classify_pg(text: str, target: _Target) -> tuple[str, str]:
    """(reason, advice) of a libpq connection error message (English server messages)."""
    low = text.lower()
    if "password authentication failed" in low or "authentication failed" in low:
        return "auth", (f"authentication failed for user {target.user!r}: wrong password (or no "
                        "such user); check the password in the URI, PGPASSWORD or ~/.pgpass.")
    if "no password supplied" in low or "password is required" in low:
        return "auth", (f"authentication failed for user {target.user!r}: the server wants a "
                        "password and none was given (URI, PGPASSWORD or ~/.pgpass).")
    if "no pg_hba.conf entry" in low or "pg_hba.conf rejects" in low:
        return "auth", (f"authentication rejected by pg_hba.conf: user {target.user!r} may not "
                        f"connect from this host to database {target.database!r}.")
    if "role" in low and "does not exist" in low:
        return "auth", f"authentication failed: user (role) {target.user!r} does not exist."
    if "database" in low and "does not exist" in low:
        return "missing-database", (f"database {target.database!r} does not exist; create it, e.g. "
                                    f"`createdb -h {target.host} -p {target.port} -O {target.user} "
                                    f"{target.database}`.")
    if any(s in low for s in ("connection refused", "could not translate host name",
                              "timeout expired", "no route to host", "network is unreachable",
                              "could not connect", "connection timed out", "name or service not known",
                              "server closed the connection", "no such file or directory")):
        return "unreachable", (f"the PostgreSQL server at {target.host}:{target.port} is not "
                               "reachable; is it running, listening on that address "
                               "(listen_addresses) and not firewalled?")
    return "other", "the connection failed."


def _scrub(text: str, secret: str | None) -> str:
    # libpq never echoes the password; this is a second line of defence (a 1-2 character
    # password would only mangle the text)
    return text.replace(secret, "***") if secret and len(secret) >= 3 else text


def _check_postgres(uri: str, timeout_s: float) -> None:
    url = _url(uri)
    target = _pg_target(url)
    where = f"PostgreSQL backend store {redact_uri(uri)} ({target})"
    try:
        import psycopg2
    except ImportError:
        raise BackendStoreError(f"{where}: the psycopg2 driver is not installed; "
                                "pip install 'occprophet[server]' (psycopg2-binary)", "driver") from None
    kwargs = {k: (v[-1] if isinstance(v, tuple) else v) for k, v in dict(url.query).items()}
    kwargs.update({k: v for k, v in (("host", url.host), ("port", url.port), ("user", url.username),
                                     ("password", url.password), ("dbname", url.database))
                   if v is not None})
    kwargs.setdefault("connect_timeout", max(1, round(timeout_s)))
    try:
        psycopg2.connect(**kwargs).close()
    except psycopg2.Error as err:
        text = _scrub(" ".join(str(err).split()), url.password)
        reason, advice = _classify_pg(text, target)
        raise BackendStoreError(f"{where}: {advice} Server said: {text}", reason) from None


def _check_sqlalchemy(uri: str, timeout_s: float) -> None:
    import sqlalchemy

    url = _url(uri)
    where = f"backend store {redact_uri(uri)}"
    try:
        engine = sqlalchemy.create_engine(url)
    except Exception as err:  # noqa: BLE001 - e.g. a missing driver module
        raise BackendStoreError(f"{where}: {type(err).__name__}: {_scrub(first_line(err), url.password)}",
                                "driver") from None
    try:
        with engine.connect():
            pass
    except Exception as err:  # noqa: BLE001
        raise BackendStoreError(f"{where}: cannot connect: "
                                f"{_scrub(first_line(err), url.password)}", "other") from None
    finally:
        engine.dispose()


def check_backend_store(uri: str, timeout_s: float = 5.0) -> str:
    """Connect to the backend store once; returns the normalized URI or raises
    :class:`BackendStoreError` (PostgreSQL: the reason and host/port/database/user)."""
    uri = normalize_backend_uri(uri)
    if sqlite_path(uri) is not None:
        check_tracking(uri)  # creates / migrates the schema here, once
    elif _is_postgres(_url(uri)):
        _check_postgres(uri, timeout_s)
    else:
        _check_sqlalchemy(uri, timeout_s)
    return uri


# ---------------------------------------------------------------------------------- server

@dataclass
class ServerCommand:
    """``argv`` holds no password; the backend URI travels in ``env`` (added to os.environ)."""

    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)

    def __str__(self) -> str:  # what is safe to print or log
        shown = {k: redact_uri(v) if k == BACKEND_ENV else v for k, v in self.env.items()}
        return " ".join([*(f"{k}={shlex.quote(v)}" for k, v in shown.items()),
                         *(shlex.quote(a) for a in self.argv)])


def _artifacts(destination: str | Path) -> str:
    text = str(destination)
    if "://" in text or text.startswith("file:"):
        return text  # s3://, gs://, file:///abs ...: the server validates it
    return str(Path(text).expanduser().resolve())


def _prepare_artifacts(destination: str) -> None:
    """Refuse a destination the server could not write: every upload would answer 500 while
    ``/health`` says OK, and a training run would only log a warning."""
    if destination.startswith("s3://"):
        if importlib.util.find_spec("boto3") is None:  # MLflow's S3 artifact store is boto3
            raise TrackingError(f"--artifacts-destination {destination}: the MLflow server needs "
                                "boto3 for an S3 artifact store (pip install boto3)")
        check_storage(destination, "--artifacts-destination")
    if "://" in destination or destination.startswith("file:"):
        return
    path = Path(destination)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise TrackingError(f"--artifacts-destination {path}: cannot be created "
                            f"({err.strerror or err})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise TrackingError(f"--artifacts-destination {path}: not writable by this user")


def server_command(backend_store_uri: str, artifacts_destination: str | Path = DEFAULT_ARTIFACTS,
                   host: str = "127.0.0.1", port: int = 5000,
                   workers: int | None = None) -> ServerCommand:
    """The ``mlflow server`` invocation (built on :func:`occprophet.tracking.mlflow_ui_command`)."""
    uri = normalize_backend_uri(backend_store_uri)
    argv = mlflow_ui_command(uri, host=host, port=port,
                             artifacts_destination=_artifacts(artifacts_destination))
    i = argv.index("--backend-store-uri")
    del argv[i:i + 2]  # through the environment instead: argv is world-readable (ps)
    argv.append("--serve-artifacts")
    if workers is not None:
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        argv += ["--workers", str(workers)]
    env = {BACKEND_ENV: uri}
    if JOBS_ENV not in os.environ:
        env[JOBS_ENV] = "false"
    return ServerCommand(argv, env)


def run_server(backend_store_uri: str, artifacts_destination: str | Path = DEFAULT_ARTIFACTS,
               host: str = "127.0.0.1", port: int = 5000, workers: int | None = None,
               print_only: bool = False, check: bool = True, log=None) -> ServerCommand:
    """Check the database, then replace this process with ``mlflow server`` (signals such as
    Ctrl-C or a process manager's SIGTERM reach the server directly).  ``print_only``: build and
    return the command without checking or starting anything."""
    command = server_command(backend_store_uri, artifacts_destination, host, port, workers)
    if print_only:
        return command
    if check:
        check_backend_store(command.env[BACKEND_ENV])
    _prepare_artifacts(command.argv[command.argv.index("--artifacts-destination") + 1])
    if _port_in_use(host, port):
        raise TrackingError(f"cannot start the MLflow server on {host}:{port}: the port is in use "
                            "(another server?); choose --port")
    if log is not None:
        log(f"$ {command}")
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvpe(command.argv[0], command.argv, {**os.environ, **command.env})
    raise AssertionError("unreachable")  # pragma: no cover


def _port_in_use(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as err:  # anything else (a name, a privileged port): mlflow reports it
            return err.errno == errno.EADDRINUSE
    return False


def wait_healthy(url: str, timeout_s: float = 60.0, proc=None, api: bool = True) -> float:
    """Poll ``<url>/health`` until it answers 200; returns the seconds waited.

    ``api``: then also one experiments search, which opens the server's backend store (``/health``
    does not), so a broken database shows here.  ``proc`` (a ``subprocess.Popen``): stop early if
    it exited.  Raises :class:`TrackingError` on timeout, naming the URL and the last error.
    """
    url = url.rstrip("/")
    start = time.monotonic()
    deadline = start + timeout_s
    last = "no answer yet"
    while True:
        if proc is not None and proc.poll() is not None:
            raise TrackingError(f"MLflow server for {url} exited with code {proc.returncode} "
                                "before it became healthy")
        try:
            if http_get(url + "/health", 5.0, auth_headers()) == 200:
                break
        except (urllib.error.URLError, OSError) as err:
            last = str(getattr(err, "reason", err))
        if time.monotonic() > deadline:
            raise TrackingError(f"MLflow server {url} not healthy after {timeout_s:g} s "
                                f"(GET /health: {last})")
        time.sleep(0.5)
    if api:
        check_tracking(url, timeout_s=max(5.0, deadline - time.monotonic()))
    return time.monotonic() - start
