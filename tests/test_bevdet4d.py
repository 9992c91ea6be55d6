"""BEVDet4D as a forecaster (``model.architecture: bevdet4d``): built by the one builder, the
output contract of every row, paper-size cost, gradients, both inputs."""

import pytest
import torch

from occprophet.config import ConfigError, load_config
from occprophet.data.batch import random_batch
from occprophet.model import build_model
from occprophet.profiling import profile
from occprophet.train.model_setup import build_training_model


@pytest.mark.parametrize("preset", ["cpu-smoke", "cpu-forecast"])
def test_forward_contract_and_every_parameter_learns(preset):
    cfg = load_config(preset, ["model.architecture=bevdet4d", "model.bev_channels=8"])
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    batch = random_batch(cfg, 2, seed=1)
    out = model.train()(batch)
    slots, (x, y, z) = cfg.model.output_frames, cfg.grid.feature_shape
    assert out["occupancy"].shape == (2, slots, cfg.model.num_classes, x, y, z)
    assert "flow" not in out                       # BEVDet4D forecasts occupancy only
    losses = criterion(out, batch)
    assert float(losses["loss_flow"]) == 0 and torch.isfinite(losses["loss"])
    losses["loss"].backward()
    voxel = dict(model.voxel_net.named_parameters())
    silent = [n for n, p in voxel.items() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not silent, silent
    # the world-model input keeps the height in the BEV's channels; cameras sum over it
    assert model.voxel_net.fold_height == (preset == "cpu-forecast")


def test_paper_size_builds_and_profiles():
    cfg = load_config("bevdet4d-nuscenes")
    report = profile(cfg)
    assert report["architecture"] == "bevdet4d" and report["backbone"] == "r50"
    assert {"image_encoder", "depth_net", "bev_encoder", "bev_neck", "heads"} <= set(report["breakdown"])
    assert 60 < report["params_m"] < 75 and 1100 < report["macs_g"] < 1400
    with torch.device("meta"):
        model = build_model(cfg.model, cfg.grid, cfg.cameras)
        out = model(random_batch(cfg, 1, device="meta"))
    assert out["occupancy"].shape == (1, 6, 2, 128, 128, 10)


def test_voxel_stages_to_recompute_are_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"train\.recompute.*'bevdet4d' does not have"):
        load_config("cpu-smoke", ["model.architecture=bevdet4d", "train.recompute=[refiner]"])
    cfg = load_config("cpu-smoke", ["model.architecture=bevdet4d", "train.recompute=[lift]"])
    with torch.device("meta"):
        model, _ = build_training_model(cfg)
    assert model.lift.recompute and model.recomputable_stages == {"image_encoder", "lift"}
