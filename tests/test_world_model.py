"""The world-model setting (``model.input: occupancy``): past ground-truth occupancy in, future out.

What it must guarantee besides learning (tests/test_learning.py): F_motion is the observed labels'
class fractions and nothing of the targets; the image side is not built (profile and params say
what exists); the depth loss is refused; runs are named as such; ``--frozen-past`` freezes the
labels the model reads; the released code's warp behaviour is an option of both inputs.
"""

from __future__ import annotations

import pytest
import torch

from occprophet.config import ConfigError, load_config
from occprophet.data.batch import CAMERA_KEYS, observed_occupancy, random_batch
from occprophet.scoring import freeze_past
from occprophet.model import build_model
from occprophet.model.occupancy_input import OccupancyInput
from occprophet.profiling import profile
from occprophet.tracking.tags import default_tags

OCCUPANCY = {"model.input": "occupancy"}


def _model_and_batch(overrides=OCCUPANCY, preset="cpu-smoke", seed=3):
    cfg = load_config(preset, overrides)
    torch.manual_seed(0)
    return cfg, build_model(cfg.model, cfg.grid, cfg.cameras).eval(), random_batch(cfg, batch_size=2, seed=seed)


def _forecast(model, batch):
    with torch.no_grad():
        return model(batch)


def test_input_is_each_feature_voxels_class_fractions():
    labels = torch.zeros(1, 2, 4, 4, 2, dtype=torch.uint8)   # (B, T, X, Y, Z), stride 2
    labels[0, 1, 0, 0, 0] = 1                                   # one GMO voxel of 8
    labels[0, 1, 2:, 2:, :] = 1                                 # a whole GMO feature voxel
    labels[0, 0, 0, 0, :] = 255                                 # ignore: counts for no class
    out = OccupancyInput(num_classes=2, feature_stride=2)(labels)
    assert out.shape == (1, 2, 2, 2, 2, 1)                      # (B, T, K, X', Y', Z')
    assert out[0, 1, 1, 0, 0, 0] == 1 / 8 and out[0, 1, 0, 0, 0, 0] == 7 / 8
    assert out[0, 1, 1, 1, 1, 0] == 1 and out[0, 1, 0, 1, 1, 0] == 0
    assert out[0, 0, 0, 0, 0, 0] == 6 / 8 and out[0, 0, 1, 0, 0, 0] == 0
    assert torch.all(out[0, 1].sum(0) == 1)


def test_future_labels_do_not_reach_the_forecast():
    """Nothing of the targets leaks into the input: changing every future label and flow leaves
    the forecast bit-identical, while changing an observed frame changes it."""
    cfg, model, batch = _model_and_batch()
    t = cfg.model.past_frames
    base = _forecast(model, batch)
    gen = torch.Generator().manual_seed(1)
    future = dict(batch, occupancy=batch["occupancy"].clone(), flow=torch.randn(
        batch["flow"].shape, generator=gen), flow_valid=~batch["flow_valid"])
    future["occupancy"][:, t:] = torch.randint(0, 2, future["occupancy"][:, t:].shape,
                                               generator=gen, dtype=torch.uint8)
    changed = _forecast(model, future)
    for key in base:
        assert torch.equal(base[key], changed[key]), key
    past = dict(batch, occupancy=batch["occupancy"].clone())
    past["occupancy"][:, 0] = 1 - past["occupancy"][:, 0].clamp(max=1)
    assert not torch.equal(_forecast(model, past)["occupancy"], base["occupancy"])


