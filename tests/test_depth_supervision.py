"""Optional BEVDepth-style depth supervision (``loss.depth_weight``): targets, loss, model, profile."""

import math

import pytest
import torch

from occprophet.config import load_config
from occprophet.data import build_dataset, collate
from occprophet.data.batch import random_batch
from occprophet.train.model_setup import build_training_model
from occprophet.model.losses import (
    DepthBins, LossWeights, depth_bin_targets, depth_loss, downsample_min_depth, total_loss,
)
from occprophet.profiling import profile

# one camera, 4 x 8 pixels, stride 2 -> 2 x 4 feature pixels; bins start 2, step 0.5, D = 4: [2, 4)
_TARGET = torch.tensor([
    [0.0, 3.2, 0.0, 0.0, 9.0, 2.6, 3.6, 0.0],
    [2.7, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 3.99, 2.0, 0.0, 0.0, 4.0, 0.0],
    [0.0, 0.0, 4.0, 5.0, 0.0, 0.0, 0.0, 7.0],
])[None]  # (1, 4, 8)
_START, _STEP, _BINS, _STRIDE = 2.0, 0.5, 4, 2


def test_downsample_min_and_bins_by_hand():
    nearest = downsample_min_depth(_TARGET, _STRIDE)
    # per 2x2 patch the smallest positive depth; 0 where the patch has none
    torch.testing.assert_close(nearest, torch.tensor([[[2.7, 0.0, 1.0, 3.6], [0.0, 2.0, 0.0, 4.0]]]))
    index, valid = depth_bin_targets(nearest, _START, _STEP, _BINS)
    # 2.7 -> floor(1.4) = 1; 3.6 -> 3; 2.0 -> 0 (bin starts are inclusive); 1.0 is below start
    # (the patch's 2.6 does not rescue it: the minimum wins, as BEVDepth); 4.0 = stop is excluded
    assert valid.tolist() == [[[True, False, False, True], [False, True, False, False]]]
    assert index[valid].tolist() == [1, 3, 0]
    assert (index[~valid] == 0).all()
    # a size that is not a multiple of the stride is padded with "no measurement" (ceil, as the encoder)
    # (here the dropped last row and column never held a patch minimum, so nothing changes)
    torch.testing.assert_close(downsample_min_depth(_TARGET[:, :3, :7], _STRIDE), nearest)


def test_depth_loss_perfect_beats_uniform_and_empty_is_a_graph_zero():
    index, valid = depth_bin_targets(downsample_min_depth(_TARGET, _STRIDE), _START, _STEP, _BINS)
    perfect = torch.nn.functional.one_hot(index, _BINS).permute(0, 3, 1, 2).float()  # (1, D, 2, 4)
    uniform = torch.full_like(perfect, 1.0 / _BINS, requires_grad=True)
    loss_perfect = depth_loss(perfect, _TARGET, _START, _STEP, _STRIDE)
    loss_uniform = depth_loss(uniform, _TARGET, _START, _STEP, _STRIDE)
    assert float(loss_perfect) == pytest.approx(0.0, abs=1e-6)
    # per valid pixel: -log(1/D) - (D-1) log(1 - 1/D), averaged over the 3 valid pixels
    expected = -math.log(1 / _BINS) - (_BINS - 1) * math.log(1 - 1 / _BINS)
    assert float(loss_uniform) == pytest.approx(expected, rel=1e-5)
    assert loss_perfect < loss_uniform
    loss_uniform.backward()
    assert (uniform.grad[:, :, ~valid[0]] == 0).all() and uniform.grad.abs().sum() > 0

    empty = torch.full_like(perfect, 1.0 / _BINS, requires_grad=True)
    zero = depth_loss(empty, torch.zeros_like(_TARGET), _START, _STEP, _STRIDE)
    assert zero.item() == 0.0 and zero.requires_grad
    zero.backward()
    assert (empty.grad == 0).all()


def test_total_loss_keys_and_missing_targets():
    occ = torch.randn(1, 2, 2, 2, 2, 2, requires_grad=True)
    batch = {"occupancy": torch.zeros(1, 3, 2, 2, 2, dtype=torch.uint8)}
    pred = torch.full((1, 1, 1, _BINS, 2, 4), 1.0 / _BINS, requires_grad=True)
    bins = DepthBins(_START, _STEP, _STRIDE)
    off = total_loss({"occupancy": occ, "depth": pred}, {**batch, "depth": _TARGET[None, None]},
                     LossWeights(), bins)
    assert set(off) == {"loss", "loss_occupancy", "loss_flow"}
    on = total_loss({"occupancy": occ, "depth": pred}, {**batch, "depth": _TARGET[None, None]},
                    LossWeights(depth=3.0), bins)
    assert set(on) == {"loss", "loss_occupancy", "loss_flow", "loss_depth"}
    expected = 3.0 * (-math.log(1 / _BINS) - (_BINS - 1) * math.log(1 - 1 / _BINS))
    assert float(on["loss_depth"]) == pytest.approx(expected, rel=1e-5)
    assert float(on["loss"]) == pytest.approx(float(off["loss"]) + expected, rel=1e-5)
    with pytest.raises(ValueError, match=r"loss\.depth_weight.*data\.depth_targets"):
        total_loss({"occupancy": occ, "depth": pred}, batch, LossWeights(depth=3.0), bins)


