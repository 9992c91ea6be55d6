"""The cluster path end to end: `ray start --head` on loopback (token auth), `ray job submit`
of jobs/doctor.py (a training run, its resume and evaluation) and jobs/sweep.py, and cleanup of
exactly the processes this module started."""

import os
import secrets
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow import MlflowClient
from ports import allocate_ports
from process_groups import stop_group
from waiting import PATIENCE_S, exited, wait_for

# one xdist group per Ray module: its tests share one cluster, on one worker (README)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray-jobs")]
REPO = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).parent / "ray")


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("head")
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16),
           "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}  # SIGTERM at teardown: stop, not drain 30 s
    port, dashboard, agent, agent_grpc, runtime_env, metrics = allocate_ports(6)
    log = open(tmp_path / "head.log", "w")
    # every port our own: the agent's default HTTP port (52365) may belong to another cluster
    # on this machine, and an agent that cannot bind it stays up without its job service, so
    # every submission would answer "No available agent"
    proc = subprocess.Popen(
        [RAY, "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
         "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard}", "--num-cpus=2",
         f"--dashboard-agent-listen-port={agent}", f"--dashboard-agent-grpc-port={agent_grpc}",
         f"--runtime-env-agent-port={runtime_env}", f"--metrics-export-port={metrics}",
         "--disable-usage-stats"],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    address = f"http://127.0.0.1:{dashboard}"
    wait_for("the Ray head to answer `ray job list`",
             lambda: subprocess.run([RAY, "job", "list", "--address", address], env=env,
                                    capture_output=True, text=True).returncode == 0,
             died=exited(proc, "the head's `ray start`"),
             log=lambda: (tmp_path / "head.log").read_text()[-2000:], poll_s=2)
    yield address, env
    stop_group(proc)  # exactly what this test started: the `ray start --block` group


def _submit(submit: list[str], env: dict) -> subprocess.CompletedProcess:
    """``ray job submit``, again while the head says its job agent has not registered yet (it
    answers ``ray job list`` before the node's agent takes submissions; seconds under load)."""
    def submitted():
        done = subprocess.run(submit, env=env, capture_output=True, text=True, timeout=PATIENCE_S)
        return None if "No available agent" in done.stderr else [done]

    return wait_for("the head's job agent to take a submission", submitted, poll_s=3)[0]


def test_ray_job_submit_runs_a_sweep(head, tmp_path):
    """jobs/sweep.py as a Ray job: the driver joins through RAY_ADDRESS and runs Tune there."""
    address, env = head
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    submit = [RAY, "job", "submit", "--address", address, "--working-dir", str(REPO), "--",
              sys.executable, "jobs/sweep.py", "tune_spaces/components.yaml", "--preset",
              "cpu-smoke", "--only", "full", "--max-steps", "2",
              "--set", "train.val_every=2", "--set", "data.train_sequences=4",
              "--set", "data.val_sequences=1", "--set", "train.figures=false", "--workers", "1",
              "--cpus-per-worker", "1", "--gpus-per-worker", "0",
              "--storage", str(tmp_path / "sweeps"), "--mlflow-uri", uri]
    done = _submit(submit, env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "| OccProphet | 1/1 |" in done.stdout
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("occprophet").experiment_id])
    parents = [r for r in runs if r.data.tags.get("occprophet.role") == "sweep"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parents[0].info.run_id]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED" and len(children) == 1
    assert parents[0].data.tags["occprophet.storage"].startswith(str(tmp_path / "sweeps"))


def test_the_doctor_as_a_ray_job_passes_and_names_a_failing_step(head, tmp_path):
    """`ray job submit -- occprophet doctor --quick`: the real training path on the cluster
    (a Ray Train run from a submitted job, its resume, evaluate, MLflow runs tagged with the
    submission), one table, exit 0; then the same with a training config no worker can run:
    that row FAILs with a one-line reason (before any worker starts), what needs it is
    skipped, exit 1.  (jobs/train.py is the same two-line entrypoint for `occprophet train`.)"""
    address, env = head
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    submit = [RAY, "job", "submit", "--address", address, "--working-dir", str(REPO), "--",
              sys.executable, "jobs/doctor.py", "--quick", "--mlflow-uri", uri,
              "--storage", str(tmp_path / "doctor")]
    done = _submit(submit, env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    table, rows = _doctor_table(done.stdout)
    for check in ("ray cluster", "mlflow store", "train (Ray Train)", "mlflow run",
                  "resume from checkpoint", "evaluate checkpoint", "generators in checkpoints",
                  "data path"):
        assert rows[check][0] == "pass", table
    assert "all checks passed" in table and "FAIL" not in table
    assert "relative gap 0.0e+00" in rows["resume from checkpoint"][1]  # CPU kernels: exact
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("occprophet-doctor").experiment_id])
    assert sorted(r.info.status for r in runs) == ["FINISHED", "FINISHED"]
    assert {r.data.tags.get("occprophet.resumed_from_step") for r in runs} == {None, "2"}
    assert all(r.data.tags.get("ray_submission_id", "").startswith("raysubmit_") for r in runs)
    # without the token the cluster refuses the client
    anonymous = {k: v for k, v in env.items() if k != "RAY_AUTH_TOKEN"}
    refused = subprocess.run([RAY, "job", "list", "--address", address], env=anonymous,
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode != 0

    failing = _submit(submit[:-4] + ["--set", "train.batch_size=1000", "--mlflow-uri", uri,
                                     "--storage", str(tmp_path / "doctor-failing")], env)
    assert failing.returncode != 0
    table, rows = _doctor_table(failing.stdout)
    status, reason = rows["train (Ray Train)"]
    assert status == "FAIL" and "fewer than train.batch_size=1000 per worker" in reason, table
    assert "\n" not in reason
    assert rows["resume from checkpoint"][0] == rows["evaluate checkpoint"][0] == "skip"
    assert rows["ray cluster"][0] == rows["mlflow store"][0] == "pass"
    assert "FAILED: train (Ray Train)" in table


def _doctor_table(stdout: str) -> tuple[str, dict[str, tuple[str, str]]]:
    """The doctor's table in a job's output and its rows: check -> (status, detail)."""
    import re

    table = stdout[stdout.index("check "):]
    rows = {}
    for line in table.splitlines()[2:]:
        match = re.match(r"^(.+?)\s+(pass|FAIL|warn|skip|info)\s+[\d.]+\s+(.*)$", line)
        if match:
            rows[match.group(1)] = (match.group(2), match.group(3))
    return table, rows