def test_no_image_side_is_built_and_profile_reports_what_exists():
    cfg, model, batch = _model_and_batch()
    names = {name for name, _ in model.named_children()}
    assert "image_encoder" not in names and "lift" not in names
    smoke = load_config("cpu-smoke")
    camera = build_model(smoke.model, smoke.grid, smoke.cameras)
    assert (sum(p.numel() for p in model.parameters())
            < sum(p.numel() for p in camera.voxel_net.parameters()))   # fewer input channels
    report = profile(cfg)
    assert set(report["breakdown"]) <= {"observer", "forecaster", "refiner", "heads"}
    assert report["input"]["source"] == "occupancy" and "image_size" not in report["input"]
    assert report["params_m"] == pytest.approx(sum(p.numel() for p in model.parameters()) / 1e6,
                                               abs=1e-3)
    no_cameras = {k: v for k, v in batch.items() if k not in CAMERA_KEYS}
    assert torch.equal(_forecast(model, no_cameras)["occupancy"],
                       _forecast(model, batch)["occupancy"])


def test_ocfnet_voxel_part_takes_the_same_input():
    # no image side, so OCFNet's ResNet50 requirement does not apply (cpu-smoke's backbone is r18)
    cfg, model, batch = _model_and_batch({**OCCUPANCY, "model.architecture": "ocfnet"})
    out = _forecast(model, batch)
    assert out["occupancy"].shape == (2, cfg.model.output_frames, 2, *cfg.grid.feature_shape)
    assert "image_encoder" not in dict(model.named_children())
    with pytest.raises(ConfigError, match="requires model.backbone='r50'"):  # with cameras it does
        load_config("cpu-smoke", {"model.architecture": "ocfnet"})


def test_depth_loss_is_refused_with_the_key_named():
    with pytest.raises(ConfigError, match=r"loss\.depth_weight=3 .*model\.input='occupancy'"):
        load_config("cpu-demo", OCCUPANCY)
    assert load_config("cpu-forecast").loss.depth_weight == 0


def test_runs_are_named_as_the_occupancy_setting():
    tags = default_tags(load_config("cpu-forecast"))
    assert tags["input"] == "occupancy" and "occupancy-in" in tags["variant"]
    camera = default_tags(load_config("cpu-demo"))
    assert camera["input"] == "cameras" and "occupancy" not in camera["variant"]
    assert load_config("cpu-forecast").to_flat_dict()["model.input"] == "occupancy"


def test_frozen_past_freezes_the_labels_the_model_reads_not_the_targets():
    cfg, model, batch = _model_and_batch()
    t = cfg.model.past_frames
    frozen = freeze_past(batch, t)
    seen = observed_occupancy(frozen, t)
    assert all(torch.equal(seen[:, k], batch["occupancy"][:, t - 1]) for k in range(t))
    assert torch.equal(frozen["occupancy"], batch["occupancy"])     # the targets are untouched
    assert not torch.equal(_forecast(model, frozen)["occupancy"],
                           _forecast(model, batch)["occupancy"])


@pytest.mark.parametrize("model_input", ["cameras", "occupancy"])
def test_released_warp_zeroes_the_past_and_keeps_the_present(model_input):
    """``warp_mode: released``: what the past frames show no longer matters (only their pose
    channels do); the present still does."""
    cfg, model, batch = _model_and_batch({"model.input": model_input,
                                          "model.warp_mode": "released"})
    key = "images" if model_input == "cameras" else "occupancy"
    base = _forecast(model, batch)["occupancy"]
    past, present = dict(batch), dict(batch)
    past[key], present[key] = batch[key].clone(), batch[key].clone()
    if key == "images":
        past[key][:, :2] = torch.randn_like(past[key][:, :2])
        present[key][:, 2] = torch.randn_like(present[key][:, 2])
    else:
        past[key][:, :2] = 1 - past[key][:, :2].clamp(max=1)
        present[key][:, 2] = 1 - present[key][:, 2].clamp(max=1)
    assert torch.equal(_forecast(model, past)["occupancy"], base)
    assert not torch.equal(_forecast(model, present)["occupancy"], base)
    moved = dict(batch, ego_motion=torch.eye(4).expand_as(batch["ego_motion"]).clone())
    assert not torch.equal(_forecast(model, moved)["occupancy"], base)   # pose channels kept