def test_random_batch_depth_key():
    cfg = load_config("cpu-smoke")
    assert "depth" not in random_batch(cfg)
    on = load_config("cpu-smoke", {"loss.depth_weight": 3.0})
    h, w = cfg.cameras.image_size
    shape = (2, cfg.model.past_frames, cfg.cameras.num_cameras, h, w)
    for batch in (random_batch(on, 2), random_batch(cfg, 2, depth=True)):
        assert batch["depth"].shape == shape and batch["depth"].dtype == torch.float32
        assert (batch["depth"] == 0).any() and (batch["depth"] > 0).any()
    meta = random_batch(on, 2, device="meta")
    assert meta["depth"].shape == shape and meta["depth"].is_meta
    assert "depth" not in random_batch(on, 2, depth=False)


def _forward_and_grads(model, criterion, batch, part):
    torch.manual_seed(0)  # the same dropout masks in every call
    model.zero_grad(set_to_none=True)
    out = model(batch)
    losses = criterion(out, batch)
    sum(losses[k] for k in part).backward()
    return out, losses


def test_depth_gradient_reaches_depth_net_only_when_weighted():
    on_cfg = load_config("cpu-smoke", {"loss.depth_weight": 3.0})
    off_cfg = load_config("cpu-smoke")
    torch.manual_seed(0)
    on, on_criterion = build_training_model(on_cfg)
    off, off_criterion = build_training_model(off_cfg)
    on.train(), off.train()
    off.load_state_dict(on.state_dict())
    batch = random_batch(on_cfg, 1, seed=3)  # has depth targets
    depth_head = on.lift.depth_net.depth_conv

    out, losses = _forward_and_grads(on, on_criterion, batch, ["loss_depth"])
    h, w = on.lift.feat_size
    assert out["depth"].shape == (1, on_cfg.model.past_frames, on_cfg.cameras.num_cameras,
                                  on_cfg.model.depth_bins, h, w)
    assert torch.allclose(out["depth"].sum(dim=3), torch.ones(()), atol=1e-5)
    assert torch.isfinite(losses["loss_depth"]) and losses["loss_depth"] > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in depth_head[-1].parameters())
    trunk = [p for p in on.image_encoder.trunk.parameters() if p.requires_grad]
    assert all(p.grad is not None for p in trunk) and trunk[0].grad.abs().sum() > 0  # the backbone too
    # the depth loss does not touch the context path or the voxel part
    assert all(p.grad is None or (p.grad == 0).all() for p in on.lift.depth_net.context_conv.parameters())
    assert all(p.grad is None for p in on.voxel_net.parameters())

    _, on_losses = _forward_and_grads(on, on_criterion, batch, ["loss_occupancy", "loss_flow"])
    reference = [p.grad.clone() for p in depth_head.parameters()]
    out_off, off_losses = _forward_and_grads(off, off_criterion, batch, ["loss"])
    assert "depth" not in out_off and set(off_losses) == {"loss", "loss_occupancy", "loss_flow"}
    assert float(off_losses["loss"]) == pytest.approx(
        float(on_losses["loss_occupancy"] + on_losses["loss_flow"]), rel=1e-5)
    # weight 0: the depth head's gradient is exactly the occupancy + flow one (no depth term)
    for got, want in zip((p.grad for p in off.lift.depth_net.depth_conv.parameters()), reference):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-7)


def test_depth_loss_is_fp32_under_bf16_image_side():
    cfg = load_config("cpu-smoke", {"loss.depth_weight": 3.0, "train.precision": "bf16"})
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    batch = random_batch(cfg)
    losses = criterion(model.train()(batch), batch)  # the lift (and its softmax) ran under CPU bf16 autocast
    assert losses["loss_depth"].dtype == torch.float32 and torch.isfinite(losses["loss_depth"])
    losses["loss"].backward()
    assert torch.isfinite(model.lift.depth_net.depth_conv[-1].weight.grad).all()


def test_synthetic_batch_depth_loss_and_backward():
    cfg = load_config("cpu-smoke", {"loss.depth_weight": 3.0})
    dataset = build_dataset(cfg, "train")
    batch = collate([dataset[0]])
    m = cfg.model
    h, w = cfg.cameras.image_size
    assert batch["depth"].shape == (1, m.past_frames, cfg.cameras.num_cameras, h, w)
    # the rendered depth is dense (0 = sky): most feature pixels get a target bin
    index, valid = depth_bin_targets(downsample_min_depth(batch["depth"], m.image_stride),
                                     m.depth_start, m.depth_step, m.depth_bins)
    assert valid.float().mean() > 0.5 and index[valid].unique().numel() > m.depth_bins // 2
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    losses = criterion(model.train()(batch), batch)
    assert torch.isfinite(losses["loss_depth"]) and losses["loss_depth"] > 0
    losses["loss"].backward()
    assert model.lift.depth_net.depth_conv[-1].weight.grad.abs().sum() > 0


