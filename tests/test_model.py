"""The assembled models on the cpu-smoke preset: every variant trains, gradients reach every
parameter, outputs follow the batch contract, results are reproducible."""

import pytest
import torch

from occprophet.config import load_config
from occprophet.data.batch import random_batch
from occprophet.model import build_model
from occprophet.train.model_setup import build_training_model
from occprophet.sweep.spec import COMPONENT_VARIANTS
from occprophet.model.losses import occupancy_loss
from occprophet.train.optim import build_optimizer, build_scheduler, class_weight_at, lr_factor

VARIANTS = (
    [pytest.param(dict(overrides), id=f"components-{name}")
     for name, overrides in COMPONENT_VARIANTS.items()]
    + [pytest.param({"model.representation": r}, id=f"repr-{r}") for r in ("bev", "tpv")]
    + [pytest.param({"model.downsample_layers": n}, id=f"down-{n}") for n in (1, 2, 4)]
    + [pytest.param({"model.forecaster": "conditional_ta"}, id="forecaster-ta")]
    + [pytest.param({"model.backbone": b}, id=f"backbone-{b}") for b in ("r34", "r34-dcn-gc")]
    + [pytest.param({"model.future_frames": 2}, id="future-2")]
    + [pytest.param({"model.warp_mode": "nearest"}, id="warp-nearest")]
    + [pytest.param({"model.architecture": "ocfnet", "model.backbone": "r50"}, id="ocfnet")]
)


def _step(cfg, batch):
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    model.train()
    out = model(batch)
    losses = criterion(out, batch)
    losses["loss"].backward()
    return model, out, losses


@pytest.mark.parametrize("overrides", VARIANTS)
def test_variant_forward_backward(overrides):
    cfg = load_config("cpu-smoke", overrides)
    batch = random_batch(cfg, batch_size=1)
    model, out, losses = _step(cfg, batch)
    slots = cfg.model.output_frames
    assert out["occupancy"].shape == (1, slots, cfg.model.num_classes, *cfg.grid.feature_shape)
    assert out["flow"].shape == (1, slots, 3, *cfg.grid.feature_shape)
    assert torch.isfinite(losses["loss"]) and losses["loss"] > 0
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"parameters without gradient: {missing[:5]}"


def _zero_gradient_by_construction(model) -> set[str]:
    """Parameters whose gradient is exactly zero in exact arithmetic: the bias of each GCNet
    context block's attention logits (one shift of every logit of a softmax over positions;
    softmax is shift-invariant).  fp32 leaves a residue on some CPUs and none on others."""
    from occprophet.model.image_encoder import ContextBlock

    return {f"{name}.{rel}" for name, module in model.named_modules()
            if isinstance(module, ContextBlock) for rel in ContextBlock.SHIFT_INVARIANT}


@pytest.mark.numerics
def test_gradient_reaches_every_trainable_parameter_nonzero():
    """After one update (zero-initialised layers such as DCN offsets, context-block outputs and
    the flow bias move off zero), every trainable parameter receives a non-zero gradient, except
    those whose gradient is zero by construction (named by their rule, and checked to be zero up
    to rounding)."""
    cfg = load_config("cpu-smoke", {"model.backbone": "r34-dcn-gc"})
    batch = random_batch(cfg, batch_size=2)
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    model.train()
    optimizer = build_optimizer(model, cfg.train)
    for _ in range(2):
        optimizer.zero_grad()
        criterion(model(batch), batch)["loss"].backward()
        if _ == 0:
            optimizer.step()
    exempt = _zero_gradient_by_construction(model)
    params = dict(model.named_parameters())
    assert len(exempt) == 13 and exempt <= params.keys()   # one per r34 block of stages 2-4
    dead = [n for n, p in params.items() if n not in exempt and p.requires_grad
            and (p.grad is None or p.grad.abs().sum() == 0)]
    assert not dead, f"dead parameters: {dead}"
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert frozen and all(n.startswith("image_encoder.trunk.") for n in frozen)  # the stem only


@pytest.mark.numerics
def test_context_block_logit_bias_gradient_is_zero_by_construction():
    """The rule above, checked in float64 where rounding cannot hide it: the logit bias's
    gradient is ~1e-16 of the logit weight's, while the block's other parameters learn."""
    from occprophet.model.image_encoder import ContextBlock

    torch.manual_seed(0)
    block = ContextBlock(16).double()
    torch.nn.init.normal_(block.channel_add[-1].weight)   # past its zero (identity) init
    x = torch.randn(2, 16, 5, 7, dtype=torch.float64)
    (block(x) * torch.randn(2, 16, 5, 7, dtype=torch.float64)).sum().backward()
    bias, weight = block.attention_mask.bias.grad.abs().max(), block.attention_mask.weight.grad.abs().max()
    assert weight > 1e-3 and bias <= 1e-12 * weight


