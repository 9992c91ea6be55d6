"""Voxel side of OccProphet: attention blocks, TAF, E4A, Forecaster, branch, heads, losses.

Everything runs at toy size on one CPU thread; paper-size checks are done on the meta device
(parameter counts against the official model, and shape-only forwards).
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from occprophet.config import ConfigError, load_config
from occprophet.model.attention import (
    SwinBlock, TemporalAttention, WindowAttention2d, _merge, _partition,
)
from occprophet.model.branch import ForecastBranch
from occprophet.model.e4a import E4A, make_divisible, make_e4a_factory, padded_size
from occprophet.model.forecaster import FORECASTER_MODES, Forecaster, dynamic_conv
from occprophet.model.heads import FlowHead, OccupancyHead
from occprophet.model.layers import count_parameters
from occprophet.model.losses import (
    LossWeights, class_weights, flow_loss, occupancy_loss, total_loss,
)
from occprophet.model.taf import TriplingAttentionFusion

torch.set_num_threads(1)

C, CPH, WIN = 8, 4, 4          # toy width, channels per head, window


def tiny_factory(downsample_layers: int = 2):
    return make_e4a_factory(C, downsample_layers=downsample_layers, window_size=WIN,
                            channels_per_head=CPH)


# --------------------------------------------------------------------------- attention blocks

def test_temporal_attention_shapes_and_leading_dims():
    ta = TemporalAttention(C, 2, timesteps=3)
    assert ta(torch.randn(2, 3, C)).shape == (2, 3, C)
    assert ta(torch.randn(2, 4, 5, 3, C)).shape == (2, 4, 5, 3, C)
    with pytest.raises(ValueError):
        ta(torch.randn(2, 4, C))


def test_temporal_attention_is_causal():
    torch.manual_seed(0)
    ta = TemporalAttention(C, 2, timesteps=5).eval()
    x = torch.randn(3, 5, C)
    x2 = x.clone()
    x2[:, 3] += 10 * torch.randn(3, C)            # change a later frame
    y, y2 = ta(x), ta(x2)
    torch.testing.assert_close(y[:, :3], y2[:, :3])   # earlier steps unchanged
    assert not torch.allclose(y[:, 3:], y2[:, 3:])    # the changed step and later ones do move


def test_swin_block_shapes_non_multiple_and_small_map():
    block = SwinBlock(C, 2, window_size=WIN)
    for h, w in [(8, 8), (6, 5), (2, 3)]:
        assert block(torch.randn(2, h, w, C)).shape == (2, h, w, C)


def test_window_attention_padding_is_masked():
    """Valid outputs must not depend on the content of the padded tokens."""
    torch.manual_seed(0)
    attn = WindowAttention2d(C, 2, window_size=WIN).eval()
    b, h, w = 2, 6, 5                                   # pads to 8 x 8 (4 windows)
    x = torch.randn(b, h, w, C)
    out = attn(x)

    def run_with_padding(fill: torch.Tensor, masked: bool) -> torch.Tensor:
        xp = fill.clone()
        xp[:, :h, :w] = x                               # garbage in the padded region
        mask = attn._mask(b, h, w, 8, 8, xp)
        if not masked:                                  # relative bias only
            mask = attn._mask(b, 8, 8, 8, 8, xp)
        win = attn.attn(_partition(xp, WIN), attn_mask=mask)
        return _merge(win, WIN, b, 8, 8)[:, :h, :w]

    garbage = 100 * torch.randn(b, 8, 8, C)
    torch.testing.assert_close(run_with_padding(garbage, masked=True), out)
    torch.testing.assert_close(run_with_padding(torch.zeros(b, 8, 8, C), masked=True), out)
    # the test is sensitive: without the mask, garbage padding leaks into the valid region
    assert not torch.allclose(run_with_padding(garbage, masked=False), out)


def test_window_attention_matches_explicit_softmax():
    """One window by hand: softmax(q k^T / sqrt(d) + bias) over the valid keys only."""
    torch.manual_seed(1)
    attn = WindowAttention2d(C, 2, window_size=WIN).eval()
    x = torch.randn(1, 3, 3, C)                         # one window, 9 valid of 16 tokens
    out = attn(x)
    tokens = F.pad(x, (0, 0, 0, 1, 0, 1)).reshape(16, C)
    qkv = attn.attn.qkv(tokens).view(16, 3, 2, C // 2).permute(1, 2, 0, 3)
    q, k, v = qkv[0], qkv[1], qkv[2]                    # (heads, 16, d)
    coords = [(i, j) for i in range(WIN) for j in range(WIN)]
    bias = torch.stack([torch.stack([
        attn.relative_position_bias_table[(a[0] - b_[0] + WIN - 1) * (2 * WIN - 1)
                                          + (a[1] - b_[1] + WIN - 1)]
        for b_ in coords]) for a in coords]).permute(2, 0, 1)   # (heads, 16, 16)
    valid = torch.tensor([i < 3 and j < 3 for i, j in coords])
    logits = q @ k.transpose(1, 2) / math.sqrt(C // 2) + bias
    logits[:, :, ~valid] = float("-inf")
    y = (logits.softmax(-1) @ v).transpose(0, 1).reshape(16, C)
    y = attn.attn.proj(y).view(4, 4, C)[:3, :3]
    torch.testing.assert_close(out[0], y)


# --------------------------------------------------------------------------- TAF / E4A

def test_taf_shapes_and_residual():
    u = torch.randn(1, 3, C, 6, 5, 3)
    for residual in (False, True):
        taf = TriplingAttentionFusion(C, 2, timesteps=3, window_size=WIN, residual=residual)
        assert taf(u).shape == u.shape


def test_make_divisible_rule():
    assert make_divisible(10, 8) == 16 and padded_size(10, 8) == 16   # official Z 10 -> 16
    assert padded_size(128, 8) == 128
    assert make_divisible(130, 8) == 128 and padded_size(130, 8) == 136   # never crop
    assert all(padded_size(n, d) % d == 0 and padded_size(n, d) >= n
               for n in range(1, 40) for d in (2, 4, 8, 16))


@pytest.mark.parametrize("layers", [1, 2, 3, 4])
def test_e4a_every_depth(layers):
    torch.manual_seed(0)
    e4a = E4A(5, C, timesteps=2, downsample_layers=layers, window_size=WIN,
              channels_per_head=CPH)
    x = torch.randn(1, 2, 5, 16, 16, 4)
    assert e4a(x).shape == (1, 2, C, 16, 16, 4)


def test_e4a_odd_grid_and_no_in_proj():
    e4a = E4A(C, C, timesteps=2, downsample_layers=2, window_size=WIN, channels_per_head=CPH)
    assert isinstance(e4a.in_proj, torch.nn.Identity)
    assert e4a(torch.randn(1, 2, C, 7, 9, 3)).shape == (1, 2, C, 7, 9, 3)


def test_e4a_bad_heads():
    with pytest.raises(ValueError, match="channels_per_head"):
        E4A(4, 6, timesteps=2, downsample_layers=1, channels_per_head=8)


# --------------------------------------------------------------------------- Forecaster

@pytest.mark.parametrize("mode", FORECASTER_MODES)
def test_forecaster_modes(mode):
    fc = Forecaster(mode, C, in_frames=2, out_frames=3)
    out = fc(torch.randn(2, 2, C, 4, 4, 2))
    assert out.shape == (2, 3, C, 4, 4, 2)


def test_forecaster_unknown_mode_lists_allowed():
    with pytest.raises(ValueError, match="conditional, conditional_ta, linear"):
        Forecaster("dynamic", C, 2, 3)


def test_dynamic_conv_equals_per_sample_matmul():
    torch.manual_seed(0)
    w, x = torch.randn(3, 6, 4), torch.randn(3, 4, 2, 3, 2)
    ref = torch.stack([(w[i] @ x[i].reshape(4, -1)).view(6, 2, 3, 2) for i in range(3)])
    torch.testing.assert_close(dynamic_conv(w[..., None, None, None], x), ref)


def test_dynamic_conv_with_a_spatial_kernel_is_a_per_sample_conv3d():
    """forecaster_kernel_size > 1: each sample is convolved with its own (same-padded) kernel."""
    torch.manual_seed(0)
    w, x = torch.randn(2, 6, 4, 3, 3, 3), torch.randn(2, 4, 5, 4, 3)
    ref = torch.cat([torch.nn.functional.conv3d(x[i:i + 1], w[i], padding=1) for i in range(2)])
    torch.testing.assert_close(dynamic_conv(w, x), ref)


@pytest.mark.parametrize("mode", FORECASTER_MODES)
def test_forecaster_kernel_moves_information_between_voxels(mode):
    """kernel 1: a voxel's future depends only on its own past; kernel 3: also on its neighbours'.
    (The conditional modes' global condition reaches every voxel, so it is held fixed here.)"""
    for k, reaches in ((1, False), (3, True)):
        torch.manual_seed(0)
        fc = Forecaster(mode, C, in_frames=2, out_frames=3, kernel_size=k).eval()
        x = torch.randn(2, 2, C, 5, 5, 3)
        if mode != "linear":
            cond = fc.pred_kernel(torch.randn(2, 2 * C)).detach()
            fc.pred_kernel.register_forward_hook(lambda *_, cond=cond: cond)
        x.requires_grad_(True)
        fc(x)[:, :, :, 2, 2, 1].sum().backward()
        neighbour = x.grad[:, :, :, 1, 2, 1].abs().sum().item()
        assert (neighbour > 0) == reaches, (mode, k, neighbour)
    with pytest.raises(ValueError, match="odd"):
        Forecaster(mode, C, 2, 3, kernel_size=2)
    with pytest.raises(ConfigError, match=r"forecaster_kernel_size must be odd, got 2"):
        load_config("cpu-smoke", {"model.forecaster": mode, "model.forecaster_kernel_size": 2})


def test_conditional_forecaster_by_hand():
    """Time folding t*C + c on both sides, per-sample weights from the condition, BN + ReLU."""
    torch.manual_seed(0)
    t_in, t_out, b = 2, 3, 2
    fc = Forecaster("conditional", C, t_in, t_out).eval()
    torch.nn.init.normal_(fc.norm.running_mean)
    obs = torch.randn(b, t_in, C, 3, 2, 2)
    cond = fc.condition(obs.flatten(0, 1).mean((2, 3, 4), keepdim=True)).view(b, t_in * C)
    out = torch.empty(b, t_out * C, 3, 2, 2)
    for i in range(b):
        w = fc.pred_kernel(cond[i]).view(t_out * C, t_in * C)
        folded = torch.cat([obs[i, t] for t in range(t_in)], dim=0)   # channel t*C + c
        out[i] = (w @ folded.reshape(t_in * C, -1)).view(t_out * C, 3, 2, 2)
    ref = torch.relu(fc.norm(out)).view(b, t_out, C, 3, 2, 2)
    torch.testing.assert_close(fc(obs), ref)


# --------------------------------------------------------------------------- branch + heads

COMBOS = list(itertools.product([True, False], FORECASTER_MODES, [True, False]))


@pytest.mark.parametrize("observer,forecaster,refiner", COMBOS)
def test_branch_every_combination_trains(observer, forecaster, refiner):
    torch.manual_seed(0)
    branch = ForecastBranch(6, C, in_frames=2, out_frames=3, observer=observer,
                            forecaster=forecaster, refiner=refiner,
                            representation_factory=tiny_factory())
    head = OccupancyHead(C, 2)
    x = torch.randn(1, 2, 6, 8, 8, 4)
    v = branch(x)
    assert v.shape == (1, 3, C, 8, 8, 4)
    logits = head(v)
    assert logits.shape == (1, 3, 2, 8, 8, 4)
    logits.square().mean().backward()
    missing = [n for n, p in itertools.chain(branch.named_parameters(), head.named_parameters())
               if p.requires_grad and p.grad is None]
    assert not missing, missing


def test_branch_without_all_is_two_small_layers():
    branch = ForecastBranch(6, C, 2, 3, observer=False, forecaster="linear", refiner=False)
    # 1x1x1 conv(6->8)+BN, Conv3d(16 -> 24, k=1, bias)
    assert count_parameters(branch) == 6 * C + 2 * C + (2 * C) * (3 * C) + 3 * C


def test_heads_shapes_and_flow_bias():
    v = torch.randn(2, 3, C, 4, 4, 2)
    assert OccupancyHead(C, 3)(v).shape == (2, 3, 3, 4, 4, 2)
    flow = FlowHead(C)
    assert flow(v).shape == (2, 3, 3, 4, 4, 2)
    assert torch.all(flow.out.bias == 0)
    assert OccupancyHead(C, 2).out.bias is None


def test_determinism_with_seed():
    def build_and_run():
        torch.manual_seed(123)
        branch = ForecastBranch(6, C, 2, 3, representation_factory=tiny_factory())
        x = torch.randn(1, 2, 6, 8, 8, 4)
        return branch(x), [p.detach().clone() for p in branch.parameters()]

    (y1, p1), (y2, p2) = build_and_run(), build_and_run()
    torch.testing.assert_close(y1, y2, rtol=0, atol=0)
    assert all(torch.equal(a, b) for a, b in zip(p1, p2))


# --------------------------------------------------------------------------- paper size (meta)

def _params_m(module) -> float:
    return count_parameters(module) / 1e6


def test_paper_size_parameter_counts_on_meta():
    with torch.device("meta"):
        observer = E4A(70, 32, timesteps=3)
        refiner = E4A(32, 32, timesteps=9)
        forecaster = Forecaster("conditional", 32, 3, 6)
        occ_head, flow_head = OccupancyHead(32, 2), FlowHead(32)
    # official: 6.892 M / 6.840 M per branch; Forecaster 1.802 M minus its unused TA (12,864)
    for got, want in [(_params_m(observer), 6.892), (_params_m(refiner), 6.840),
                      (_params_m(forecaster), 1.802 - 0.012864),
                      (_params_m(occ_head), 0.0283), (_params_m(flow_head), 0.0283)]:
        assert abs(got - want) / want < 0.02, (got, want)
    assert next(observer.parameters()).is_meta


def test_paper_size_branch_forward_on_meta():
    with torch.device("meta"):
        branch = ForecastBranch(70, 32, 3, 6)
        head = OccupancyHead(32, 2)
        v = branch(torch.empty(1, 3, 70, 128, 128, 10))
        logits = head(v)
    assert v.is_meta and v.shape == (1, 6, 32, 128, 128, 10)
    assert logits.shape == (1, 6, 2, 128, 128, 10)


def test_all_modules_run_on_meta():
    with torch.device("meta"):
        x = torch.empty(2, 3, C)
        assert TemporalAttention(C, 2, 3)(x).is_meta
        assert SwinBlock(C, 2, WIN)(torch.empty(2, 6, 5, C)).shape == (2, 6, 5, C)
        u = torch.empty(1, 3, C, 6, 5, 3)
        assert TriplingAttentionFusion(C, 2, 3, window_size=WIN)(u).shape == u.shape
        for layers in (1, 2, 3, 4):
            e4a = E4A(6, C, 2, downsample_layers=layers, window_size=WIN, channels_per_head=CPH)
            assert e4a(torch.empty(1, 2, 6, 16, 16, 4)).shape == (1, 2, C, 16, 16, 4)
        for mode in FORECASTER_MODES:
            assert Forecaster(mode, C, 2, 3)(torch.empty(1, 2, C, 4, 4, 2)).is_meta
        for observer, forecaster, refiner in COMBOS:
            branch = ForecastBranch(6, C, 2, 3, observer, forecaster, refiner, tiny_factory())
            v = branch(torch.empty(1, 2, 6, 8, 8, 4))
            assert v.is_meta and v.shape == (1, 3, C, 8, 8, 4)
        logits = OccupancyHead(C, 2)(v)
        flow = FlowHead(C)(v)
        target = torch.empty(1, 3, 16, 16, 8, dtype=torch.uint8)
        assert occupancy_loss(logits, target).is_meta
        assert flow_loss(flow, torch.empty_like(flow),
                         torch.empty(1, 3, 8, 8, 4, dtype=torch.bool)).is_meta


# --------------------------------------------------------------------------- losses

def test_occupancy_loss_by_hand_with_ignore():
    # 4 voxels on a (1, 1, 4) grid: labels 0, 1, 255 (ignored), 1; K=2; weights [1, 5]
    z = torch.tensor([[2.0, -1.0, 7.0, 0.5], [0.0, 1.0, -3.0, 0.5]])        # (K, 4)
    logits = z.view(1, 1, 2, 1, 1, 4).requires_grad_()
    target = torch.tensor([0, 1, 255, 1], dtype=torch.uint8).view(1, 1, 1, 1, 4)

    def nll(col, label):
        a, b = z[0, col].item(), z[1, col].item()
        return math.log(math.exp(a) + math.exp(b)) - (a, b)[label]

    want = (1 * nll(0, 0) + 5 * nll(1, 1) + 5 * nll(3, 1)) / (1 + 5 + 5)
    got = occupancy_loss(logits, target, class_weight=5.0)
    assert got.item() == pytest.approx(want, rel=1e-6)
    got.backward()
    assert torch.all(logits.grad[..., 2] == 0)                    # ignored voxel: no gradient


def test_occupancy_loss_upsampling_matches_torch_and_checkpoint():
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 3, 2, 3, 2, requires_grad=True)
    target = torch.randint(0, 3, (2, 3, 8, 12, 8), dtype=torch.uint8)
    target[0, 1, :3] = 255
    up = F.interpolate(logits.flatten(0, 1), size=(8, 12, 8), mode="trilinear",
                       align_corners=False)
    ref = F.cross_entropy(up, target.flatten(0, 1).long(), weight=class_weights(3, 4.0),
                          ignore_index=255)
    ref_grad, = torch.autograd.grad(ref, logits)
    for ckpt in (True, False):
        got = occupancy_loss(logits, target, class_weight=4.0, checkpoint_slots=ckpt)
        grad, = torch.autograd.grad(got, logits)
        torch.testing.assert_close(got, ref)
        torch.testing.assert_close(grad, ref_grad)


