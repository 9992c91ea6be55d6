"""MLflow tracking against a real sqlite store (no mocks) and the forecast pictures.

One store is created (and migrated, ~2-3 s) per session through ``check_tracking``; every test
gets its own copy of that file, so tests stay independent and cost milliseconds each.
"""

from __future__ import annotations

import http.server
import logging
import shutil
import socket
import sqlite3
import threading
import time

import numpy as np
import pytest
import yaml
from matplotlib.figure import Figure
from mlflow import MlflowClient

from occprophet.config import Config, load_config
from occprophet.tracking import (
    ConfigMismatchError, RunTracker, TrackingError, check_tracking, find_runs, latest_run_by_name,
    existing_experiment_id, mlflow_ui_command, mlflow_ui_url, resolve_tracking_uri, sqlite_path,
    variant_of,
)
from occprophet.viz import bev_classes, curve_figure, error_map, forecast_figure, save_figure

EXPERIMENT = "occprophet-test"
# shaped like occprophet.profiling.profile(cfg) (computing it costs ~2 s of model building)
PROFILE = {
    "params_m": 13.085, "params_all_m": 13.094, "macs_g": 1.79, "flops_g": 3.59,
    "breakdown": {"image_encoder": {"params_m": 11.244, "macs_g": 1.34},
                  "observer": {"params_m": 0.874, "macs_g": 0.13},
                  "forecaster": {"params_m": 0.058, "macs_g": 0.0}},
}


@pytest.fixture(autouse=True)
def _no_env_uri(monkeypatch):
    for name in ("MLFLOW_TRACKING_URI", "RAY_JOB_ID", "RAY_JOB_SUBMISSION_ID"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture(scope="session")
def migrated_db(tmp_path_factory):
    """A store created through check_tracking (fresh, nested directory): the migrated file."""
    root = tmp_path_factory.mktemp("mlflow-template")
    uri = resolve_tracking_uri("sqlite:///nested/dir/mlflow.db", root)
    check_tracking(uri)
    return sqlite_path(uri)


@pytest.fixture
def uri(migrated_db, tmp_path):
    shutil.copy(migrated_db, tmp_path / "mlflow.db")
    return resolve_tracking_uri(None, tmp_path)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config("cpu-smoke")


def _tracker(uri, **kw) -> RunTracker:
    kw.setdefault("system_metrics", False)
    return RunTracker(uri, EXPERIMENT, **kw)


# ------------------------------------------------------------------------------ URIs & checks

def test_resolve_tracking_uri(tmp_path, monkeypatch):
    assert resolve_tracking_uri(None, tmp_path) == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    assert resolve_tracking_uri("sqlite:///runs/x.db", tmp_path) == f"sqlite:///{tmp_path.resolve()}/runs/x.db"
    assert resolve_tracking_uri("sqlite:////abs/x.db", tmp_path) == "sqlite:////abs/x.db"
    assert resolve_tracking_uri("http://mlflow:5000/", tmp_path) == "http://mlflow:5000"
    assert resolve_tracking_uri("https://mlflow.example.org", tmp_path) == "https://mlflow.example.org"
    # the environment is used when no URI is given, and an explicit URI wins over it
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///env.db")
    assert resolve_tracking_uri(None, tmp_path) == f"sqlite:///{tmp_path.resolve()}/env.db"
    assert resolve_tracking_uri("http://h:1", tmp_path) == "http://h:1"


@pytest.mark.parametrize("bad", ["file:./mlruns", "file:///tmp/mlruns", "./mlruns", "/tmp/mlruns"])
def test_file_store_is_rejected_with_advice(bad, tmp_path, monkeypatch):
    with pytest.raises(TrackingError) as err:
        resolve_tracking_uri(bad, tmp_path)
    text = str(err.value)
    assert bad in text and "no longer supported" in text and "sqlite:///" in text
    assert "migrate-filestore" in text
    monkeypatch.setenv("MLFLOW_TRACKING_URI", bad)  # a bad environment value is named as such
    with pytest.raises(TrackingError, match="MLFLOW_TRACKING_URI"):
        resolve_tracking_uri(None, tmp_path)


def test_check_tracking_sqlite_creates_a_working_store(migrated_db, tmp_path):
    assert migrated_db.is_file() and migrated_db.parent.name == "dir"
    client = MlflowClient(f"sqlite:///{migrated_db}")
    assert client.search_experiments(max_results=1)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(TrackingError, match="cannot be created or written"):
        check_tracking(f"sqlite:///{blocker}/sub/mlflow.db")


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_check_tracking_unreachable_server_fails_fast():
    uri = f"http://127.0.0.1:{_closed_port()}"
    start = time.monotonic()
    with pytest.raises(TrackingError) as err:
        check_tracking(uri, timeout_s=2.0)
    assert time.monotonic() - start < 20  # no MLflow retry/backoff loop (minutes)
    assert uri in str(err.value) and "not reachable" in str(err.value)


class _FakeServer(http.server.BaseHTTPRequestHandler):
    """/health OK, API 401: a server with auth on, as `mlflow server --app-name basic-auth`."""

    def do_GET(self):  # noqa: N802
        code = 200 if self.path == "/health" else 401
        self.send_response(code)
        self.end_headers()
        self.wfile.write(b"OK" if code == 200 else b"unauthorized")

    def log_message(self, *args):
        pass


def test_check_tracking_reports_rejected_credentials(monkeypatch):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _FakeServer)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "alice")
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "wrong")
    try:
        with pytest.raises(TrackingError) as err:
            check_tracking(f"http://127.0.0.1:{server.server_address[1]}", timeout_s=5)
    finally:
        server.shutdown()
        server.server_close()
    text = str(err.value)
    assert "credentials rejected" in text and "MLFLOW_TRACKING_PASSWORD" in text
    assert "MLFLOW_TRACKING_TOKEN" in text