def test_same_seed_same_result_and_different_seed_differs():
    cfg = load_config("cpu-smoke")
    batch = random_batch(cfg, batch_size=1, seed=3)
    _, out_a, loss_a = _step(cfg, batch)
    _, out_b, loss_b = _step(cfg, batch)
    assert torch.equal(out_a["occupancy"], out_b["occupancy"])
    assert loss_a["loss"].item() == loss_b["loss"].item()
    torch.manual_seed(1)
    other = build_model(cfg.model, cfg.grid, cfg.cameras)
    assert not torch.equal(other(batch)["occupancy"], out_a["occupancy"])


def test_warp_changes_past_frames_only_when_ego_moves():
    cfg = load_config("cpu-smoke")
    batch = random_batch(cfg, batch_size=1)
    torch.manual_seed(0)
    model = build_model(cfg.model, cfg.grid, cfg.cameras).eval()
    static = dict(batch, ego_motion=torch.eye(4).expand_as(batch["ego_motion"]).clone())
    with torch.no_grad():
        moving_out = model(batch)["occupancy"]
        static_out = model(static)["occupancy"]
    assert not torch.allclose(moving_out, static_out)


def test_backbone_lr_groups_and_schedule():
    cfg = load_config("cpu-smoke")
    model = build_model(cfg.model, cfg.grid, cfg.cameras)
    optimizer = build_optimizer(model, cfg.train)
    lrs = {g["name"]: g["lr"] for g in optimizer.param_groups}
    assert lrs["backbone"] == pytest.approx(cfg.train.lr * cfg.train.backbone_lr_mult)
    n_params = sum(len(g["params"]) for g in optimizer.param_groups)
    assert n_params == sum(1 for p in model.parameters() if p.requires_grad)
    t = load_config("paper-nuscenes").train
    assert lr_factor(0, 1000, 24000, t) == pytest.approx(1 / 3)          # warm-up starts at 1/3
    assert lr_factor(500, 1000, 24000, t) == pytest.approx(1.0)          # reaches base at iter 500
    assert lr_factor(12 * 1000, 1000, 24000, t) == pytest.approx(0.5 * (1 + 1e-3))  # half-way
    assert lr_factor(12 * 1000 + 999, 1000, 24000, t) == pytest.approx(0.5 * (1 + 1e-3))  # per epoch
    assert lr_factor(24 * 1000, 1000, 24000, t) == pytest.approx(1e-3)   # ends at min_lr_ratio
    # a run cut to 6000 steps by max_steps anneals over its own length, not the 24 epochs
    assert lr_factor(3000, 1000, 6000, t) == pytest.approx(0.5 * (1 + 1e-3))
    # ... and one longer than its epochs does not collapse to min_lr after the last epoch
    assert lr_factor(2000, 1000, 48000, t) > 0.99
    step_t = t.model_copy(update={"lr_schedule": "cosine-step"})
    assert lr_factor(12 * 1000 + 500, 1000, 24000, step_t) < lr_factor(12 * 1000, 1000, 24000, step_t)
    scheduler = build_scheduler(optimizer, 10, 100, cfg.train)
    optimizer.step()
    scheduler.step()
    assert optimizer.param_groups[1]["lr"] == pytest.approx(cfg.train.lr * lr_factor(1, 10, 100, cfg.train))


def test_bf16_autocast_on_image_side_keeps_voxel_part_fp32():
    cfg = load_config("cpu-smoke", {"train.precision": "bf16"})
    batch = random_batch(cfg, batch_size=1)
    model, out, losses = _step(cfg, batch)
    assert out["occupancy"].dtype == torch.float32 and torch.isfinite(losses["loss"])


def test_class_weight_anneals_over_the_run_and_changes_the_loss():
    loss = load_config("cpu-smoke", {"loss.class_weight": 20.0, "loss.class_weight_final": 4.0}).loss
    assert class_weight_at(0, 200, loss) == pytest.approx(20.0)
    assert class_weight_at(100, 200, loss) == pytest.approx(12.0)   # the cosine's midpoint
    assert class_weight_at(200, 200, loss) == pytest.approx(4.0)
    assert class_weight_at(400, 200, loss) == pytest.approx(4.0)    # past the end: stays
    assert class_weight_at(5, 200, loss.model_copy(update={"class_weight_final": None})) is None
    cfg = load_config("cpu-smoke")
    batch = random_batch(cfg, seed=3)
    torch.manual_seed(0)
    model, criterion = build_training_model(cfg)
    out = model(batch)
    configured = criterion(out, batch)["loss_occupancy"].item()
    assert criterion(out, batch, cfg.loss.class_weight)["loss_occupancy"].item() == pytest.approx(configured)
    slots = out["occupancy"].shape[1]
    direct = cfg.loss.occupancy_weight * occupancy_loss(out["occupancy"], batch["occupancy"][:, -slots:], 2.0)
    assert criterion(out, batch, 2.0)["loss_occupancy"].item() == pytest.approx(direct.item())
    assert direct.item() != pytest.approx(configured)
