"""Object storage end to end, against a real S3-compatible server (moto_server on loopback):
training stored in a bucket and resumed, evaluation of a bucket checkpoint, a sweep in a
bucket, the team MLflow server with an S3 artifact store, the one-line errors for a missing
bucket, missing credentials, an endpoint that does not answer and a server without boto3, and
a run whose artifacts fail to log saying so in its summary.

The module shares one moto_server, one MLflow server (sqlite backend, artifacts in the bucket)
and one 2-CPU Ray cluster.  Credentials and the endpoint reach everything (this process, the
Ray workers, the MLflow server) through the standard AWS environment, set for the module before
any of them starts.  The error cases run first, before the cluster exists.
"""

import json
import os
import subprocess
import sys
from pathlib import Path
from urllib.error import URLError
from urllib.request import urlopen

import pytest
import ray
from mlflow import MlflowClient
from ports import allocate_ports
from process_groups import stop_group

from occprophet.cli import main
from occprophet.config import load_config
from occprophet.mlflow_server import wait_healthy
from occprophet.train.driver import RunSpec, format_summary, run_training
from occprophet.train.ray_env import start_local_ray
from waiting import exited, wait_for

# one xdist group per Ray module: its tests share one cluster, on one worker (README)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray-s3")]
REPO = Path(__file__).resolve().parents[1]
SECRET = "dummy-secret-never-printed"  # asserted absent from every output
SCORE = "val/iou_f_pooled/gmo"
# the smallest real training: cpu-smoke, 4 train sequences, one validation on 1 at step 2
TINY = ["--preset", "cpu-smoke", "--set", "data.train_sequences=4", "--set", "data.val_sequences=1",
        "--set", "train.val_every=2", "--max-steps", "2", "--workers", "1"]
OVERRIDES = {"data.train_sequences": 4, "data.val_sequences": 1, "train.val_every": 2,
             "train.max_steps": 2}


def _answers(url: str) -> bool:
    try:
        with urlopen(url, timeout=2):
            return True
    except URLError as err:  # an HTTP error status is an answer too
        return hasattr(err, "code")
    except OSError:
        return False


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """moto_server on a free loopback port, buckets ``runs`` and ``art``, and the AWS
    environment pointing at it (a developer's own ~/.aws is kept out)."""
    root = tmp_path_factory.mktemp("s3")
    port = allocate_ports(1)[0]
    url = f"http://127.0.0.1:{port}"
    with pytest.MonkeyPatch.context() as env:
        for key, value in {"AWS_ACCESS_KEY_ID": "dummy-key-id", "AWS_SECRET_ACCESS_KEY": SECRET,
                           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": url,
                           "AWS_EC2_METADATA_DISABLED": "true",
                           "AWS_CONFIG_FILE": str(root / "no-config"),
                           "AWS_SHARED_CREDENTIALS_FILE": str(root / "no-credentials")}.items():
            env.setenv(key, value)
        for key in ("AWS_PROFILE", "AWS_ENDPOINT_URL_S3", "MLFLOW_S3_ENDPOINT_URL"):
            env.delenv(key, raising=False)
        log = open(root / "moto.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            wait_for(f"moto_server to answer on {url}", lambda: _answers(url),
                     died=exited(proc, "moto_server"), log=lambda: (root / "moto.log").read_text()[-2000:])
            import boto3
            for bucket in ("runs", "art"):
                boto3.client("s3").create_bucket(Bucket=bucket)
            yield url
        finally:
            stop_group(proc)
            log.close()


def _keys(bucket: str, prefix: str = "") -> list[str]:
    import boto3
    pages = boto3.client("s3").get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
    return [obj["Key"] for page in pages for obj in page.get("Contents", [])]


@pytest.fixture(scope="module")
def server_process(s3, tmp_path_factory):
    """`occprophet mlflow-server` with its artifacts in s3://art/mlflow, started (not awaited)."""
    root = tmp_path_factory.mktemp("mlflow-server")
    port = allocate_ports(1)[0]
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "occprophet.cli", "mlflow-server", "--backend-store-uri",
         f"sqlite:///{root / 'server.db'}", "--artifacts-destination", "s3://art/mlflow",
         "--port", str(port), "--workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=root)
    yield f"http://127.0.0.1:{port}", proc, root / "server.log"
    stop_group(proc)
    log.close()


@pytest.fixture(scope="module")
def cluster(s3, server_process):
    """The module's Ray cluster, started once the AWS environment is set (its workers inherit
    it) and while the MLflow server boots."""
    os.environ.setdefault("RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS", "0")
    yield start_local_ray(2, object_store_mb=256, log_to_driver=False)
    ray.shutdown()
    os.environ.pop("RAY_API_SERVER_ADDRESS", None)


