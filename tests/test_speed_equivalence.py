"""The fast path (``occprophet.model.fast``, ``model.fast_path``) computes what the package's
plain modules compute.

The plain path is the paper's formulas as the modules state them (E4A, TAF, ConvNormAct,
NCDHW); the fast path skips work known to be zero, runs the E4A decoder on TAF's factors and
takes CPU-friendly layouts.  Checks: float64 agreement to ~1e-14 (outputs, input and parameter
gradients, train and eval mode), fp32 accuracy against that float64 run about the plain path's
own (``check_equivalent`` says how that is posed), per module, per representation x forecaster
and for whole models.
"""

from __future__ import annotations

import contextlib
import copy

import pytest
import torch
import torch.nn.functional as F

from occprophet.config import load_config
from occprophet.data.batch import random_batch
from occprophet.model import build_model
from occprophet.model.branch import ForecastBranch
from occprophet.model.e4a import E4A
from occprophet.model.fast import set_fast_path
from occprophet.model.fast.e4a import taf_forward
from occprophet.model.forecaster import FORECASTER_MODES
from occprophet.model.layers import ConvNormAct, batch_norm_to_group_norm
from occprophet.model.taf import TriplingAttentionFusion
from occprophet.model.variants import REPRESENTATIONS
from occprophet.train.model_setup import build_training_model

ATOL = 1e-5
CL = torch.channels_last_3d


# --------------------------------------------------------------------------- the two paths

@contextlib.contextmanager
def fast_path(module: torch.nn.Module, mode: str):
    """Every switchable module of ``module`` on ``mode`` for the block, then as before."""
    saved = {m: m.fast_path for m in module.modules() if hasattr(type(m), "fast_path")}
    set_fast_path(module, mode)
    try:
        yield module
    finally:
        for m, value in saved.items():
            m.fast_path = value


def on_plain(m, x, **kwargs):
    with fast_path(m, "off"):
        return m(x, **kwargs)


def on_fast(m, x, **kwargs):
    with fast_path(m, "on"):
        return m(x, **kwargs)


def _run(module, forward, inputs, grad_out):
    """Output, input grad and every parameter grad of one forward/backward of ``forward``
    (``inputs`` None: ``forward`` makes its own, and there is no input grad)."""
    module.zero_grad(set_to_none=True)
    x = None if inputs is None else inputs.detach().clone().requires_grad_()
    out = forward(module, x)
    out.backward(grad_out)
    return {"output": out.detach(), **({} if x is None else {"input grad": x.grad}),
            **{f"grad {n}": p.grad for n, p in module.named_parameters() if p.grad is not None}}


def _errors(a: dict, b: dict) -> dict[str, float]:
    """max |a - b| / max |b| per tensor (gradients are sums over volumes: scale-relative)."""
    assert a.keys() == b.keys()
    return {k: ((a[k].double() - b[k].double()).abs().max()
                / b[k].double().abs().max().clamp_min(1e-30)).item() for k in a}