def test_mlflow_ui_command_is_loopback(tmp_path):
    cmd = mlflow_ui_command(f"sqlite:///{tmp_path}/mlflow.db", port=5055)
    assert cmd[0].endswith("mlflow") or cmd[1:3] == ["-m", "mlflow"]
    assert "server" in cmd
    assert cmd[cmd.index("--backend-store-uri") + 1] == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    assert cmd[cmd.index("--host") + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "5055"
    with pytest.raises(TrackingError):
        mlflow_ui_command("http://127.0.0.1:5000")


def test_mlflow_ui_url_opens_the_model_training_view(uri):
    assert mlflow_ui_url("127.0.0.1", 5055) == \
        "http://127.0.0.1:5055/#/experiments?workflowType=machine_learning"
    _tracker(uri).start("ui", None)
    experiment_id = existing_experiment_id(uri, EXPERIMENT)
    assert mlflow_ui_url("0.0.0.0", 5000, experiment_id) == \
        f"http://127.0.0.1:5000/#/experiments/{experiment_id}?workflowType=machine_learning"


def test_mlflow_ui_on_a_busy_port_says_so_in_one_line(tmp_path):
    import subprocess
    import sys

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = subprocess.run([sys.executable, "-m", "occprophet.cli", "mlflow-ui", "--mlflow-uri",
                               f"sqlite:///{tmp_path}/mlflow.db", "--port", str(port)],
                              capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith(
        f"occprophet: error: port {port} on 127.0.0.1 is in use")
    assert not (tmp_path / "mlflow.db").exists()  # nothing started, nothing created


# ------------------------------------------------------------------------------------- runs

def test_run_is_logged_and_reads_back(uri, cfg):
    with RunTracker(uri, EXPERIMENT, system_metrics_interval_s=0.1) as tracker:
        run_id = tracker.start("smoke-e4a", cfg, tags={"purpose": "test"})
        tracker.log_config(cfg)
        tracker.log_profile(PROFILE)
        for step in range(3):
            n = tracker.log_metrics({"train/loss": 1.0 / (step + 1), "val/iou_f/gmo": float("nan"),
                                     "lr": np.float32(1e-4)}, step=step)
            assert n == 2
        tracker.log_figure(curve_figure({"train/loss": [(0, 1.0), (1, 0.5)]}, {"static": 0.7}, "loss"),
                           "curves/loss.png")
        time.sleep(0.3)  # let the system-metrics monitor take a sample
    assert tracker.healthy and tracker.error is None

    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.info.run_name == "smoke-e4a"
    params, tags = run.data.params, run.data.tags
    assert params["model.backbone"] == "r18" and params["preset"] == "cpu-smoke"
    assert params["model.representation"] == "e4a" and params["train.max_steps"] == "None"
    assert len([k for k in params if not k.startswith("complexity.")]) == len(cfg.to_flat_dict())
    assert params["complexity.params_m"] == "13.085" and params["complexity.macs_g"] == "1.79"
    assert params["complexity.flops_g"] == "3.59"
    assert params["complexity.image_encoder.params_m"] == "11.244"
    assert params["complexity.observer.macs_g"] == "0.13"
    assert run.data.metrics["complexity.macs_g"] == pytest.approx(1.79)
    history = client.get_metric_history(run_id, "train/loss")
    assert [(m.step, round(m.value, 4)) for m in history] == [(0, 1.0), (1, 0.5), (2, 0.3333)]
    assert "val/iou_f/gmo" not in run.data.metrics  # NaN dropped
    assert run.data.metrics["lr"] == pytest.approx(1e-4)
    assert any(k.startswith("system/") for k in run.data.metrics)
    assert tags["preset"] == "cpu-smoke" and tags["variant"] == variant_of(cfg)
    assert tags["variant"] == "occprophet/e4a/obs+fc=conditional+ref/r18/ds3"
    assert tags["occprophet.run_name"] == "smoke-e4a" and tags["purpose"] == "test"
    assert tags["host"]

    artifacts = {a.path for a in client.list_artifacts(run_id)} | {
        a.path for a in client.list_artifacts(run_id, "curves")}
    assert {"config.yaml", "curves/loss.png"} <= artifacts
    local = client.download_artifacts(run_id, "config.yaml", str(sqlite_path(uri).parent / "dl"))
    with open(local) as fh:
        assert Config.model_validate(yaml.safe_load(fh)) == cfg
    # artifacts live next to the database, not in the current directory
    assert run.info.artifact_uri.startswith((sqlite_path(uri).parent / "mlartifacts").as_uri())


def test_same_run_name_reopens_the_run(uri, cfg):
    with _tracker(uri) as first:
        run_id = first.start("resume-me", cfg)
        first.log_config(cfg)
        first.log_metrics({"loss": 1.0}, step=0)
    with _tracker(uri) as again:  # a restart / --resume: same name, same config
        assert again.start("resume-me", cfg) == run_id and again.resumed
        again.log_config(cfg)  # already-logged params with the same values are fine
        again.log_metrics({"loss": 0.5}, step=1)
        assert MlflowClient(uri).get_run(run_id).info.status == "RUNNING"
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.tags["occprophet.starts"] == "2"
    assert [m.step for m in client.get_metric_history(run_id, "loss")] == [0, 1]
    assert latest_run_by_name(uri, EXPERIMENT, "resume-me").info.run_id == run_id
    assert len(find_runs(uri, EXPERIMENT, "tags.preset = 'cpu-smoke'")) == 1
    with _tracker(uri) as fresh:  # resume=False: a new run, now the latest of that name
        new_id = fresh.start("resume-me", cfg, resume=False)
    assert new_id != run_id
    assert latest_run_by_name(uri, EXPERIMENT, "resume-me").info.run_id == new_id


def test_changed_config_under_the_same_name_raises(uri, cfg):
    with _tracker(uri) as first:
        run_id = first.start("fixed-config", cfg)
        first.log_config(cfg)
    changed = load_config("cpu-smoke", ["model.backbone=r34"])
    with pytest.raises(ConfigMismatchError) as err:
        _tracker(uri).start("fixed-config", changed)
    assert "model.backbone" in str(err.value) and "'r18'" in str(err.value) and "'r34'" in str(err.value)
    assert MlflowClient(uri).get_run(run_id).info.status == "FINISHED"  # old run untouched
    # log_config with another config on an open run raises too (not swallowed by degraded mode)
    with _tracker(uri) as tracker:
        tracker.start("fixed-config", cfg)
        with pytest.raises(ConfigMismatchError):
            tracker.log_config(changed)
        assert tracker.healthy


def test_child_run_has_parent_tag(uri, cfg):
    with _tracker(uri) as parent:
        parent_id = parent.start("ablation-components")
        with _tracker(uri) as child:  # in a Tune trial this is another process
            child_id = child.start("ablation-components-trial0", cfg, parent_run_id=parent_id)
        with _tracker(uri) as child:
            assert child.start("ablation-components-trial0", cfg, parent_run_id=parent_id) == child_id
    run = MlflowClient(uri).get_run(child_id)
    assert run.data.tags["mlflow.parentRunId"] == parent_id
    children = find_runs(uri, EXPERIMENT, f"tags.mlflow.parentRunId = '{parent_id}'")
    assert [r.info.run_id for r in children] == [child_id]
    with pytest.raises(TrackingError, match="could not be started"):
        _tracker(uri).start("orphan", cfg, parent_run_id="0" * 32)


def test_degraded_mode_keeps_training_alive(uri, cfg, caplog):
    tracker = _tracker(uri)
    tracker.start("store-breaks", cfg)
    assert tracker.log_metrics({"loss": 1.0}, step=0) == 1
    with sqlite3.connect(sqlite_path(uri)) as db:  # the store becomes unusable mid-run
        db.execute("DROP TABLE metrics")
    with caplog.at_level(logging.WARNING, logger="occprophet.tracking"):
        assert tracker.log_metrics({"loss": 0.5}, step=1) is None
        assert not tracker.healthy and "log_metrics" in tracker.error
        tracker.log_metrics({"loss": 0.4}, step=2)  # skipped, no second warning
        tracker.log_figure(curve_figure({}, None, ""), "x.png")
        tracker.end("FINISHED")
    warnings = [r for r in caplog.records if r.name == "occprophet.tracking"]
    assert len(warnings) == 1 and "training continues" in warnings[0].getMessage()


def test_logging_before_start_is_an_error(uri):
    with pytest.raises(TrackingError, match="before start"):
        _tracker(uri).log_metrics({"loss": 1.0}, step=0)


def test_checkpoint_and_model_registry(uri, cfg, tmp_path):
    ckpt = tmp_path / "checkpoint_epoch=0_batch=10"
    ckpt.mkdir()
    (ckpt / "model.pt").write_bytes(b"weights")
    (ckpt / "state.json").write_text("{}")
    with _tracker(uri) as tracker:
        run_id = tracker.start("with-checkpoint", cfg)
        assert tracker.register_model("occprophet-smoke") is None  # nothing logged yet
        tracker.log_checkpoint(ckpt, step=10)
        assert tracker.register_model("occprophet-smoke") == "1"
        assert tracker.healthy
    client = MlflowClient(uri)
    assert {a.path for a in client.list_artifacts(run_id, "best_checkpoint")} == {
        "best_checkpoint/model.pt", "best_checkpoint/state.json"}
    assert client.get_run(run_id).data.tags["occprophet.checkpoint_step"] == "10"
    assert client.get_model_version("occprophet-smoke", "1").run_id == run_id


def test_ray_job_id_tag(uri, cfg, monkeypatch):
    monkeypatch.setenv("RAY_JOB_ID", "02000000")
    monkeypatch.setenv("RAY_JOB_SUBMISSION_ID", "raysubmit_abc")
    with _tracker(uri) as tracker:
        run_id = tracker.start("on-ray", cfg)
    tags = MlflowClient(uri).get_run(run_id).data.tags
    assert tags["ray_job_id"] == "02000000" and tags["ray_submission_id"] == "raysubmit_abc"


# ------------------------------------------------------------------------------------ pictures

def _toy_forecast(slots=6, shape=(16, 16, 4)):
    target = np.zeros((slots, *shape), np.uint8)
    pred = np.zeros_like(target)
    target[:, :, :2] = 2  # a wall
    target[:, :2] = 255  # unobserved rows
    for s in range(slots):
        target[s, 9 + s // 2: 11 + s // 2, 7:9, 1] = 1  # a car driving ahead
        pred[s, 9:11, 7:9, 1] = 1  # a static-world guess
    return pred, target


def test_bev_and_error_maps():
    target = np.zeros((1, 3, 3, 2), np.uint8)
    pred = np.zeros_like(target)
    target[0, 0, 0] = 255  # fully ignored column
    target[0, 0, 1] = (255, 1)  # partly ignored but occupied: GMO
    target[0, 0, 2, 1] = 2
    target[0, 1, 0, 0] = 1  # GMO missed
    pred[0, 0, 1, 0] = 1  # GMO hit (any height)
    pred[0, 2, 2, 1] = 1  # GMO where there is none
    bev, err = bev_classes(target)[0], error_map(pred, target)[0]
    assert bev.tolist() == [[3, 1, 2], [1, 0, 0], [0, 0, 0]]
    assert err.tolist() == [[4, 1, 0], [3, 0, 0], [0, 0, 2]]  # ignore, TP, TN / FN / FP


def test_forecast_figure_layout_and_png(tmp_path):
    pred, target = _toy_forecast()
    names = ["t-1", "t", "t+1", "t+2", "t+3", "t+4"]
    fig = forecast_figure(pred, target, names, "toy", lower=(-6.4, -6.4, -2), upper=(6.4, 6.4, 1.2))
    assert isinstance(fig, Figure) and len(fig.axes) == 3 * len(names)
    assert [ax.get_title() for ax in fig.axes[: len(names)]] == names
    path = save_figure(fig, tmp_path / "pics" / "forecast.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="slot names"):
        forecast_figure(pred, target, names[:2])


def test_curve_figure_draws_baselines(tmp_path):
    history = {"val/iou_f_pooled/gmo": [(0, 1.0), (100, 4.0), (200, float("nan"))]}
    fig = curve_figure(history, {"static world": 3.0}, "~IoU_f")
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert labels == ["val/iou_f_pooled/gmo", "static world (3)"]
    assert save_figure(fig, tmp_path / "curve.png").stat().st_size > 0