def test_occupancy_loss_all_ignored_is_zero_with_grad():
    logits = torch.randn(1, 2, 2, 2, 2, 2, requires_grad=True)
    target = torch.full((1, 2, 4, 4, 4), 255, dtype=torch.uint8)
    loss = occupancy_loss(logits, target)
    assert loss.item() == 0.0
    loss.backward()
    assert logits.grad is not None and torch.all(logits.grad == 0)


def test_flow_loss_by_hand_and_no_valid():
    pred = torch.zeros(1, 1, 3, 1, 1, 2, requires_grad=True)
    target = torch.tensor([[0.5, 255.0], [-2.0, 255.0], [0.0, float("nan")]]).view(1, 1, 3, 1, 1, 2)
    valid = torch.tensor([True, False]).view(1, 1, 1, 1, 2)
    loss = flow_loss(pred, target, valid)
    want = (0.5 * 0.5 ** 2 + (2.0 - 0.5) + 0.0) / 3              # SmoothL1 beta=1, 3 comps
    assert loss.item() == pytest.approx(want)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and torch.all(pred.grad[..., 1] == 0)

    pred2 = torch.randn(1, 2, 3, 2, 2, 2, requires_grad=True)
    none = flow_loss(pred2, torch.randn_like(pred2), torch.zeros(1, 2, 2, 2, 2, dtype=torch.bool))
    assert none.item() == 0.0 and none.requires_grad
    none.backward()
    assert torch.all(pred2.grad == 0)