def smooth_activations(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` with every ReLU replaced by SiLU (in place; the layouts under test do not
    depend on the activation)."""
    for name, child in module.named_children():
        if isinstance(child, torch.nn.ReLU):
            setattr(module, name, torch.nn.SiLU())
        else:
            smooth_activations(child)
    return module


#: how much less accurate than the reference formulas the new layouts may be in fp32, per tensor
FP32_ERROR_RATIO = 16


def check_equivalent(module, new_forward, ref_forward, inputs, grad_out) -> None:
    """Same function: in float64 the two forwards (and all gradients) agree to ~1e-14; in fp32
    the new one is about as accurate as the reference, both measured against a float64 run.

    Why the fp32 part is posed the way it is:
    - fp32-vs-fp32 alone would not do: a BatchNorm over B*T = 3 scene vectors or a GroupNorm of
      4 values amplifies rounding, and the reference itself is then off by % in some gradients.
    - The fp32 check runs on a copy whose ReLUs are SiLUs.  A ReLU network's gradient is a
      discontinuous function of its input: a pre-activation within rounding of 0 (measured on an
      AVX-512 CPU: |h| = 2.6e-7 in a TAF FFN) falls on either side depending on which fp32
      rounding the CPU produced, and one flipped unit moves a whole gradient by 1e-3 - 1e-2.
      Whether the new path or the reference hits such a kink is a coin toss per CPU, not a
      property of the layouts.  The real ReLU network is the float64 check's.
    - The bound: per tensor, the new error <= FP32_ERROR_RATIO x the reference's (floored at the
      reference's median over all tensors, so one tensor where the reference's rounding happened
      to cancel does not set the bar).  Two summation orders of the same well-conditioned sums
      scatter like random walks (new / reference up to 6x per tensor over 36 seeded E4A cases,
      native AVX-512 and emulated AVX2); 16 is 4 bits of fp32's 24, while what this check is for
      (a bf16 or otherwise lossy kernel, the channels-last BatchNorm statistics) is >= 2^8 off.
    """
    inputs64 = None if inputs is None else inputs.double()
    m64 = copy.deepcopy(module).double()
    truth = _run(m64, ref_forward, inputs64, grad_out.double())
    new64 = _run(m64, new_forward, inputs64, grad_out.double())
    for name, err in _errors(new64, truth).items():
        assert err < 1e-10, f"float64 {name}: relative diff {err:.3g}"

    smooth = smooth_activations(copy.deepcopy(module))
    truth = _run(smooth.double(), ref_forward, inputs64, grad_out.double())
    smooth.float()
    new32 = _errors(_run(smooth, new_forward, inputs, grad_out), truth)
    ref32 = _errors(_run(smooth, ref_forward, inputs, grad_out), truth)
    floor = torch.tensor(list(ref32.values())).median().item()
    for name in new32:
        bar = FP32_ERROR_RATIO * max(ref32[name], floor)
        assert new32[name] <= bar, (
            f"fp32 {name}: error {new32[name]:.3g} vs the reference's own {ref32[name]:.3g} "
            f"(bar {bar:.3g})")


# --------------------------------------------------------------------------- TAF

@pytest.mark.numerics
@pytest.mark.parametrize("shape", [(1, 3, 16, 8, 8, 2), (2, 3, 16, 6, 5, 3), (1, 9, 16, 4, 4, 1)])
@pytest.mark.parametrize("residual", [False, True])
def test_fast_taf_matches_plain(shape, residual):
    torch.manual_seed(0)
    taf = TriplingAttentionFusion(shape[2], 2, timesteps=shape[1], window_size=4,
                                  residual=residual).train()
    u, g = torch.randn(shape), torch.randn(shape)
    with torch.no_grad():   # same additions in the same order: bit-identical forward
        assert torch.equal(taf_forward(taf, u), taf(u))
    check_equivalent(taf, taf_forward, TriplingAttentionFusion.forward, u, g)


def test_taf_output_memory_format_contract():
    """The fast TAF: each frame is channels_last_3d and folding T into the batch is a view."""
    taf = TriplingAttentionFusion(16, 2, timesteps=3, window_size=4)
    for shape in [(1, 3, 16, 8, 8, 2), (2, 3, 16, 6, 5, 3), (1, 3, 16, 1, 1, 1)]:
        out = taf_forward(taf, torch.randn(shape))
        assert out.permute(0, 1, 3, 4, 5, 2).is_contiguous()                 # (B, T, X, Y, Z, E)
        frames = out.flatten(0, 1)
        assert frames.data_ptr() == out.data_ptr()                         # a view, no copy
        assert frames.is_contiguous(memory_format=CL)


# --------------------------------------------------------------------------- E4A

@pytest.fixture
def factored_norm_everywhere(monkeypatch):
    """The decoder's norms run on the factors at every level (by default only volumes as large
    as the paper's do, which no test shape here is)."""
    from occprophet.model.fast import factored

    monkeypatch.setattr(factored, "FACTORED_NORM_MIN_DEPTH", 0)
    monkeypatch.setattr(factored, "FACTORED_NORM_MIN_VOXELS", 0)


@pytest.mark.numerics
@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("norm", ["batch", "group"])
@pytest.mark.parametrize("cin,t,grid,layers", [(5, 3, (16, 16, 4), 3), (8, 2, (7, 9, 3), 2),
                                                (22, 3, (32, 32, 4), 3),
                                                # identity in-projection, Z padded 10 -> 16
                                                (8, 3, (16, 8, 10), 3),
                                                # identity in-projection, every axis padded
                                                (8, 2, (7, 9, 5), 2)])
@pytest.mark.parametrize("factored", [False, True])
def test_fast_e4a_matches_plain(mode, norm, cin, t, grid, layers, factored, request):
    if factored:
        request.getfixturevalue("factored_norm_everywhere")
    torch.manual_seed(0)
    e4a = E4A(cin, 8, timesteps=t, downsample_layers=layers, window_size=4, channels_per_head=4)
    if norm == "group":
        batch_norm_to_group_norm(e4a)
    e4a.train(mode == "train")
    x, g = torch.randn(1, t, cin, *grid), torch.randn(1, t, 8, *grid)
    assert e4a(x).shape == (1, t, 8, *grid)
    check_equivalent(e4a, on_fast, on_plain, x, g)


@pytest.mark.numerics
@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("norm", ["batch", "group"])
@pytest.mark.parametrize("cin,grid", [(5, (16, 16, 4)), (8, (16, 8, 10))])
def test_fast_e4a_last_frames_match_the_plain_cut(mode, norm, cin, grid, factored_norm_everywhere):
    """``E4A(x, last=k)``, which writes its top level for the last k frames only (two sequences:
    the pick is per sequence), equals the last k frames of the whole output."""
    torch.manual_seed(0)
    e4a = E4A(cin, 8, timesteps=4, downsample_layers=3, window_size=4, channels_per_head=4)
    if norm == "group":
        batch_norm_to_group_norm(e4a)
    e4a.train(mode == "train")
    x, g = torch.randn(2, 4, cin, *grid), torch.randn(2, 3, 8, *grid)
    check_equivalent(e4a, lambda m, v: on_fast(m, v, last=3),
                     lambda m, v: on_plain(m, v, last=3), x, g)


@pytest.mark.numerics
def test_fp32_check_rejects_a_lossy_kernel():
    """The fp32 bar is not vacuous: the same function with its input rounded to bf16 (what a
    lossy kernel does) passes the float64 agreement and fails the fp32 accuracy check."""
    torch.manual_seed(0)
    e4a = E4A(5, 8, timesteps=3, downsample_layers=3, window_size=4, channels_per_head=4)
    x, g = torch.randn(1, 3, 5, 16, 16, 4), torch.randn(1, 3, 8, 16, 16, 4)

    def lossy(m, feats):
        if feats.dtype == torch.float32:
            feats = feats.to(torch.bfloat16).float()
        return on_plain(m, feats)

    with pytest.raises(AssertionError, match="fp32 output"):
        check_equivalent(e4a, lossy, on_plain, x, g)


# --------------------------------------------------------------------------- whole models

def _model_and_motion(preset: str):
    cfg = load_config(preset)
    batch = random_batch(cfg, seed=3)
    torch.manual_seed(0)
    model = build_model(cfg.model, cfg.grid, cfg.cameras)
    captured = {}
    hook = model.voxel_net.register_forward_pre_hook(lambda m, args: captured.update(x=args[0]))
    with torch.no_grad():
        model.eval()(batch)
    hook.remove()
    return model, batch, captured["x"]


@pytest.mark.numerics
@pytest.mark.parametrize("preset", ["cpu-smoke", "cpu-demo"])
def test_fast_model_matches_plain(preset):
    model, batch, motion = _model_and_motion(preset)

    # whole model, fp32, eval (running statistics: well conditioned) -> same outputs to 1e-5
    with torch.no_grad():
        out = on_fast(model, batch)
        ref = on_plain(model, batch)
    assert out.keys() == ref.keys()
    for key in out:
        assert out[key].shape == ref[key].shape
        tol = ATOL * max(1.0, ref[key].abs().max().item())
        diff = (out[key] - ref[key]).abs().max().item()
        assert diff <= tol, f"{preset} {key}: max |diff| {diff:.3g} > {tol:.3g}"

    # voxel part in training mode on the model's own F_motion: float64, outputs and gradients
    voxel = copy.deepcopy(model.voxel_net).double().train()
    motion = motion.double()

    def run(reference: bool):
        voxel.zero_grad(set_to_none=True)
        x = motion.clone().requires_grad_()
        out = (on_plain if reference else on_fast)(voxel, x)
        loss = sum((v * torch.linspace(-1, 1, v.numel(), dtype=v.dtype).view_as(v)).sum()
                   for v in out.values())
        loss.backward()
        return {**{k: v.detach() for k, v in out.items()}, "input grad": x.grad,
                **{n: p.grad for n, p in voxel.named_parameters() if p.grad is not None}}

    for name, err in _errors(run(False), run(True)).items():
        assert err < 1e-10, f"{preset} voxel part (float64, train) {name}: relative diff {err:.3g}"


#: small, but every path runs: Cin != C (in-projection), X 6 and Z 3 padded for E4A (L=2)
VARIANT_GRID = (6, 4, 3)


@pytest.mark.numerics
@pytest.mark.parametrize("forecaster", FORECASTER_MODES)
@pytest.mark.parametrize("representation", sorted(REPRESENTATIONS))
def test_fast_branch_matches_plain_every_variant(representation, forecaster):
    """One ForecastBranch (BatchNorm, training mode) per representation x forecaster: outputs,
    input and parameter gradients of the fast layouts against the plain formulas."""
    torch.manual_seed(0)
    factory = REPRESENTATIONS[representation](
        4, downsample_layers=2, window_size=2, channels_per_head=4,
        **({} if representation == "e4a" else {"feature_shape": VARIANT_GRID}))
    branch = ForecastBranch(5, 4, 3, 2, forecaster=forecaster,
                            representation_factory=factory).train()
    x, g = torch.randn(1, 3, 5, *VARIANT_GRID), torch.randn(1, 2, 4, *VARIANT_GRID)
    check_equivalent(branch, on_fast, on_plain, x, g)


@pytest.mark.numerics
@pytest.mark.parametrize("forecaster", FORECASTER_MODES)
@pytest.mark.parametrize("representation", sorted(REPRESENTATIONS))
def test_fast_model_matches_plain_every_variant(representation, forecaster):
    """The whole cpu-smoke model (world-model input, so the voxel part and heads are all there
    is; the image side has no rewrite) per representation x forecaster, training mode: its
    outputs and every parameter gradient against the plain formulas."""
    cfg = load_config("cpu-smoke", [f"model.representation={representation}",
                                    f"model.forecaster={forecaster}", "model.input=occupancy",
                                    "loss.depth_weight=0", "model.voxel_channels=4",
                                    "model.channels_per_head=4", "model.downsample_layers=2",
                                    "grid.lower=[-4.8,-3.2,-2.0]", "grid.upper=[4.8,3.2,2.8]"])
    batch = random_batch(cfg, seed=3)
    torch.manual_seed(0)
    model = build_model(cfg.model, cfg.grid, cfg.cameras).train()
    # the label fractions are made in fp32; the float64 runs need them in the voxel part's dtype
    model.voxel_net.register_forward_pre_hook(
        lambda m, args: tuple(a.to(next(m.parameters()).dtype) for a in args))

    def outputs(m, _, mode="on"):
        dtype = next(m.parameters()).dtype
        with fast_path(m, mode):
            out = m({k: v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v
                     for k, v in batch.items()})
        return torch.cat([out[k].flatten() for k in sorted(out)])

    grad = torch.randn(outputs(model, None).numel())
    check_equivalent(model, outputs, lambda m, x: outputs(m, x, "off"), None, grad)


# --------------------------------------------------------------------------- issue 12 rewrites

@pytest.mark.numerics
def test_branch_matches_stored_64ce502_reference():
    """A small ForecastBranch against outputs/gradients saved from the implementation at 64ce502
    (tests/make_branch_reference.py): float64 training mode (BatchNorm batch statistics) to
    1e-10, fp32 eval outputs to 1e-5 relative."""
    from pathlib import Path

    import make_branch_reference as ref

    data = torch.load(Path(__file__).parent / "data" / "branch_reference_64ce502.pt")
    assert data["spec"] == ref.SPEC
    assert torch.equal(ref.fingerprint(ref.build_branch()), data["fingerprint"]), \
        "the branch no longer builds the same weights from the seed: regenerate the reference"
    for key, dtype, train, tol in [("train64", torch.float64, True, 1e-10),
                                   ("eval32", torch.float32, False, 1e-5)]:
        got = ref.run(ref.build_branch(), dtype, train)
        assert got.keys() == data[key].keys()
        for name, want in data[key].items():
            err = ((got[name].double() - want.double()).abs().max()
                   / want.double().abs().max()).item()
            assert err < tol, f"{key} {name}: relative diff {err:.3g}"


@pytest.mark.parametrize("plane_shape,z", [((5, 4, 3), 1), ((2, 4, 1), 3), ((3, 2, 2), 2)])
def test_factored_upsample_conv_is_the_dense_one(plane_shape, z):
    """conv(trilinear_x2(plane[x, y] + line[z])) from 2-D / 1-D convs, incl. axes of size 1."""
    from occprophet.model.fast.factored import upsample_conv_factored

    torch.manual_seed(0)
    e, x, y = plane_shape
    conv = torch.nn.Conv3d(e, 4, 3, padding=1, bias=False).double()
    plane = torch.randn(2, e, x, y, dtype=torch.float64, requires_grad=True)
    line = torch.randn(2, e, z, dtype=torch.float64, requires_grad=True)
    volume = plane[..., None] + line[:, :, None, None, :]
    dense = conv(F.interpolate(volume, scale_factor=2, mode="trilinear", align_corners=False))
    fast = upsample_conv_factored(conv, plane, line)
    assert fast.shape == dense.shape and fast.is_contiguous()
    torch.testing.assert_close(fast, dense, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(dense)
    want = torch.autograd.grad(dense, (plane, line, conv.weight), g)
    got = torch.autograd.grad(fast, (plane, line, conv.weight), g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("norm,momentum,train", [("batch", 0.1, True), ("batch", None, True),
                                                 ("batch", 0.1, False), ("group", None, True)])
@pytest.mark.parametrize("keep", [None, (6, 4, 5), (5, 3, 4)])
def test_factored_block_is_the_dense_one(norm, momentum, train, keep, factored_norm_everywhere):
    """crop(norm(conv(trilinear_x2(plane + line)))) -> act, with the norm's statistics worked
    out from the two factors: values, gradients and BatchNorm's running statistics (float64)."""
    from occprophet.model.fast.factored import upsample_block_factored

    torch.manual_seed(0)
    block = ConvNormAct(3, 4, kernel_size=3)
    if norm == "group":
        batch_norm_to_group_norm(block)
    else:
        block[1].momentum = momentum
    block.double()
    with torch.no_grad():   # non-trivial affine and running statistics
        block[1].weight.uniform_(0.5, 2)
        block[1].bias.uniform_(-1, 1)
        if norm == "batch":
            block[1].running_mean.uniform_(-1, 1)
            block[1].running_var.uniform_(0.5, 2)
    block.train(train)
    dense_block = copy.deepcopy(block)
    # a large shared offset that cancels in plane + line: the variance must not lose it
    offset = 1e3
    plane = (torch.randn(2, 3, 3, 2, dtype=torch.float64) + offset).requires_grad_()
    line = (torch.randn(2, 3, 4, dtype=torch.float64) - offset).requires_grad_()
    volume = plane[..., None] + line[:, :, None, None, :]
    up = F.interpolate(volume, scale_factor=2, mode="trilinear", align_corners=False)
    dense = torch.nn.Sequential.forward(dense_block, up)
    if keep is not None:
        dense = dense[..., :keep[0], :keep[1], :keep[2]]
    fast = upsample_block_factored(block, plane, line, keep)
    assert fast.shape == dense.shape and fast.is_contiguous()
    torch.testing.assert_close(fast, dense, rtol=1e-9, atol=1e-9)
    g = torch.randn_like(dense)
    params = [block[0].weight, block[1].weight, block[1].bias]
    dense_params = [dense_block[0].weight, dense_block[1].weight, dense_block[1].bias]
    want = torch.autograd.grad(dense, (plane, line, *dense_params), g)
    got = torch.autograd.grad(fast, (plane, line, *params), g)
    # the conv's weight gradient is a sum over each factor (~offset) that cancels between the
    # two: float64 rounding of ~offset-sized terms (2e-16 x offset each, ~1e3 terms) is its floor
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11 * offset)
    for a, b in zip(block.buffers(), dense_block.buffers()):
        torch.testing.assert_close(a, b, rtol=1e-11 * offset, atol=1e-11 * offset)


def test_copy_free_autograd_helpers_have_the_plain_gradients():
    """pad_high_end / pad_and_pick / crop_add / drop_leading / view_means: the values and the
    gradients of the plain ops (float64 gradcheck), whatever layout they are written in."""
    from occprophet.model.fast.e4a import view_means
    from occprophet.model.fast.layouts import crop_add, drop_leading, pad_and_pick, pad_high_end

    torch.manual_seed(0)
    x = torch.randn(2, 3, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    for layout in (torch.contiguous_format, CL):
        padded = pad_high_end(x, [1, 0, 2], layout)
        assert padded.is_contiguous(memory_format=layout)
        assert torch.equal(padded, F.pad(x, (0, 2, 0, 0, 0, 1)))
        assert torch.autograd.gradcheck(lambda v: pad_high_end(v, [1, 0, 2], layout), (x,))
        for batch in (1, 2):           # (B*T, ...) with T = 2 / 1; frames from 1 on
            padded, picked = pad_and_pick(x, [1, 0, 2], layout, batch, 1 if batch == 1 else 0)
            assert torch.equal(padded, F.pad(x, (0, 2, 0, 0, 0, 1)))
            assert torch.equal(picked, x[1:] if batch == 1 else x)
            assert torch.autograd.gradcheck(
                lambda v: pad_and_pick(v, [1, 0, 2], layout, batch, 1 if batch == 1 else 0), (x,))
    frames = torch.randn(6, 2, 3, 4, 5, dtype=torch.float64, requires_grad=True)  # B 2 x T 3
    assert torch.equal(pad_and_pick(frames, [0, 1, 0], CL, 2, 2)[1], frames[[2, 5]])
    assert torch.autograd.gradcheck(lambda v: pad_and_pick(v, [0, 1, 0], CL, 2, 2), (frames,))
    big = torch.randn(2, 3, 4, 6, 8, dtype=torch.float64, requires_grad=True)
    size = tuple(x.shape[-3:])
    assert torch.equal(crop_add(big, x, size), big[..., :3, :4, :5] + x)
    assert torch.autograd.gradcheck(lambda a, b: crop_add(a, b, size), (big, x))
    assert torch.autograd.gradcheck(lambda a, b: crop_add(a, b, size), (big, big.detach().clone()
                                                                         .requires_grad_()))
    assert torch.equal(drop_leading(big, 2, dim=1), big[:, 2:])
    assert torch.autograd.gradcheck(lambda v: drop_leading(v, 2, dim=1), (big,))
    assert torch.autograd.gradcheck(view_means, (x,))
    # the BEV gradient reaches it channels-last (Swin's permute); the volume's gradient must
    # still come out NCDHW (a channels-last-strided one broke a later backward at Z = 1)
    flat = torch.randn(3, 8, 2, 2, 1, requires_grad=True)
    scene, plane, line = view_means(flat)
    grad_plane = torch.randn(3, 2, 2, 8).permute(0, 3, 1, 2)
    (grad,) = torch.autograd.grad((plane,), (flat,), (grad_plane,))
    assert grad.stride() == flat.stride()


def test_fast_path_is_off_on_meta_so_counted_macs_stay_nominal():
    """profiling counts on meta: the plain path runs there whatever the switch says (same
    MACs), while on the CPU the fast one executes fewer."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    def macs(mode: str, device: str) -> int:
        with torch.device(device):
            e4a = E4A(6, 8, timesteps=3, window_size=4, channels_per_head=4)
            counter = FlopCounterMode(display=False)
            # attention on the MATH kernel, as profiling counts it (a fused one counts 0)
            with counter, torch.no_grad(), fast_path(e4a, mode), sdpa_kernel(SDPBackend.MATH):
                e4a(torch.zeros(1, 3, 6, 16, 16, 5))
        return counter.get_total_flops()

    assert macs("on", "meta") == macs("off", "meta") == macs("off", "cpu") > macs("on", "cpu") > 0


def test_activation_checkpointing_changes_nothing_but_memory():
    """Checkpointed stages: same outputs, gradients and BatchNorm running statistics (the
    backward's recompute must not update them a second time)."""
    import make_branch_reference as ref

    results = []
    for stages in (frozenset(), frozenset({"observer", "forecaster", "refiner"})):
        branch = ref.build_branch()
        branch.recompute_stages = stages
        branch.train()
        motion, grad = ref.inputs(dtype=torch.float32)
        motion.requires_grad_()
        out = branch(motion)
        out.backward(grad)
        results.append([out.detach(), motion.grad,
                        *[p.grad for p in branch.parameters()], *branch.buffers()])
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_activation_checkpointing_config_reaches_the_stages():
    cfg = load_config("cpu-smoke", ["train.recompute=[observer,refiner]"])
    with torch.device("meta"):
        model, _ = build_training_model(cfg)
    assert model.voxel_net.occupancy_branch.recompute_stages == {"observer", "refiner"}
    assert model.voxel_net.flow_branch.recompute_stages == {"observer", "refiner"}
    everything = load_config("cpu-smoke", ["train.recompute=true"])
    assert everything.train.recompute_stages == {"image_encoder", "lift", "observer", "forecaster",
                                                  "refiner", "heads"}
    assert load_config("cpu-smoke").train.recompute_stages == frozenset()


def test_whole_model_with_every_stage_recomputed_trains_the_same():
    """Every stage checkpointed (image trunk per block, depth net and splats, branches, heads):
    the same loss, gradients and BatchNorm statistics as the plain model, so the recompute
    option that fits paper size in 12 GB changes nothing but memory."""
    from occprophet.data.batch import random_batch

    results = []
    for stages in ("false", "true"):
        cfg = load_config("cpu-smoke", [f"train.recompute={stages}",
                                        "loss.depth_weight=1.0"])
        torch.manual_seed(0)
        model, criterion = build_training_model(cfg)
        batch = random_batch(cfg, 1, seed=3)
        losses = criterion(model.train()(batch), batch)
        losses["loss"].backward()
        results.append([losses["loss"].detach(), losses["loss_depth"].detach(),
                        *[p.grad for p in model.parameters() if p.requires_grad],
                        *model.buffers()])
    assert len(results[0]) == len(results[1])
    for plain, recomputed in zip(*results):
        torch.testing.assert_close(recomputed, plain, rtol=1e-6, atol=1e-7)
