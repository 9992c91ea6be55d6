"""evaluate with a model + static-world, the demo's one-pass comparison and its schedule (no Ray)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from occprophet import evaluate as evaluate_mod
from occprophet.baselines import static_world
from occprophet.cli import build_parser, demo_schedule, main
from occprophet.config import load_config
from occprophet.data import build_dataset, collate
from occprophet.evaluate import (COMPARED_BASELINES, compare_with_baselines, evaluate,
                                 format_comparison, save_summary, score_sources, verdict)
from occprophet.metrics import OccupancyMetric
from occprophet.metrics import predicted_labels
from occprophet.scoring import freeze_past
from occprophet.train.steps import TrainRunner, load_model

GMO3 = ("iou_c", "iou_f", "iou_f_pooled")


@pytest.fixture(scope="module")
def smoke():
    return load_config("cpu-smoke")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, smoke):
    """An untrained cpu-smoke model saved as the MLflow best_checkpoint artifact is."""
    directory = tmp_path_factory.mktemp("ckpt") / "best_checkpoint"
    TrainRunner(smoke).save_weights(directory)
    return directory


def _same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        assert (math.isnan(a[key]) and math.isnan(b[key])) or a[key] == pytest.approx(b[key]), key


def _independent(cfg, model, count):
    """The static world on the model's own present (slot 1), and the model itself, by hand."""
    dataset = build_dataset(cfg, "val")
    own, plain = OccupancyMetric.from_config(cfg), OccupancyMetric.from_config(cfg)
    with torch.no_grad():
        for index in range(count):
            batch = collate([dataset[index]])
            logits = model(batch)["occupancy"]
            labels = predicted_labels(logits[0], batch["occupancy"].shape[-3:])  # (T', X, Y, Z)
            own.update_labels(static_world(labels[1:2], cfg), batch["occupancy"])
            plain.update_logits(logits, batch["occupancy"])
    return own.compute(), plain.compute()