@pytest.fixture(scope="module")
def server(server_process, cluster):
    url, proc, log = server_process
    try:
        wait_healthy(url, timeout_s=300, proc=proc)
    except Exception:
        pytest.fail("the MLflow server did not come up:\n" + log.read_text()[-3000:])
    return url


@pytest.fixture(scope="module")
def trained(server):
    """Two steps of cpu-smoke stored in s3://runs/occ, tracked by the server."""
    spec = RunSpec(name="e1", storage="s3://runs/occ", tracking_uri=server, max_failures=0)
    return run_training(load_config("cpu-smoke", OVERRIDES), spec)


def _fails(capsys, argv: list[str], needle: str) -> str:
    """``occprophet <argv>`` in this process: exit 2 and one line on stderr holding ``needle``."""
    capsys.readouterr()
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2 and needle in err, (code, out, err)
    assert len(err.strip().splitlines()) == 1 and SECRET not in out + err, err
    return err.strip()


# ------------------------------------------------------------------- before any cluster starts

def test_unusable_storage_is_one_line_and_exit_2_before_ray_starts(s3, tmp_path, capsys, monkeypatch):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(uri).search_experiments()  # create the store now: its INFO lines are not ours
    train = ["train", *TINY, "--mlflow-uri", uri, "--name", "bad"]
    server = ["mlflow-server", "--backend-store-uri", uri, "--port", str(allocate_ports(1)[0])]
    _fails(capsys, [*train, "--storage", "s3://no-such-bucket/occ"],
           "--storage s3://no-such-bucket/occ: bucket 'no-such-bucket' does not exist")
    _fails(capsys, ["sweep", str(REPO / "tune_spaces" / "components.yaml"), "--preset", "cpu-smoke",
                    "--storage", "s3://no-such-bucket/sweeps", "--mlflow-uri", uri],
           "--storage s3://no-such-bucket/sweeps: bucket 'no-such-bucket' does not exist")
    _fails(capsys, ["evaluate", "--checkpoint", "s3://runs/none/checkpoint_step=0000002"],
           "checkpoint s3://runs/none/checkpoint_step=0000002 does not exist")
    _fails(capsys, ["evaluate", "--checkpoint", "s3://no-such-bucket/e1/checkpoint_step=0000002"],
           "bucket 'no-such-bucket' does not exist")
    _fails(capsys, [*server, "--artifacts-destination", "s3://no-such-bucket/mlflow"],
           "--artifacts-destination s3://no-such-bucket/mlflow: bucket 'no-such-bucket' does not exist")
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "boto3", None)  # as where boto3 is not installed
        _fails(capsys, [*server, "--artifacts-destination", "s3://art/mlflow"], "needs boto3")
    with monkeypatch.context() as m:
        m.delenv("AWS_ACCESS_KEY_ID")
        m.delenv("AWS_SECRET_ACCESS_KEY")
        _fails(capsys, [*train, "--storage", "s3://runs/occ"],
               "--storage s3://runs/occ: no AWS credentials found")
        _fails(capsys, [*server, "--artifacts-destination", "s3://art/mlflow"],
               "--artifacts-destination s3://art/mlflow: no AWS credentials found")
    with monkeypatch.context() as m:
        down = f"http://127.0.0.1:{allocate_ports(1)[0]}"  # nothing listens there
        m.setenv("AWS_ENDPOINT_URL", down)
        _fails(capsys, [*train, "--storage", "s3://runs/occ"],
               f"--storage s3://runs/occ: the object store at {down} does not answer")
    assert not ray.is_initialized()  # every check ran before Ray would start
    assert _keys("runs") == []  # and wrote nothing


# --------------------------------------------------------------------- training in a bucket

def test_training_in_a_bucket_prints_uris_and_resumes(trained, server, capsys):
    assert trained["error"] is None and trained["steps"] == 2 and trained["tracking_error"] is None
    assert trained["storage"] == "s3://runs/occ/e1"
    assert trained["best_checkpoint"] == trained["latest_checkpoint"] == \
        "s3://runs/occ/e1/checkpoint_step=0000002"
    assert "s3://runs/occ/e1/checkpoint_step=0000002" in format_summary(trained)
    assert "occ/e1/checkpoint_step=0000002/state.pt" in _keys("runs", "occ/e1/")
    run = MlflowClient(server).get_run(trained["mlflow_run_id"])
    assert run.data.tags["occprophet.storage"] == "s3://runs/occ"
    # the same command again resumes from the bucket (nothing left to train) in the same run
    capsys.readouterr()
    assert main(["train", *TINY, "--storage", "s3://runs/occ", "--name", "e1", "--mlflow-uri", server,
                 "--max-failures", "0"]) == 0, capsys.readouterr().err[-3000:]
    printed = capsys.readouterr().out
    assert "checkpoints  s3://runs/occ/e1\n" in printed
    assert "best         s3://runs/occ/e1/checkpoint_step=0000002\n" in printed
    resumed = MlflowClient(server).get_run(trained["mlflow_run_id"])
    assert resumed.data.tags["occprophet.resumed_from_step"] == "2"


