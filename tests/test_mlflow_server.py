"""The team MLflow server end to end: a real PostgreSQL (initdb into a temp dir), `occprophet
mlflow-server` on it with artifacts served through the server, then training and a sweep logging
over HTTP, the failure messages, and a database outage in the middle of a training run.

The tests run in file order and share one PostgreSQL and one server; the outage test stops and
restarts PostgreSQL, so it comes last.  Everything this module starts runs in its own process
group (or is a `pg_ctl`-managed postmaster) and is stopped at the end.
"""

import glob
import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient
from ports import allocate_ports
from process_groups import stop_group

from occprophet.cli import main
from occprophet.mlflow_server import BackendStoreError, check_backend_store, wait_healthy
from occprophet.tracking import TrackingError, check_tracking

# one xdist group per Ray module: its tests share one cluster, on one worker (README)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray-mlflow")]
REPO = Path(__file__).resolve().parents[1]
OCCPROPHET = [sys.executable, "-m", "occprophet.cli"]
SCORE = "val/iou_f_pooled/gmo"
# the smallest real training: cpu-smoke, 4 train sequences, validation on 1
TINY = ["--preset", "cpu-smoke", "--set", "data.train_sequences=4", "--set", "data.val_sequences=1"]


def _free_port() -> int:
    return allocate_ports(1)[0]


def _pg_bin() -> Path | None:
    """Directory of initdb/pg_ctl: PATH (following a symlink such as /usr/local/bin/initdb),
    else the newest /usr/lib/postgresql/*/bin."""
    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                      key=lambda p: int(re.sub(r"\D", "", Path(p).parts[-3]) or 0))
    return Path(versions[-1]).parent if versions else None


class Postgres:
    """A throwaway PostgreSQL cluster on 127.0.0.1:<port> (as the `postgres` user when root:
    initdb refuses to run as root)."""

    def __init__(self, bindir: Path):
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="occprophet-pg-"))  # /tmp: short socket path,
        self.data = self.root / "data"                               # traversable by postgres
        self.port = _free_port()
        self.superpass = secrets.token_hex(8)
        self.user, self.password, self.database = "mlflow_team", secrets.token_hex(8), "mlflow_team"
        self.prefix: list[str] = []
        if os.geteuid() == 0:
            if subprocess.run(["id", "postgres"], capture_output=True).returncode != 0:
                subprocess.run(["useradd", "--system", "--no-create-home", "postgres"], check=True)
            shutil.chown(self.root, "postgres")
            self.prefix = ["runuser", "-u", "postgres", "--"]

    def _run(self, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run([*self.prefix, *argv], capture_output=True, text=True, timeout=timeout)

    def init(self) -> None:
        pwfile = self.root / "pw"
        pwfile.write_text(self.superpass + "\n")
        if self.prefix:
            shutil.chown(pwfile, "postgres")
        done = self._run(str(self.bindir / "initdb"), "-D", str(self.data), "-U", "postgres",
                         "--pwfile", str(pwfile), "-A", "scram-sha-256", "-E", "UTF8", "--no-sync")
        assert done.returncode == 0, done.stdout + done.stderr
        pwfile.unlink()

    def start(self) -> None:
        options = (f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off "
                   "-c full_page_writes=off -c synchronous_commit=off")
        done = self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-l",
                         str(self.root / "postgres.log"), "-w", "-t", "60", "-o", options, "start")
        assert done.returncode == 0, done.stdout + done.stderr + self.log()

    def stop(self) -> None:
        self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop")

    def running(self) -> bool:
        return self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "status").returncode == 0

    def create_user_and_database(self) -> None:
        import psycopg2
        conn = psycopg2.connect(host="127.0.0.1", port=self.port, user="postgres",
                                password=self.superpass, dbname="postgres")
        conn.autocommit = True
        with conn.cursor() as cur:
            cur.execute(f"CREATE ROLE {self.user} LOGIN PASSWORD %s", (self.password,))
            cur.execute(f"CREATE DATABASE {self.database} OWNER {self.user}")
        conn.close()

    def uri(self, password: str | None = None) -> str:
        return (f"postgresql://{self.user}:{password or self.password}@127.0.0.1:{self.port}/"
                f"{self.database}")

    def log(self) -> str:
        path = self.root / "postgres.log"
        return path.read_text()[-3000:] if path.exists() else ""