def test_synthetic_depth_follows_depth_targets():
    off = load_config("cpu-smoke", {"data.depth_targets": "off"})
    assert "depth" not in build_dataset(off, "train")[0]
    from occprophet.data.synthetic import SyntheticDataset
    debug = SyntheticDataset(off, "train", debug=True)[0]
    assert {"depth", "hit"} <= set(debug)
    # "auto" (default): only when the depth loss reads it
    assert "depth" not in build_dataset(load_config("cpu-smoke"), "train")[0]
    sample = build_dataset(load_config("cpu-smoke", {"loss.depth_weight": 3.0}), "train")[0]
    assert "depth" in sample and "hit" not in sample
    assert torch.equal(sample["depth"], debug["depth"])
    on = load_config("cpu-smoke", {"data.depth_targets": "on"})
    assert "depth" in build_dataset(on, "train")[0]


def test_depth_supervision_adds_no_parameters_or_macs():
    """Paper preset on the meta device: the depth loss only reads what the lift already computes."""
    off = profile(load_config("paper-nuscenes"))
    on = profile(load_config("paper-nuscenes", {"loss.depth_weight": 3.0}))
    assert on["params_m"] == off["params_m"] and on["params_all_m"] == off["params_all_m"]
    assert on["macs_g"] == off["macs_g"]


def test_train_step_and_validate_with_depth_loss():
    from occprophet.train.steps import TrainRunner

    cfg = load_config("cpu-smoke", {"loss.depth_weight": 3.0, "data.train_sequences": 2,
                                    "data.val_sequences": 1, "train.max_steps": 1})
    runner = TrainRunner(cfg)
    stats = runner.train_step(runner.next_batch())
    assert stats["loss_depth"] > 0
    assert stats["loss"] == pytest.approx(stats["loss_occupancy"] + stats["loss_flow"] + stats["loss_depth"],
                                          rel=1e-5)
    values, _ = runner.validate()
    assert math.isfinite(values["val/loss"]) and values["val/loss"] > values["val/loss_occupancy"]


def test_lift_at_target_depth_places_each_pixel_at_its_bin():
    """``model.lift_depth: target``: the lifted distribution is the one-hot bin of each feature
    pixel's nearest target depth (zero where it has none), the depth branch is frozen and gets
    no gradient, the rest trains; the dataset renders the depth it needs."""
    cfg = load_config("cpu-smoke", {"model.lift_depth": "target"})
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    model.train()
    lift = model.lift
    target = torch.zeros(1, *cfg.cameras.image_size)
    target[0, :4, :8] = 5.5                                  # patch (0, 0): bin floor((5.5 - 1) / 2) = 2
    target[0, 8:16, 8:16] = 30.0                             # beyond depth_stop 25: no bin
    dist = lift.target_distribution(target)                  # (1, D, h, w)
    assert dist.shape == (1, cfg.model.depth_bins, *lift.feat_size)
    assert dist[0, :, 0, 0].tolist() == [0.0, 0.0, 1.0] + [0.0] * (cfg.model.depth_bins - 3)
    assert dist[0, :, 1, 1].sum() == 0 and dist.sum() == 1   # out of range and empty lift nothing

    sample = build_dataset(cfg, "train")[0]
    assert "depth" in sample                                 # "auto" renders it for the lift
    batch = collate([sample])
    losses = criterion(model(batch), batch)
    assert set(losses) == {"loss", "loss_occupancy", "loss_flow"}
    losses["loss"].backward()
    assert all(not p.requires_grad and p.grad is None for p in lift.depth_net.depth_conv.parameters())
    assert lift.depth_net.context_conv.weight.grad.abs().sum() > 0
    assert cfg.model.input_label == "cameras (lift at the target depth)"
    with pytest.raises(ValueError, match="needs the batch's 'depth' targets"):
        model({k: v for k, v in batch.items() if k != "depth"})
    # it profiles on the meta device, without the frozen depth branch's parameters
    assert profile(cfg)["params_m"] < profile(load_config("cpu-smoke"))["params_m"]


@pytest.mark.parametrize("overrides, message", [
    ({"model.lift_depth": "target", "loss.depth_weight": 3.0}, "does not use: set loss.depth_weight=0"),
    ({"model.lift_depth": "target", "model.input": "occupancy"}, "has no image side"),
])
def test_lift_at_target_depth_refuses_what_cannot_apply(overrides, message):
    from occprophet.config import ConfigError
    with pytest.raises(ConfigError, match=message):
        load_config("cpu-smoke", overrides)
