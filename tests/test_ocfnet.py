"""OCFNet voxel part: shapes, gradients, meta-device build and the paper-size cost guard."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from occprophet.config import ConfigError, load_config
from occprophet.model.ocfnet import RESNET3D_BLOCKS, OCFNetVoxelNet

torch.set_num_threads(1)

# tiny: the cpu-smoke feature grid (16x16x4), 3 -> 6 frames, widths 6/12/24/48, 4 ch per frame
TINY = dict(in_channels=5, in_frames=3, out_frames=6, num_classes=2, channels=6, fpn_channels=24)
GRID = (16, 16, 4)

# paper size (Cam4DOcc OCFNet_in_Cam4DOcc_V1.1): 70 ch x 3 frames -> 6 slots, 128x128x10
PAPER = dict(in_channels=70, in_frames=3, out_frames=6, num_classes=2)
PAPER_GRID = (128, 128, 10)
PAPER_PARAMS = 330_842_707  # = expected_params(...) below, i.e. 165.42 M per branch
PAPER_MACS = 1_738.94e9  # conv/matmul MACs (FlopCounterMode FLOPs / 2), both branches and heads


def _bn(c: int) -> int:
    return 2 * c


def expected_params(in_channels, in_frames, out_frames, num_classes, channels=96,
                    fpn_channels=192, channel_mults=(1, 2, 4, 8), depth=18) -> int:
    """Parameter count written out from the upstream architecture (no module is built)."""
    widths = [channels * m for m in channel_mults]
    preds = [w * out_frames // in_frames for w in widths]
    blocks = RESNET3D_BLOCKS[depth]
    strides = (1, 2, 2, 2)

    def branch(out_ch: int, out_bias: bool) -> int:
        n = in_channels * in_frames * widths[0] + _bn(widths[0])  # 1x1x1 input projection
        prev = widths[0]
        for w, nb, s in zip(widths, blocks, strides):  # ResNet BasicBlocks, 3x3x3
            for b in range(nb):
                cin = prev if b == 0 else w
                n += 27 * cin * w + _bn(w) + 27 * w * w + _bn(w)
                if b == 0 and (s != 1 or cin != w):
                    n += cin * w + _bn(w)  # 1x1x1 projection shortcut
            prev = w
        for w, p in zip(widths, preds):  # Predictor: 5 residual (3,3,1) blocks
            chain = [w, w, w, p, p, p]
            for a, b in zip(chain, chain[1:]):
                n += 9 * a * b + _bn(b) + ((a * b + _bn(b)) if a != b else 0)
        for p in preds:  # FPN3D: lateral 1x1x1 + output 3x3x3, conv-BN-ReLU
            n += p * fpn_channels + _bn(fpn_channels) + 27 * fpn_channels ** 2 + _bn(fpn_channels)
        c, levels = fpn_channels // out_frames, len(widths)
        mid = c // 2
        n += levels * (27 * c * c + _bn(c))  # per-level 3x3x3 conv-BN-ReLU
        n += c * mid + _bn(mid) + mid * levels  # soft weights
        n += c * mid + _bn(mid) + mid * out_ch + (out_ch if out_bias else 0)  # prediction
        return n

    return branch(num_classes, False) + branch(3, True)


def _numel(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_output_shapes_and_gradients():
    torch.manual_seed(0)
    model = OCFNetVoxelNet(**TINY).train()
    x = torch.randn(2, 3, TINY["in_channels"], *GRID)
    out = model(x)
    assert out["occupancy"].shape == (2, 6, 2, *GRID)
    assert out["flow"].shape == (2, 6, 3, *GRID)
    assert torch.isfinite(out["occupancy"]).all() and torch.isfinite(out["flow"]).all()
    # random projections, so no gradient cancels by symmetry (e.g. through a train-mode BN)
    loss = (out["occupancy"] * torch.randn_like(out["occupancy"])).sum() \
        + (out["flow"] * torch.randn_like(out["flow"])).sum()
    loss.backward()
    dead = [name for name, p in model.named_parameters()
            if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
    assert dead == [], f"parameters without gradient: {dead}"  # there are none by design


def test_channel_blocks_map_to_frames():
    # each output frame reads its own channel block of the FPN output (upstream view semantics):
    # perturbing FPN channels of frame 0 only must leave the other frames unchanged
    torch.manual_seed(0)
    model = OCFNetVoxelNet(**TINY).eval()
    branch = model.occupancy
    x = torch.randn(1, 3 * TINY["in_channels"], *GRID)
    feats = branch.neck([p(f) for p, f in zip(branch.predictor, branch.encoder(x))])
    per_frame = TINY["fpn_channels"] // TINY["out_frames"]

    def head(fs):
        fs = [f.reshape(TINY["out_frames"], -1, *f.shape[2:]) for f in fs]
        return branch.head(fs)

    base = head(feats)
    bumped = [f.clone() for f in feats]
    bumped[0][:, :per_frame] += 1.0
    moved = head(bumped)
    assert not torch.allclose(base[0], moved[0])
    assert torch.allclose(base[1:], moved[1:])


def test_tiny_on_meta():
    with torch.device("meta"):
        model = OCFNetVoxelNet(**TINY)
        out = model(torch.empty(1, 3, TINY["in_channels"], *GRID))
    assert out["occupancy"].is_meta and out["occupancy"].shape == (1, 6, 2, *GRID)
    assert out["flow"].shape == (1, 6, 3, *GRID)
    assert _numel(model) == expected_params(**TINY)


def test_one_stage_by_hand():
    # paper encoder stage 0: 2 BasicBlocks at 96 ch, stride 1, identity shortcuts:
    # 4 convs 3x3x3 96->96 (4 * 27*96*96 = 995,328) + 4 BN (4 * 2*96 = 768) = 996,096
    with torch.device("meta"):
        model = OCFNetVoxelNet(**PAPER)
    assert _numel(model.occupancy.encoder.stages[0]) == 996_096
    # predictor level 0 (96 -> 192 ch, kernel 3x3x1): 2 x (9*96*96 + 192) + (9*96*192 + 384
    # + 1x1 proj 96*192 + 384) + 2 x (9*192*192 + 384) = 166,272 + 185,088 + 664,320
    assert _numel(model.occupancy.predictor[0]) == 1_015_680
    # FPN3D level 0: lateral 192*192 + 384, output 27*192*192 + 384
    assert _numel(model.occupancy.neck.lateral[0]) + _numel(model.occupancy.neck.output[0]) \
        == 192 * 192 + 384 + 27 * 192 * 192 + 384


def test_paper_size_cost_on_meta():
    with torch.device("meta"):
        model = OCFNetVoxelNet(**PAPER)
    n = _numel(model)
    assert n == expected_params(**PAPER)
    assert abs(n - PAPER_PARAMS) <= 0.01 * PAPER_PARAMS
    assert _numel(model.occupancy) == _numel(model.flow) - 19  # flow head: 3 outputs + bias
    x = torch.empty(1, 3, 70, *PAPER_GRID, device="meta")
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        out = model(x)
    assert out["occupancy"].shape == (1, 6, 2, *PAPER_GRID)
    assert out["flow"].shape == (1, 6, 3, *PAPER_GRID)
    macs = counter.get_total_flops() / 2
    assert abs(macs - PAPER_MACS) <= 0.01 * PAPER_MACS


def test_bad_widths_rejected():
    with pytest.raises(ValueError, match="fpn_channels"):
        OCFNetVoxelNet(**{**TINY, "fpn_channels": 8})  # 8 channels cannot split over 6 frames
    with pytest.raises(ValueError, match="expected"):
        OCFNetVoxelNet(**TINY)(torch.zeros(1, 2, TINY["in_channels"], *GRID))


def test_ocfnet_heads_need_four_channels_per_output_slot():
    """12 FPN channels over 6 slots leave the head one hidden channel (a rank-1 classifier that
    stays all-free); the config refuses it and names the key and the least width that works."""
    with pytest.raises(ConfigError, match=r"ocfnet_fpn_channels 12 .* at least 4 channels per slot \(>= 24\)"):
        load_config("cpu-smoke", {"model.architecture": "ocfnet", "model.ocfnet_fpn_channels": 12})
    ocfnet = {"model.architecture": "ocfnet", "model.input": "occupancy", "loss.depth_weight": 0.0}
    assert load_config("cpu-smoke", ocfnet).model.ocfnet_fpn_channels == 24


def test_recompute_stages_of_the_voxel_part_are_refused_naming_the_key():
    """OCFNet has no observer / forecaster / refiner / heads stages: asking to recompute them
    (a list or ``true``) is a config error naming the key; the image side's stages apply."""
    from occprophet.config import ConfigError, load_config
    from occprophet.train.model_setup import build_training_model

    ocfnet = {"model.architecture": "ocfnet", "model.backbone": "r50"}
    for stages in (["image_encoder", "observer"], True):
        with pytest.raises(ConfigError, match=r"train\.recompute.*observer"):
            load_config("cpu-smoke", {**ocfnet, "train.recompute": stages})
    cfg = load_config("cpu-smoke", {**ocfnet, "train.recompute": ["image_encoder", "lift"]})
    with torch.device("meta"):
        model, _ = build_training_model(cfg)
    assert model.image_encoder.trunk.recompute and model.lift.recompute
    with pytest.raises(ValueError, match="no stage heads"):
        model.set_recompute(frozenset({"heads"}))
