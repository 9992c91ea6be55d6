"""Training through the real Ray Train TorchTrainer (2 CPU workers, gloo DDP) into a real MLflow
sqlite store: tracking contents, worker-kill fault tolerance and resume of a stopped run (one
run through both), a permanent error that no restart cures."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import ray
from mlflow import MlflowClient

from occprophet.config import load_config
from occprophet.tracking import STARTS_TAG, find_runs
from occprophet.tracking.runs import run_name_filter
from occprophet.train.failures import PermanentTrainingError
from occprophet.train.driver import RunSpec, run_training
from occprophet.train.ray_env import start_local_ray, worker_env
from waiting import PATIENCE_S, exited, wait_for

# one xdist group per Ray module: its tests share one cluster, on one worker (README)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray-train")]

OVERRIDES = {"data.train_sequences": 12, "data.val_sequences": 2, "train.max_steps": 6,
             "train.val_every": 2, "train.log_every": 2, "train.warmup_iters": 2}
SCORE = "val/iou_f_pooled/gmo"
#: the runs that only compare numbers with the reference (which draws them) draw no pictures
NO_FIGURES = {**OVERRIDES, "train.figures": False}


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS", "0")
    yield start_local_ray(2, object_store_mb=256, log_to_driver=False)
    ray.shutdown()
    os.environ.pop("RAY_API_SERVER_ADDRESS", None)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    return root, f"sqlite:///{root / 'mlflow.db'}"


@pytest.fixture(scope="module")
def reference(cluster, store):
    """One uninterrupted 2-worker run; the other tests compare against it."""
    root, uri = store
    cfg = load_config("cpu-smoke", OVERRIDES)
    spec = RunSpec(name="reference", workers=2, storage=str(root / "ray"), tracking_uri=uri,
                   max_failures=0)
    return run_training(cfg, spec)


def test_workers_of_the_embedded_cluster_inherit_the_environment(cluster):
    """No runtime_env for a cluster this process started (Ray would spawn every worker through
    its runtime-env setup): its processes inherited the Ray defaults, the preemption watcher off."""
    assert worker_env() == {}
    seen = ray.get(ray.remote(lambda: {k: os.environ.get(k) for k in (
        "RAY_TRAIN_ENABLE_PRINT_PATCH", "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER")}).remote())
    assert seen == {"RAY_TRAIN_ENABLE_PRINT_PATCH": "0", "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0"}


def test_two_workers_train_and_log_everything_to_mlflow(reference, store):
    _, uri = store
    assert reference["error"] is None and reference["steps"] == 6
    run = MlflowClient(uri).get_run(reference["mlflow_run_id"])
    params, metrics = run.data.params, run.data.metrics
    assert params["model.backbone"] == "r18" and params["data.train_sequences"] == "12"
    assert float(params["complexity.params_m"]) > 1 and float(params["complexity.macs_g"]) > 0
    assert float(params["complexity.flops_g"]) == pytest.approx(2 * float(params["complexity.macs_g"]),
                                                                rel=0.01)
    for key in (SCORE, "val/iou_c/gmo", "val/iou_f/gmo", "train/loss", "perf/samples_per_s"):
        assert key in metrics, key
    assert run.data.tags["preset"] == "cpu-smoke" and run.data.tags["occprophet.workers"] == "2"
    history = MlflowClient(uri).get_metric_history(run.info.run_id, SCORE)
    assert sorted(m.step for m in history) == [2, 4, 6]
    artifacts = {a.path for a in MlflowClient(uri).list_artifacts(run.info.run_id)}
    assert {"config.yaml", "forecasts", "best_checkpoint"} <= artifacts
    best = {a.path for a in MlflowClient(uri).list_artifacts(run.info.run_id, "best_checkpoint")}
    assert {"best_checkpoint/weights.pt", "best_checkpoint/meta.json"} <= best
    assert run.info.status == "FINISHED"
    checkpoints = sorted(p.name for p in Path(reference["storage"]).glob("checkpoint_step=*"))
    assert checkpoints[-1] == "checkpoint_step=0000006"  # the latest is always kept
    best_step = max(history, key=lambda m: m.value).step  # keep-best by ~IoU_f
    assert reference["best_checkpoint"].endswith(f"checkpoint_step={best_step:07d}")


def _registered(run_dir: Path, step: int) -> bool:
    """Ray Train has recorded the checkpoint of ``step`` (so a restart or re-run finds it)."""
    snapshot = run_dir / "checkpoint_manager_snapshot.json"
    return snapshot.exists() and f"checkpoint_step={step:07d}" in snapshot.read_text()


def _train_worker_pids(address: str):
    from ray.util.state import list_actors
    actors = list_actors(address=address,  # explicit: never a stale cluster of another test
                         filters=[("class_name", "=", "RayTrainWorker"), ("state", "=", "ALIVE")])
    return [a.pid for a in actors]


def test_incompatible_checkpoint_fails_once_without_restarts(reference, store):
    """A worker error no restart can cure (resuming weights of another architecture) ends the run
    on the first attempt, with the worker's own message, though max_failures allows restarts."""
    root, uri = store
    cfg = load_config("cpu-smoke", {**NO_FIGURES, "model.voxel_channels": 16})
    spec = RunSpec(name="reference", workers=1, storage=str(root / "ray"), tracking_uri=uri,
                   max_failures=3)
    with pytest.raises(PermanentTrainingError, match=r"^training worker 0: CheckpointError: "
                       r"checkpoint .* was made with a different architecture"):
        run_training(cfg, spec)
    log = (Path(reference["storage"]) / "checkpoint_manager_snapshot.json").read_text()
    assert "checkpoint_step=0000006" in log  # the reference run's checkpoints are untouched


