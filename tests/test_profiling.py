"""Complexity of the paper-size models (counted on the meta device) and stage shapes."""

import json

import pytest
import torch

from occprophet.config import load_config
from occprophet.data.batch import random_batch
from occprophet.model import build_model
from occprophet.profiling import cached_profile, measure, profile


def _within(value, target, rel):
    return abs(value - target) <= rel * target


def test_paper_nuscenes_matches_the_paper():
    r = profile(load_config("paper-nuscenes"))
    assert _within(r["params_m"], 82.0, 0.03), r["params_m"]
    assert _within(r["macs_g"], 1985.0, 0.08), r["macs_g"]
    assert r["flops_g"] == pytest.approx(2 * r["macs_g"], rel=1e-3)
    parts = r["breakdown"]
    for name in ("image_encoder", "depth_net", "observer", "forecaster", "refiner", "heads"):
        assert parts[name]["params_m"] > 0 and parts[name]["macs_g"] > 0, name
    assert sum(p["macs_g"] for p in parts.values()) == pytest.approx(r["macs_g"], rel=1e-3)
    assert sum(p["params_m"] for p in parts.values()) == pytest.approx(r["params_m"], rel=1e-3)
    # reference reading of the official code: DepthNet 27.8 M, observer 2 x 6.89 M, refiner 2 x 6.84 M
    assert parts["depth_net"]["params_m"] == pytest.approx(27.8, rel=0.01)
    assert parts["observer"]["params_m"] == pytest.approx(13.78, rel=0.01)
    assert parts["refiner"]["params_m"] == pytest.approx(13.68, rel=0.01)


def test_ocfnet_matches_the_paper():
    r = profile(load_config("ocfnet-nuscenes"))
    assert _within(r["params_m"], 370.0, 0.05), r["params_m"]
    assert _within(r["macs_g"], 6434.0, 0.08), r["macs_g"]
    assert {"voxel_encoder", "predictor", "fpn3d", "heads"} <= set(r["breakdown"])


@pytest.mark.parametrize("representation, params, macs", [
    ("e4a", 67.0, 1737.0), ("bev", 102.0, 1370.0), ("tpv", 181.0, 1574.0)])
def test_representation_rows_are_close_to_the_paper(representation, params, macs):
    """Paper table: ResNet18 + linear forecaster; BEV/TPV are our designs, so only 'close'."""
    cfg = load_config("paper-r18", {"model.forecaster": "linear",
                                     "model.representation": representation})
    r = profile(cfg)
    assert _within(r["params_m"], params, 0.05), r["params_m"]
    assert _within(r["macs_g"], macs, 0.08), r["macs_g"]


def test_component_ablation_costs_are_ordered():
    base = load_config("paper-r18")
    full = profile(base)["params_m"]
    no_observer = profile(load_config("paper-r18", {"model.observer": False}))["params_m"]
    no_all = profile(load_config("paper-r18", {"model.observer": False, "model.forecaster": "linear",
                                                "model.refiner": False}))["params_m"]
    assert full == pytest.approx(70.6, rel=0.02)         # reference: full OccProphet-R18 70.6 M
    assert no_observer == pytest.approx(56.8, rel=0.03)  # reference: R18 w/o Observer ~56.8 M
    assert no_all == pytest.approx(39.6, rel=0.03)       # reference: R18 w/o All 39.6 M
    assert no_all < no_observer < full