def test_total_loss_weights_and_target_slots():
    torch.manual_seed(0)
    occ = torch.randn(1, 2, 2, 2, 2, 2, requires_grad=True)
    flow = torch.randn(1, 2, 3, 2, 2, 2, requires_grad=True)
    labels = torch.randint(0, 2, (1, 5, 4, 4, 4), dtype=torch.uint8)
    flow_target = torch.randn(1, 5, 3, 2, 2, 2)
    flow_target[:, :, :, 0] = 255                                  # fill -> invalid
    batch = {"occupancy": labels, "flow": flow_target}
    out = total_loss({"occupancy": occ, "flow": flow}, batch)
    assert set(out) == {"loss", "loss_occupancy", "loss_flow"}
    want_occ = 0.5 * occupancy_loss(occ, labels[:, -2:])
    valid = torch.ones(1, 2, 2, 2, 2, dtype=torch.bool)
    valid[:, :, 0] = False
    want_flow = 0.05 * flow_loss(flow, flow_target[:, -2:], valid)
    torch.testing.assert_close(out["loss_occupancy"], want_occ)
    torch.testing.assert_close(out["loss_flow"], want_flow)
    torch.testing.assert_close(out["loss"], want_occ + want_flow)
    # an explicit validity mask wins over the fill rule
    explicit = total_loss({"occupancy": occ, "flow": flow},
                          {**batch, "flow_valid": torch.zeros(1, 5, 2, 2, 2, dtype=torch.bool)},
                          LossWeights(occupancy=1.0, flow=1.0))
    assert explicit["loss_flow"].item() == 0.0
    explicit["loss"].backward()
    assert occ.grad is not None and flow.grad is not None
