"""Writes tests/data/branch_reference_64ce502.pt: a small ForecastBranch's outputs and gradients
computed by the implementation at commit 64ce502 (before the exact rewrites of issue 12).

    git worktree add --detach /tmp/ref64 64ce502
    PYTHONPATH=/tmp/ref64 python tests/make_branch_reference.py

The test (tests/test_speed_equivalence.py::test_branch_matches_stored_64ce502_reference) builds
the same branch with the same seed in the current code and compares.
"""

from __future__ import annotations

from pathlib import Path

import torch

import occprophet
from occprophet.model.branch import ForecastBranch
from occprophet.model.e4a import make_e4a_factory

#: small, but every rewrite is exercised: X 12 and Z 5 are padded (to 16 / 8, L=3), in_proj
#: runs (Cin != C), and three decoder levels with TAF
SPEC = dict(cin=6, channels=8, frames=3, out_frames=2, grid=(12, 8, 5), seed=0)
OUT = Path(__file__).parent / "data" / "branch_reference_64ce502.pt"


def build_branch(spec=SPEC) -> ForecastBranch:
    torch.manual_seed(spec["seed"])
    factory = make_e4a_factory(spec["channels"], downsample_layers=3, window_size=4,
                               channels_per_head=4)
    return ForecastBranch(spec["cin"], spec["channels"], spec["frames"], spec["out_frames"],
                          representation_factory=factory)


def inputs(spec=SPEC, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """(F_motion, grad of the output) from their own generator."""
    gen = torch.Generator().manual_seed(spec["seed"] + 1)
    motion = torch.randn(1, spec["frames"], spec["cin"], *spec["grid"], generator=gen)
    grad = torch.randn(1, spec["out_frames"], spec["channels"], *spec["grid"], generator=gen)
    return motion.to(dtype), grad.to(dtype)


def run(branch: ForecastBranch, dtype: torch.dtype, train: bool) -> dict[str, torch.Tensor]:
    """Output (+ input grad and a few parameter grads in training mode)."""
    branch = branch.to(dtype).train(train)
    motion, grad = inputs(dtype=dtype)
    motion.requires_grad_(train)
    out = branch(motion)
    result = {"output": out.detach().clone()}  # clone: a slice would save its whole storage
    if train:
        out.backward(grad)
        result["input_grad"] = motion.grad
        for name in GRAD_PARAMS:
            result[f"grad:{name}"] = branch.get_parameter(name).grad
    return result


#: parameter gradients stored: one per stage kind (in_proj, encoder, TAF, decoder conv, forecaster)
GRAD_PARAMS = ("observer.in_proj.0.weight", "observer.encoder.0.0.weight",
               "observer.fusions.1.bev_block.attn.attn.qkv.weight", "observer.decoder.2.1.0.weight",
               "refiner.decoder.2.1.0.weight", "forecaster.pred_kernel.weight")


def fingerprint(branch: ForecastBranch) -> torch.Tensor:
    """Sum of every parameter (float64): detects a build that no longer gives the same weights."""
    return torch.stack([p.detach().double().sum() for p in branch.parameters()])


if __name__ == "__main__":
    data = {"commit": "64ce502", "spec": SPEC, "fingerprint": fingerprint(build_branch()),
            "train64": run(build_branch(), torch.float64, True),
            "eval32": run(build_branch(), torch.float32, False)}
    OUT.parent.mkdir(exist_ok=True)
    torch.save(data, OUT)
    print(f"wrote {OUT} from {occprophet.__file__}")