def test_stage_shapes_at_paper_size():
    """Every stage's output shape at paper size, against the official code's (meta device)."""
    cfg = load_config("paper-nuscenes")
    with torch.device("meta"):
        model = build_model(cfg.model, cfg.grid, cfg.cameras)
    shapes = {}

    def hook(name):
        def record(_module, _inputs, output):
            shapes[name] = tuple(output.shape)
        return record

    named = {"image_encoder": model.image_encoder, "lift": model.lift,
             "observer": model.voxel_net.occupancy_branch.observer,
             "forecaster": model.voxel_net.occupancy_branch.forecaster,
             "refiner": model.voxel_net.occupancy_branch.refiner,
             "branch": model.voxel_net.occupancy_branch,
             "occupancy_head": model.voxel_net.occupancy_head, "flow_head": model.voxel_net.flow_head}
    for name, module in named.items():
        module.register_forward_hook(hook(name))
    trunk_levels = []
    model.image_encoder.trunk.register_forward_hook(
        lambda m, i, out: trunk_levels.extend(tuple(x.shape) for x in out))
    with torch.no_grad():
        out = model.eval()(random_batch(cfg, 1, device="meta"))
    assert trunk_levels == [(18, 64, 112, 200), (18, 128, 56, 100), (18, 256, 28, 50), (18, 512, 14, 25)]
    assert shapes["image_encoder"] == (18, 512, 28, 50)
    assert shapes["lift"] == (1, 3, 64, 128, 128, 10)
    assert shapes["observer"] == (1, 3, 32, 128, 128, 10)
    assert shapes["forecaster"] == (1, 6, 32, 128, 128, 10)
    assert shapes["refiner"] == (1, 6, 32, 128, 128, 10)      # the forecast slots (last=T')
    assert shapes["branch"] == (1, 6, 32, 128, 128, 10)
    assert shapes["occupancy_head"] == (1, 6, 2, 128, 128, 10)
    assert shapes["flow_head"] == (1, 6, 3, 128, 128, 10)
    assert tuple(out["occupancy"].shape) == (1, 6, 2, 128, 128, 10)


def test_cached_profile_is_the_profile_and_keys_on_the_model(tmp_path, monkeypatch):
    monkeypatch.setenv("OCCPROPHET_CACHE_DIR", str(tmp_path))
    smoke = load_config("cpu-smoke")
    first = cached_profile(smoke)
    assert first == profile(smoke)
    [entry] = (tmp_path / "profiles").glob("*.json")
    assert cached_profile(load_config("cpu-smoke", ["train.max_steps=3", "data.train_sequences=4"])) \
        == first and len(list((tmp_path / "profiles").glob("*.json"))) == 1  # same model: a hit
    entry.write_text(json.dumps({**first, "params_m": -1.0}))  # a hit is read, not recounted
    assert cached_profile(smoke)["params_m"] == -1.0
    smaller = cached_profile(load_config("cpu-smoke", ["model.refiner=false"]))
    assert smaller["params_m"] < first["params_m"] and len(list((tmp_path / "profiles").glob("*"))) == 2
    monkeypatch.setenv("OCCPROPHET_CACHE_DIR", "")  # off
    assert cached_profile(smoke) == first


def test_measure_on_cpu_smoke():
    r = measure(load_config("cpu-smoke"), device="cpu", iters=1, warmup=0)
    for phase in ("forward", "train_step"):
        assert r[phase]["latency_ms"] > 0 and r[phase]["peak_memory_mb"] > 0


def test_cli_profile_json_and_bad_input(capsys):
    from occprophet.cli import main  # in process: a subprocess costs seconds of imports
    assert main(["profile", "--preset", "paper-nuscenes", "--json", "--compact"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"params_m", "macs_g", "flops_g", "breakdown"} <= set(report)
    assert main(["profile", "--preset", "cpu-smoke", "--set", "model.representation=voxel"]) == 2
    err = capsys.readouterr().err
    assert "model.representation" in err and "'e4a'" in err
    assert main(["profile", "--preset", "no-such-preset"]) == 2
    assert "unknown preset" in capsys.readouterr().err


def test_benchmark_command_prints_min_median_and_peak(capsys):
    """``profile --measure --part``: a fresh process measures, the table names phase and peak."""
    from occprophet.cli import main

    assert main(["profile", "--preset", "cpu-smoke", "--measure", "--part", "voxel-branch",
                 "--repeat", "1", "--warmup", "0", "--threads", "1", "--forward-only"]) == 0
    out = capsys.readouterr()
    assert "forward" in out.out + out.err and "peak" in out.out + out.err, out