def _evaluate(capsys, *args: str) -> dict:
    capsys.readouterr()
    assert main(["evaluate", *args, "--json"]) == 0, capsys.readouterr().err[-2000:]
    return json.loads(capsys.readouterr().out)


def test_evaluate_the_printed_bucket_checkpoint(trained, capsys):
    """The checkpoint URI the summary printed, pasted into evaluate, scores what the validation
    during training scored."""
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", trained["best_checkpoint"], "--json"]) == 0, \
        capsys.readouterr().err[-2000:]
    result = json.loads(capsys.readouterr().out)
    assert result["source"] == "model" and result["sequences"] == 1
    assert result["metrics"]["iou_f_pooled/gmo"] == pytest.approx(trained["metrics"][SCORE], rel=1e-5)


def test_the_servers_artifacts_live_in_the_bucket(trained, server, tmp_path):
    """A client with only the tracking URI downloads the pictures and the best checkpoint; the
    server keeps them in s3://art/mlflow."""
    from occprophet.train.steps import load_model

    client, run_id = MlflowClient(server), trained["mlflow_run_id"]
    assert client.get_run(run_id).info.artifact_uri.startswith("mlflow-artifacts:")
    pictures = [a.path for a in client.list_artifacts(run_id, "forecasts")]
    assert pictures == ["forecasts/step_0000002.png"]
    picture = Path(client.download_artifacts(run_id, pictures[0], str(tmp_path)))
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _, _, meta = load_model(client.download_artifacts(run_id, "best_checkpoint", str(tmp_path)))
    assert meta["step"] == 2  # the weights of the bucket's best checkpoint, step 2
    keys = _keys("art", "mlflow/")
    for name in ("forecasts/step_0000002.png", "best_checkpoint/weights.pt", "config.yaml"):
        assert any(k.endswith(f"/{run_id}/artifacts/{name}") for k in keys), (name, keys)


# ----------------------------------------------------------------------------- a sweep

def test_sweep_in_a_bucket(cluster, server, capsys):
    """One row (a trial's storage, checkpoints and the table are the same for every row; several
    trials at once are covered on local storage in test_sweep.py, each costing ~40 core-s)."""
    capsys.readouterr()
    code = main(["sweep", str(REPO / "tune_spaces" / "components.yaml"), *TINY, "--only", "full",
                 "--set", "train.figures=false", "--cpus-per-worker", "1",
                 "--gpus-per-worker", "0", "--max-failures", "0", "--name", "s3-sweep",
                 "--storage", "s3://runs/sweeps", "--mlflow-uri", server, "--json"])
    out = capsys.readouterr().out
    assert code == 0, out[-3000:]
    summary = json.loads(out[out.index("\n{") + 1:])
    assert summary["status"] == "FINISHED" and summary["trials"] == 1 and summary["errors"] == []
    assert summary["untracked"] == []  # the trial's artifacts reached the bucket via the server
    assert summary["storage"] == "s3://runs/sweeps/s3-sweep"
    assert "table s3://runs/sweeps/s3-sweep/table.md;" in out
    stored = _keys("runs", "sweeps/s3-sweep/")
    assert {"sweeps/s3-sweep/table.md", "sweeps/s3-sweep/table.csv"} <= set(stored)
    assert "sweeps/s3-sweep/train_runs/s3-sweep-full-s2/checkpoint_step=0000002/state.pt" in stored
    parent = MlflowClient(server).get_run(summary["parent_run_id"])
    assert parent.data.tags["occprophet.storage"] == "s3://runs/sweeps/s3-sweep"


# ------------------------------------------------------------------ artifacts that fail to log

def test_a_run_whose_artifacts_fail_to_log_says_so_and_trains_on(cluster, tmp_path, capsys):
    """An experiment whose artifact root is a missing bucket: every upload fails in the worker;
    training finishes, exit 0, and the summary names what the run lacks."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(uri).create_experiment("broken", artifact_location="s3://no-such-bucket/mlflow")
    capsys.readouterr()
    code = main(["train", *TINY, "--set", "train.figures=false", "--storage", str(tmp_path / "ray"),
                 "--name", "lost-artifacts", "--mlflow-uri", uri, "--experiment", "broken",
                 "--max-failures", "0"])
    out = capsys.readouterr().out
    assert code == 0, out[-3000:]
    assert "lost-artifacts: 2 steps" in out
    assert "NOT TRACKED  MLflow logging failed in log_config()" in out, out
    assert (tmp_path / "ray" / "lost-artifacts" / "checkpoint_step=0000002" / "state.pt").exists()