def test_evaluate_cli_static_world_on_the_models_own_present(checkpoint, capsys):
    rc = main(["evaluate", "--checkpoint", str(checkpoint), "--baseline", "static-world",
               "--limit", "2", "--json", "--preset", "cpu-smoke"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    result = json.loads(out.out)
    assert result["source"] == "static-world (present from the model)"
    assert result["sequences"] == 2 and result["preset"] == "cpu-smoke"
    model, cfg, _ = load_model(checkpoint)
    own, plain = _independent(cfg, model, 2)
    _same(result["metrics"], own)
    # the copied slot is the model's present: same IoU_c as the model; its future is not the model's
    assert result["metrics"]["iou_c/gmo"] == pytest.approx(plain["iou_c/gmo"])
    assert result["metrics"]["iou_f/gmo"] != pytest.approx(plain["iou_f/gmo"])
    # and not the ground-truth present (which scores IoU_c 100)
    assert result["metrics"]["iou_c/gmo"] < 99.0


def test_frozen_past_shows_the_model_only_the_present(checkpoint, capsys, smoke):
    """--frozen-past: every observed frame is the present one, ego still between them; labels and
    future motion untouched; the CLI scores exactly the model on those inputs."""
    t = smoke.model.past_frames
    batch = collate([build_dataset(smoke, "val")[0]])
    frozen = freeze_past(batch, t)
    assert not torch.equal(batch["images"][:, 0], batch["images"][:, t - 1])  # the input untouched
    for key in ("images", "intrinsics", "cam_to_ego", "img_aug"):
        for k in range(t):
            assert torch.equal(frozen[key][:, k], batch[key][:, t - 1]), (key, k)
    assert torch.equal(frozen["ego_motion"][:, :t - 1], torch.eye(4).expand(1, t - 1, 4, 4))
    assert torch.equal(frozen["ego_motion"][:, t - 1:], batch["ego_motion"][:, t - 1:])
    for key in ("occupancy", "flow", "flow_valid"):
        assert frozen[key] is batch[key]

    rc = main(["evaluate", "--checkpoint", str(checkpoint), "--frozen-past", "--limit", "2",
               "--json", "--preset", "cpu-smoke"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    result = json.loads(out.out)
    assert "frozen past" in result["source"] and result["sequences"] == 2
    model, cfg, _ = load_model(checkpoint)
    by_hand = OccupancyMetric.from_config(cfg)
    with torch.no_grad():
        for index in range(2):
            sample = collate([build_dataset(cfg, "val")[index]])
            by_hand.update_logits(model(freeze_past(sample, t))["occupancy"], sample["occupancy"])
    _same(result["metrics"], by_hand.compute())
    assert result["metrics"] != evaluate(cfg, model=model, limit=2)["metrics"]  # the past mattered
    assert main(["evaluate", "--baseline", "all-free", "--frozen-past", "--preset", "cpu-smoke"]) == 2
    assert "--frozen-past scores a model" in capsys.readouterr().err


def test_evaluate_refuses_other_baselines_with_a_model(checkpoint, capsys, smoke):
    rc = main(["evaluate", "--checkpoint", str(checkpoint), "--baseline", "all-free",
               "--limit", "2", "--json", "--preset", "cpu-smoke"])
    out = capsys.readouterr()
    assert rc == 2 and out.out == ""
    assert "'all-free'" in out.err and "static-world" in out.err
    model, _, _ = load_model(checkpoint)
    with pytest.raises(ValueError, match="'oracle-static-world' does not use a model"):
        evaluate(smoke, baseline="oracle-static-world", model=model, limit=1)
    with pytest.raises(ValueError, match="unknown baseline 'nope'"):
        evaluate(smoke, baseline="nope", model=model, limit=1)
    with pytest.raises(ValueError, match="a baseline or a model"):
        evaluate(smoke)
    oracle = evaluate(smoke, baseline="static-world", limit=2)  # no model: the ground-truth present
    assert oracle["source"] == "static-world (present from ground truth)"
    assert oracle["metrics"]["iou_c/gmo"] == pytest.approx(100.0)


def test_compare_with_baselines_one_pass(smoke, monkeypatch, tmp_path):
    torch.manual_seed(0)
    from occprophet.model import build_model

    model = build_model(smoke.model, smoke.grid, smoke.cameras)
    reads, forwards = [], []
    real_build = evaluate_mod.build_dataset

    def counting_dataset(cfg, split):
        dataset = real_build(cfg, split)
        real_getitem = type(dataset).__getitem__

        class Counted(type(dataset)):
            def __getitem__(self, index):
                reads.append(index)
                return real_getitem(self, index)

        dataset.__class__ = Counted
        return dataset

    monkeypatch.setattr(evaluate_mod, "build_dataset", counting_dataset)
    model.register_forward_hook(lambda module, *_: forwards.append(module.training))
    lines = []
    summary = compare_with_baselines(smoke, model, 3, lines.append, prefix=2)
    # one read and one forward per sequence, in eval mode; the caller's mode is restored
    assert reads == [0, 1, 2] and forwards == [False] * 3 and model.training
    assert lines and "3/3 sequences" in lines[-1] and "ETA" in lines[-1]

    assert summary["val_sequences"] == 3
    assert set(summary["model"]) == set(GMO3)
    assert list(summary["baselines"]) == list(COMPARED_BASELINES) == [
        "all-free", "static-world-own-present", "oracle-static-world", "constant-velocity"]
    for name, row in summary["baselines"].items():
        assert set(row) == set(GMO3), name
        assert all(isinstance(v, float) for v in row.values()), name
    assert all(v == 0.0 for v in summary["baselines"]["all-free"].values())
    assert summary["baselines"]["oracle-static-world"]["iou_c"] == pytest.approx(100.0)
    # the model's own present copied forward shares the model's IoU_c
    assert summary["baselines"]["static-world-own-present"]["iou_c"] == pytest.approx(
        summary["model"]["iou_c"])
    assert summary["at_prefix"]["val_sequences"] == 2
    assert summary["at_prefix"]["baselines"]["oracle-static-world"]["iou_c"] == pytest.approx(100.0)

    # the same numbers as separate evaluate() calls on the same sequences
    alone = evaluate(smoke, model=model, limit=3)["metrics"]
    assert summary["model"]["iou_f_pooled"] == pytest.approx(alone["iou_f_pooled/gmo"])
    cv = evaluate(smoke, baseline="constant-velocity", limit=3)["metrics"]
    assert summary["baselines"]["constant-velocity"]["iou_f"] == pytest.approx(cv["iou_f/gmo"])

    path = save_summary(summary, tmp_path / "demo" / "summary.json")
    loaded = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert loaded["baselines"] == summary["baselines"] and loaded["val_sequences"] == 3
    table = format_comparison(summary)
    for row in ("model", *COMPARED_BASELINES):
        assert row in table
    assert "verdict:" in table and "static-world-own-present" in table.splitlines()[-1]


def test_score_sources_needs_a_model_for_model_sources(smoke):
    with pytest.raises(ValueError, match="need a model"):
        score_sources(smoke, ["static-world-own-present"], limit=1)
    with pytest.raises(ValueError, match="unknown source 'static-world'"):
        score_sources(smoke, ["static-world"], limit=1)


def test_summary_json_nan_is_null_and_verdict(tmp_path):
    row = {"iou_c": float("nan"), "iou_f": 1.0, "iou_f_pooled": 12.0}
    summary = {"val_sequences": 100, "model": dict(row),
               "baselines": {name: {"iou_c": 5.0, "iou_f": 2.0, "iou_f_pooled": 10.0}
                             for name in COMPARED_BASELINES}}
    text = save_summary(summary, tmp_path / "s.json").read_text()
    assert "NaN" not in text and json.loads(text)["model"]["iou_c"] is None
    assert "+20.0% relative" in verdict(summary) and "better" in verdict(summary)
    summary["model"]["iou_f_pooled"] = 5.0
    assert "-50.0% relative" in verdict(summary) and "worse" in verdict(summary)
    summary["baselines"]["static-world-own-present"]["iou_f_pooled"] = None
    assert "undefined" in verdict(summary)


def test_demo_minutes_scales_the_schedule():
    cfg = load_config("cpu-demo", {"data.train_sequences": 400, "train.epochs": 2,
                                   "train.val_every": 100})
    assert demo_schedule(cfg, 15, workers=2) == {
        "max_steps": 400, "val_every": 100, "validations": 4, "nominal_steps": 400,
        "nominal_val_every": 100}
    five = demo_schedule(cfg, 5, workers=2)
    assert five["max_steps"] == round(400 * 5 / 15) == 133
    assert five["val_every"] == 34 and math.ceil(133 / 34) == 4  # as many validations
    assert demo_schedule(cfg, 30, workers=1)["max_steps"] == 1600  # 400 steps/epoch on one worker
    with pytest.raises(ValueError, match="--minutes"):
        demo_schedule(cfg, 0, workers=2)
    args = build_parser().parse_args(["demo", "--minutes", "5"])
    assert args.minutes == 5.0 and build_parser().parse_args(["demo"]).minutes is None


def test_demo_minutes_with_max_steps_is_refused(capsys):
    assert main(["demo", "--minutes", "5", "--max-steps", "3"]) == 2
    assert "--minutes" in capsys.readouterr().err


def test_demo_after_training_writes_summary_and_curve(checkpoint, tmp_path, monkeypatch, capsys):
    """cmd_demo past the training (train_checked faked: a real MLflow run holding the best_checkpoint artifact
    and a validation curve; no Ray, no profiling)."""
    from mlflow import MlflowClient

    from occprophet import profiling
    from occprophet.tracking import check_tracking, resolve_tracking_uri
    from occprophet.train import driver as service
    from occprophet.train.steps import SCORE_METRIC

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    uri = resolve_tracking_uri(None, tmp_path)
    check_tracking(uri)
    client = MlflowClient(uri)
    run_id = client.create_run(client.create_experiment("demo-test")).info.run_id
    client.log_artifacts(run_id, str(checkpoint), "best_checkpoint")
    for step, value in ((10, 1.5), (21, 2.5)):
        client.log_metric(run_id, SCORE_METRIC, value, step=step)
    monkeypatch.setattr(profiling, "profile", lambda cfg: {"params_m": 1.0, "macs_g": 1.0})
    monkeypatch.setenv("OCCPROPHET_CACHE_DIR", str(tmp_path / "cache"))  # the fake stays here
    trained = []

    def fake_training(cfg, spec):
        trained.append(cfg)
        return {"name": "demo", "storage": None, "steps": cfg.train.max_steps, "wall_s": 1.0,
                "metrics": {"best/score": 2.5}, "latest_checkpoint": None,
                "best_checkpoint": None, "tracking_uri": uri, "mlflow_run_id": run_id, "error": None}

    monkeypatch.setattr(service, "train_checked", fake_training)
    rc = main(["demo", "--preset", "cpu-smoke", "--set", "data.val_sequences=3",
               "--set", "train.val_limit=2", "--workers", "1", "--minutes", "5",
               "--storage", str(tmp_path / "elsewhere" / "ray")])
    out = capsys.readouterr()
    assert rc == 0, out.err
    # cpu-smoke: 64 steps (one epoch, one worker) nominally -> round(64 * 5 / 15)
    assert trained[0].train.max_steps == 21 and trained[0].train.val_every == 21
    assert "train.max_steps=21" in out.out
    summary = json.loads((tmp_path / "outputs" / "demo" / "summary.json").read_text())
    assert summary["val_sequences"] == 3 and summary["at_prefix"]["val_sequences"] == 2
    assert list(summary["baselines"]) == list(COMPARED_BASELINES)
    assert set(summary["model"]) == set(GMO3) and summary["minutes"] == 5.0
    assert summary["baselines"]["oracle-static-world"]["iou_c"] == pytest.approx(100.0)
    # the weights came from the MLflow artifact: the untrained checkpoint's own numbers
    model, _, _ = load_model(checkpoint)
    own, plain = _independent(load_config("cpu-smoke", {"data.val_sequences": 3}), model, 3)
    assert summary["model"]["iou_f_pooled"] == pytest.approx(plain["iou_f_pooled/gmo"])
    assert summary["baselines"]["static-world-own-present"]["iou_f"] == pytest.approx(own["iou_f/gmo"])
    assert (tmp_path / "outputs" / "demo" / "curve.png").is_file()
    assert not (tmp_path / "elsewhere").exists()
    assert "demo/curve.png" in [a.path for a in client.list_artifacts(run_id, "demo")]
    assert "verdict: model ~IoU_f" in out.out and "static-world-own-present" in out.out


def test_evaluate_a_checkpoint_refuses_what_it_would_drop_and_hears_every_preset_spelling(
        checkpoint, capsys):
    """--set model.* / train.* with a checkpoint would be silently ignored (the checkpoint brings
    its model): refused, naming them; data.* is applied; `--preset=X` counts as given."""
    rc = main(["evaluate", "--checkpoint", str(checkpoint), "--set", "model.voxel_channels=4",
               "--set", "data.val_sequences=3", "--set", "train.lr=1"])
    err = capsys.readouterr().err
    assert rc == 2 and "model.voxel_channels=4, train.lr=1" in err and "data.val_sequences" not in err
    assert len(err.strip().splitlines()) == 1
    scores = []
    for spelling in ([], ["--preset", "cpu-demo"], ["--preset=cpu-demo"], ["--pre", "cpu-demo"]):
        assert main(["evaluate", "--checkpoint", str(checkpoint), *spelling, "--limit", "1",
                     "--json"]) == 0
        scores.append(json.loads(capsys.readouterr().out)["metrics"])
    # cpu-demo's world (twice the agents) is scored however --preset is spelled
    assert scores[1] == scores[2] == scores[3] != scores[0]