def _run_named(uri: str, name: str):
    return find_runs(uri, filter_string=run_name_filter(name))


def test_killed_worker_restarts_then_the_stopped_run_resumes_with_same_name(reference, store,
                                                                            cluster, tmp_path):
    """One CLI run through both recoveries (each fit costs ~40 core-s of Ray start-up, so they
    share one): a training worker SIGKILLed after the checkpoint of step 2 makes Ray Train
    restart the group from that checkpoint (the same MLflow run re-opened); Ctrl-C on the driver
    then stops it, and the same command resumes it.  The final scores equal the uninterrupted
    reference's."""
    root, uri = store
    args = [sys.executable, "-m", "occprophet.cli", "train", "--preset", "cpu-smoke",
            "--workers", "2", "--name", "stopped", "--storage", str(root / "ray"),
            "--mlflow-uri", uri, "--address", cluster, "--max-failures", "2"]
    for key, value in NO_FIGURES.items():
        args += ["--set", f"{key}={value}"]
    log = open(tmp_path / "first.log", "w")
    first = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    first_log = lambda: (tmp_path / "first.log").read_text()[-2000:]  # noqa: E731
    wait_for("the run's checkpoint of step 2 to be registered",
             lambda: _registered(root / "ray" / "stopped", 2), died=exited(first, "the driver"),
             log=first_log)
    pids = _train_worker_pids(cluster)
    assert pids
    os.kill(pids[-1], signal.SIGKILL)
    wait_for("the restarted worker group to re-open the MLflow run",
             lambda: any(int(r.data.tags.get(STARTS_TAG, "1")) >= 2
                         for r in _run_named(uri, "stopped")),
             died=exited(first, "the driver"), log=first_log, poll_s=1)
    os.killpg(first.pid, signal.SIGINT)  # Ctrl-C on the driver
    first.wait(timeout=PATIENCE_S)
    wait_for("the stopped run's training workers to exit", lambda: not _train_worker_pids(cluster),
             log=first_log, poll_s=1)
    second = subprocess.run(args, capture_output=True, text=True, timeout=PATIENCE_S)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "stopped: 6 steps" in second.stdout, second.stdout[-2000:]
    run = _run_named(uri, "stopped")
    assert len(run) == 1  # one MLflow run across the kill, the stop and the resume
    tags = run[0].data.tags
    assert int(tags[STARTS_TAG]) >= 3  # opened by the run, its restart and its resume
    assert int(tags["occprophet.resumed_from_step"]) >= 2  # from a checkpoint
    final = run[0].data.metrics
    for key in (SCORE, "val/loss"):
        assert final[key] == pytest.approx(reference["metrics"][key], rel=1e-5), key


def _evaluate(capsys, *args):
    """``occprophet evaluate ... --json`` in this process (a subprocess costs seconds of imports;
    evaluation starts no Ray, so the module's cluster does not matter)."""
    import json

    from occprophet.cli import main
    capsys.readouterr()
    assert main(["evaluate", *args, "--json"]) == 0, capsys.readouterr().err[-2000:]
    return json.loads(capsys.readouterr().out)


def test_evaluate_checkpoint_and_mlflow_run(reference, store, capsys):
    _, uri = store
    from_checkpoint = _evaluate(capsys, "--checkpoint", reference["latest_checkpoint"])
    assert from_checkpoint["source"] == "model" and from_checkpoint["sequences"] == 2
    # the last checkpoint was validated on the same 2 val sequences during training
    history = MlflowClient(uri).get_metric_history(reference["mlflow_run_id"], SCORE)
    last = max(history, key=lambda m: m.step)
    assert from_checkpoint["metrics"]["iou_f_pooled/gmo"] == pytest.approx(last.value, rel=1e-5)
    from_run = _evaluate(capsys, "--run-id", reference["mlflow_run_id"], "--mlflow-uri", uri,
                         "--log-mlflow")
    assert set(from_run["metrics"]) == set(from_checkpoint["metrics"])
    logged = MlflowClient(uri).get_run(reference["mlflow_run_id"]).data.metrics
    assert "eval/val/iou_f_pooled/gmo" in logged
    # the real entry point, once: a bad path is one line on stderr and exit 2
    bad = subprocess.run([sys.executable, "-m", "occprophet.cli", "evaluate", "--checkpoint",
                          str(Path(reference["storage"]) / "nope")], capture_output=True, text=True)
    assert bad.returncode == 2 and "does not exist" in bad.stderr