@pytest.fixture(scope="module")
def postgres():
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip("PostgreSQL not installed: no initdb on PATH or in /usr/lib/postgresql/*/bin "
                    "(apt-get install postgresql; .ci/run does this)")
    pg = Postgres(bindir)
    try:
        pg.init()
        pg.start()
        pg.create_user_and_database()
        yield pg
    finally:
        if pg.data.exists() and pg.running():
            pg.stop()
        shutil.rmtree(pg.root, ignore_errors=True)


def _pgid(proc_dir: Path) -> int | None:
    try:
        return int((proc_dir / "stat").read_text().rsplit(")", 1)[1].split()[2])
    except (OSError, IndexError, ValueError):
        return None


@pytest.fixture(scope="module")
def server(postgres, tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow-server")
    port = _free_port()
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [*OCCPROPHET, "mlflow-server", "--backend-store-uri", postgres.uri(), "--artifacts-destination",
         str(root / "artifacts"), "--port", str(port), "--workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=root)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, timeout_s=120, proc=proc)
    except Exception:
        stop_group(proc)
        pytest.fail("the MLflow server did not come up:\n" + (root / "server.log").read_text()[-3000:])
    yield url, root, proc
    stop_group(proc)
    log.close()


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("MLFLOW_TRACKING_", "RAY_ADDRESS"))}
    return {**env, "RAY_USAGE_STATS_ENABLED": "0", "PYTHONUNBUFFERED": "1", **extra}


def _run(argv: list[str], cwd: Path, env: dict | None = None,
         timeout: float = 400) -> subprocess.CompletedProcess:
    """Run ``occprophet <argv>`` in its own process group, then kill whatever of the group is
    left (an embedded Ray's raylet, GCS, workers share the driver's group)."""
    proc = subprocess.Popen([*OCCPROPHET, *argv], cwd=cwd, env=env or _env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        stop_group(proc)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


# ------------------------------------------------------------------------- failure messages

def test_wrong_database_password_fails_clearly(postgres, tmp_path, capsys):
    wrong = "not-" + postgres.password
    done = _run(["mlflow-server", "--backend-store-uri", postgres.uri(wrong), "--port",
                 str(_free_port())], tmp_path, timeout=120)
    out = done.stdout + done.stderr
    assert done.returncode == 2, out
    assert "authentication failed" in out and f"user '{postgres.user}'" in out, out
    assert f"port {postgres.port}" in out and f"database '{postgres.database}'" in out
    assert wrong not in out and postgres.password not in out  # never the password
    assert "Traceback" not in out
    # in process from here (a subprocess costs seconds of imports)
    # a missing database is told apart from a wrong password
    with pytest.raises(BackendStoreError, match="'no_such_db' does not exist") as err:
        check_backend_store(postgres.uri().rsplit("/", 1)[0] + "/no_such_db")
    assert err.value.reason == "missing-database" and postgres.password not in str(err.value)
    assert check_backend_store(postgres.uri()).startswith("postgresql+psycopg2://")
    # --print-only shows the command with the password hidden and starts nothing
    assert main(["mlflow-server", "--print-only", "--backend-store-uri", postgres.uri(),
                 "--artifacts-destination", str(tmp_path / "art")]) == 0
    shown = capsys.readouterr()
    assert "--serve-artifacts" in shown.out and "--host 127.0.0.1" in shown.out
    assert postgres.password not in shown.out + shown.err and not (tmp_path / "art").exists()


def test_unreachable_tracking_server_fails_fast(tmp_path):
    uri = f"http://127.0.0.1:{_free_port()}"  # nothing listens there
    start = time.monotonic()
    done = _run(["train", *TINY, "--max-steps", "2", "--workers", "1", "--storage",
                 str(tmp_path / "ray"), "--mlflow-uri", uri], tmp_path, timeout=120)
    assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-2000:]
    assert uri in done.stderr and "not reachable" in done.stderr
    assert time.monotonic() - start < 60  # before Ray starts
    assert not (tmp_path / "ray").exists()


# ---------------------------------------------------------------- training and sweep over HTTP

