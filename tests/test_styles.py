"""BEV and TPV representation styles (the paper's "representation styles" table).

Toy sizes on one CPU thread; paper-size costs are checked on the meta device.
"""

from __future__ import annotations

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from occprophet.model.branch import ForecastBranch
from occprophet.model.variants import REPRESENTATIONS
from occprophet.model.layers import count_parameters
from occprophet.model.styles import (
    BEVStyle, PlaneTemporalFusion, PlaneUNet, TPVStyle, level_widths, make_bev_factory,
    make_tpv_factory,
)

torch.set_num_threads(1)

C, CPH, WIN = 8, 8, 4
GRID = (16, 16, 4)
MAKERS = {"bev": make_bev_factory, "tpv": make_tpv_factory}
PAPER = dict(embed_dims=32, downsample_layers=3, in_proj_kernel_size=3, window_size=7,
             channels_per_head=32, height_kernel_size=3, feature_shape=(128, 128, 10))


def tiny(style: str, downsample_layers: int = 2, grid=GRID):
    return MAKERS[style](C, downsample_layers=downsample_layers, window_size=WIN,
                         channels_per_head=CPH, feature_shape=grid)


@pytest.mark.parametrize("style", ["bev", "tpv"])
@pytest.mark.parametrize("layers", [1, 2, 3, 4])
def test_output_shapes(style, layers):
    torch.manual_seed(0)
    net = tiny(style, layers)(6, 3).eval()
    with torch.no_grad():
        y = net(torch.randn(1, 3, 6, *GRID))
    assert y.shape == (1, 3, C, *GRID)
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("style", ["bev", "tpv"])
def test_non_divisible_grid(style):
    grid = (10, 13, 3)                       # padded to 2^L multiples inside, cropped back
    net = tiny(style, 2, grid)(C, 2).eval()
    with torch.no_grad():
        assert net(torch.randn(1, 2, C, *grid)).shape == (1, 2, C, *grid)


@pytest.mark.parametrize("style", ["bev", "tpv"])
@pytest.mark.parametrize("layers", [1, 3])
def test_every_parameter_gets_a_gradient(style, layers):
    torch.manual_seed(0)
    net = tiny(style, layers)(6, 3).train()
    x = torch.randn(2, 3, 6, *GRID, requires_grad=True)
    net(x).square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())
    assert x.grad is not None and x.grad.abs().sum() > 0


@pytest.mark.parametrize("style", ["bev", "tpv"])
def test_causal_over_time(style):
    torch.manual_seed(0)
    net = tiny(style, 2)(C, 4).eval()        # eval: BN uses running stats, no cross-frame stats
    x = torch.randn(1, 4, C, *GRID)
    x2 = x.clone()
    x2[:, -1] += 5 * torch.randn_like(x2[:, -1])
    with torch.no_grad():
        y, y2 = net(x), net(x2)
    torch.testing.assert_close(y[:, :-1], y2[:, :-1])
    assert not torch.allclose(y[:, -1], y2[:, -1])


@pytest.mark.parametrize("style", ["bev", "tpv"])
def test_earlier_frames_reach_later_outputs(style):
    """Temporal mixing exists (causal, not absent): changing frame 0 moves the last output."""
    torch.manual_seed(0)
    net = tiny(style, 1)(C, 3).eval()
    x = torch.randn(1, 3, C, *GRID)
    x2 = x.clone()
    x2[:, 0] += 5 * torch.randn_like(x2[:, 0])
    with torch.no_grad():
        assert not torch.allclose(net(x)[:, -1], net(x2)[:, -1])


@pytest.mark.parametrize("style", ["bev", "tpv"])
def test_refiner_is_residual_with_identity_in_proj(style):
    net = tiny(style)(C, 3)
    assert isinstance(net.in_proj, torch.nn.Identity)
    assert not isinstance(tiny(style)(6, 3).in_proj, torch.nn.Identity)


@pytest.mark.parametrize("style", ["bev", "tpv"])
def test_plugs_into_forecast_branch(style):
    torch.manual_seed(0)
    branch = ForecastBranch(6, C, in_frames=2, out_frames=3, forecaster="linear",
                            representation_factory=tiny(style))
    v = branch(torch.randn(1, 2, 6, *GRID))
    assert v.shape == (1, 3, C, *GRID)
    v.square().mean().backward()
    assert all(p.grad is not None for p in branch.parameters() if p.requires_grad)