def test_sweep_trains_and_logs_parent_and_child_runs_over_http_into_postgres(server, postgres, tmp_path):
    """A one-trial sweep through the CLI: the parent and the trial's training run, their params,
    metrics and checkpoint artifacts all go through the tracking server into PostgreSQL and the
    server's artifact store (a plain training run logs through the same tracker)."""
    url, root, proc = server
    done = _run(
        ["sweep", str(REPO / "tune_spaces" / "representation.yaml"), *TINY,
         "--only", "e4a", "--max-steps", "2", "--set", "train.val_every=2",
         "--workers", "1", "--cpus-per-worker", "1", "--gpus-per-worker", "0",
         "--name", "team-sweep",
         "--storage", str(tmp_path / "sweeps"), "--mlflow-uri", url], tmp_path, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    client = MlflowClient(url)  # REST only: nothing reads the database or the files directly
    exp = client.get_experiment_by_name("occprophet")
    parents = client.search_runs([exp.experiment_id], "tags.`occprophet.role` = 'sweep'")
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0].info.run_id
    children = client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent}'")
    assert len(children) == 1  # one trial: several at once are covered on sqlite (test_sweep)
    run = children[0]
    assert run.info.status == "FINISHED" and SCORE in run.data.metrics
    assert run.data.params["model.representation"] == "e4a"
    assert run.data.params["model.backbone"] == "r18"
    assert run.data.params["data.train_sequences"] == "4" and run.data.tags["preset"] == "cpu-smoke"
    assert run.info.artifact_uri.startswith("mlflow-artifacts:")  # served by the server
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"best_checkpoint", "config.yaml"} <= artifacts
    best = {a.path for a in client.list_artifacts(run.info.run_id, "best_checkpoint")}
    assert "best_checkpoint/weights.pt" in best
    # and it really is PostgreSQL and the server's artifact destination that hold it
    import psycopg2
    with psycopg2.connect(host="127.0.0.1", port=postgres.port, user=postgres.user,
                          password=postgres.password, dbname=postgres.database) as conn:
        with conn.cursor() as cur:
            cur.execute("SELECT status FROM runs WHERE run_uuid = %s", (run.info.run_id,))
            assert cur.fetchone() == ("FINISHED",)
    assert list((root / "artifacts").glob(f"*/{run.info.run_id}/artifacts/best_checkpoint/weights.pt"))
    # the database password is in no server process's command line (it travels in the environment)
    group = [d for d in Path("/proc").glob("[0-9]*") if _pgid(d) == proc.pid]
    assert group and all(postgres.password not in (d / "cmdline").read_text(errors="replace")
                         for d in group)


# ------------------------------------------------------------------- database outage mid-run

def _checkpoints(run_dir: Path) -> list[int]:
    return sorted(int(p.name.split("=")[1]) for p in run_dir.glob("checkpoint_step=*")
                  if any(p.iterdir()))


def test_database_outage_mid_run_degrades_tracking_not_training(server, postgres, tmp_path):
    url, _, _ = server
    storage = tmp_path / "ray"
    # fail a tracking call in seconds, not after MLflow's 7 retries with backoff
    env = _env(MLFLOW_HTTP_REQUEST_MAX_RETRIES="0", MLFLOW_HTTP_REQUEST_TIMEOUT="10")
    log = open(tmp_path / "train.log", "w")
    proc = subprocess.Popen(
        [*OCCPROPHET, "train", *TINY, "--set", "data.train_sequences=8", "--max-steps", "6",
         "--set", "train.val_every=2", "--set", "train.keep_checkpoints=3", "--workers", "1",
         "--name", "outage", "--storage", str(storage), "--mlflow-uri", url],
        cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not _checkpoints(storage / "outage") and time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "train.log").read_text()[-3000:]
            time.sleep(0.2)
        assert _checkpoints(storage / "outage"), "no checkpoint appeared"
        postgres.stop()
        rc = proc.wait(timeout=300)
        # a client now hears that the server is up but its database is not
        with pytest.raises(TrackingError, match="health check passed.*backend store"):
            check_tracking(url, timeout_s=10)
    finally:
        stop_group(proc)
        log.close()
        if not postgres.running():
            postgres.start()
    out = (tmp_path / "train.log").read_text()
    assert rc == 0, out[-4000:]
    assert "outage: 6 steps" in out and "MLflow run 'outage' not looked up" in out
    assert _checkpoints(storage / "outage") == [2, 4, 6]
    # one warning from the tracker, then silence (later logging calls are skipped)
    assert out.count("training continues without tracking") == 1, out[-4000:]
    # PostgreSQL is back: the same server answers again; the run was never marked finished
    client = MlflowClient(url)
    exp = client.get_experiment_by_name("occprophet")
    runs = client.search_runs([exp.experiment_id], "tags.`occprophet.run_name` = 'outage'")
    assert len(runs) == 1 and runs[0].info.status == "RUNNING"