def test_bev_rejects_wrong_height():
    net = tiny("bev")(C, 2)
    with pytest.raises(ValueError, match="feature_shape"):
        net(torch.randn(1, 2, C, 16, 16, 5))


def test_level_widths_round_to_heads_and_repeat_last_factor():
    assert level_widths(64, 4, (1, 2, 4, 8), 32) == [64, 128, 256, 512, 512]
    assert level_widths(128, 3, (1, 2, 2, 2.5), 32) == [128, 256, 256, 320]
    assert level_widths(16, 1, (1, 2.5), 32) == [32, 64]     # rounded up to whole heads


def test_plane_blocks_shapes():
    u = torch.randn(1, 3, 16, 5, 7)
    assert PlaneTemporalFusion(16, 2, 3, window_size=4)(u).shape == u.shape
    net = PlaneUNet(16, 6, [16, 32], 3, window_size=4, channels_per_head=8, fuse_top=True)
    assert net(u).shape == (1, 3, 6, 5, 7)


@pytest.mark.parametrize("style", ["bev", "tpv"])
@pytest.mark.parametrize("layers", [1, 4])
def test_runs_on_meta(style, layers):
    with torch.device("meta"):
        net = tiny(style, layers)(6, 3)
        y = net(torch.empty(2, 3, 6, *GRID))
    assert y.is_meta and y.shape == (2, 3, C, *GRID)


# --------------------------------------------------------------------------- paper size (meta)

def _voxel_part_cost(factory) -> tuple[int, float]:
    """2 branches x (Observer(70, T=3) + Refiner(32, T=9)): (params, MACs)."""
    params, flops = 0, 0
    for cin, t in ((70, 3), (32, 9)):
        with torch.device("meta"):
            net = factory(cin, t).eval()
            x = torch.empty(1, t, cin, 128, 128, 10)
        counter = FlopCounterMode(display=False)
        with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), counter:
            y = net(x)
        assert y.is_meta and y.shape == (1, t, 32, 128, 128, 10)
        params += 2 * count_parameters(net)
        flops += 2 * counter.get_total_flops()
    return params, flops / 2


#: measured module parameter counts at paper size: (Observer 70->32 T=3, Refiner 32 T=9)
PAPER_PARAMS = {"bev": (16_303_246, 16_254_222), "tpv": (35_986_174, 35_955_582)}


@pytest.mark.parametrize("style", ["bev", "tpv"])
def test_paper_size_parameter_count(style):
    factory = MAKERS[style](**PAPER)
    with torch.device("meta"):
        got = tuple(count_parameters(factory(cin, t)) for cin, t in ((70, 3), (32, 9)))
    for g, want in zip(got, PAPER_PARAMS[style]):
        assert abs(g - want) <= 0.01 * want, (got, PAPER_PARAMS[style])


#: paper table minus the shared image side: voxel-part envelope (params M, MACs G)
ENVELOPE = {"bev": (62.0, 450.0), "tpv": (141.0, 650.0), "e4a": (27.0, 815.0)}
#: our measured voxel-part MACs (G) at paper size
PAPER_MACS = {"bev": 417.2, "tpv": 664.5, "e4a": 812.5}


@pytest.mark.parametrize("style", ["bev", "tpv", "e4a"])
def test_paper_size_voxel_part_cost_matches_envelope(style):
    factory = REPRESENTATIONS[style](**PAPER)        # one factory signature for every style
    params, macs = _voxel_part_cost(factory)
    assert abs(macs / 1e9 - PAPER_MACS[style]) <= 0.01 * PAPER_MACS[style]
    env_params, env_macs = ENVELOPE[style]
    assert abs(params / 1e6 - env_params) <= 0.15 * env_params
    assert abs(macs / 1e9 - env_macs) <= 0.15 * env_macs


def test_styles_are_classes_with_documented_defaults():
    with torch.device("meta"):
        bev = BEVStyle(32, 32, 3)
        tpv = TPVStyle(32, 32, 3)
    assert bev.widths == [64, 128, 256, 512]
    assert tpv.widths == [128, 256, 256, 320]
