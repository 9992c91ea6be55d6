"""Time one training step (forward + backward + AdamW step) of a preset, optionally against the
model code of another git commit, interleaved in one process.

    python jobs/bench_step.py --preset cpu-demo --reps 7 --threads 1
    python jobs/bench_step.py --preset cpu-demo --compare-ref HEAD~1
    python jobs/bench_step.py --preset paper-r18 --part branch --reps 2 --warmup 0 \
        --compare-ref HEAD~1 --ref-files 'occprophet/model/*.py' --progress
    python jobs/bench_step.py --preset cpu-demo --profile 30      # torch.profiler top ops

Two parts are timed: ``model`` (the whole model on ``random_batch(cfg)``, loss included, grad
clip like the trainer) and ``voxel`` (``model.voxel_net`` alone on a random F_motion of shape
(1, T, lift_channels + 6, X', Y', Z'), loss = a fixed linear read-out of every output);
``--part branch`` is the occupancy branch and its head alone on that input (half the memory
of ``voxel``: the paper-size voxel part needs ~11 GB, one branch ~6 GB).

``--compare-ref REF`` builds a second copy of the package, ``occprophet_ref``, in a temp dir:
the working tree's ``occprophet/`` with the files matching ``--ref-files`` (default: all of
``occprophet/``) replaced by their content at REF (``git show``).  Both models are built with
the same seed and the same batch, and their steps alternate (ref, cur, ref, cur, ...), so both
see the same machine load; min and median are printed per variant.  Only the ``--ref-files``
differ between the two, so other people's uncommitted edits elsewhere in the tree do not leak
into the comparison when you restrict it to the files you changed.
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

PACKAGE = "occprophet"


def build_ref_package(ref: str, patterns: list[str]) -> Path:
    """A temp dir with ``occprophet_ref``: the working tree's package, ``patterns`` files at ``ref``."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_ref_"))
    dst = tmp / f"{PACKAGE}_ref"
    shutil.copytree(ROOT / PACKAGE, dst, ignore=shutil.ignore_patterns("__pycache__"))
    listed = subprocess.run(["git", "ls-tree", "-r", "--name-only", ref, PACKAGE], cwd=ROOT,
                            check=True, capture_output=True, text=True).stdout.split()
    taken = [p for p in listed if any(fnmatch.fnmatch(p, pat) for pat in patterns)]
    if not taken:
        raise SystemExit(f"no file of {ref}:{PACKAGE} matches {patterns}")
    for path in taken:
        blob = subprocess.run(["git", "show", f"{ref}:{path}"], cwd=ROOT, check=True,
                              capture_output=True).stdout
        (dst / Path(path).relative_to(PACKAGE)).write_bytes(blob)
    # absolute self-imports must point at the copy, not at the live package
    for py in dst.rglob("*.py"):
        text = py.read_text()
        new = text.replace(f"from {PACKAGE}.", f"from {PACKAGE}_ref.").replace(
            f"import {PACKAGE}.", f"import {PACKAGE}_ref.")
        if new != text:
            py.write_text(new)
    print(f"ref package {dst} ({len(taken)} file(s) from {ref}: "
          f"{', '.join(sorted(taken)) if len(taken) <= 8 else str(len(taken)) + ' files'})")
    return tmp


class Variant:
    """One model copy with its optimizer and inputs; ``step()`` runs one training step."""

    def __init__(self, name: str, pkg: str, args: argparse.Namespace) -> None:
        self.name = name
        config = importlib.import_module(f"{pkg}.config")
        model_setup = importlib.import_module(f"{pkg}.train.model_setup")
        batch_mod = importlib.import_module(f"{pkg}.data.batch")
        self.cfg = config.load_config(args.preset, args.set)
        torch.manual_seed(args.seed)
        model, self.criterion = model_setup.build_training_model(self.cfg)
        model.train()
        self.grad_clip = self.cfg.train.grad_clip
        self.part = args.part
        if args.part == "model":
            self.module = model
            self.batch = batch_mod.random_batch(self.cfg, seed=args.seed)
            params = model.parameter_groups(self.cfg.train.lr, self.cfg.train.backbone_lr_mult,
                                            self.cfg.train.weight_decay)
        else:
            net = model.voxel_net
            # "branch": the occupancy branch and its head only (half the voxel part's memory)
            self.module = (net if args.part == "voxel" else
                           torch.nn.ModuleDict({"branch": net.occupancy_branch,
                                                "head": net.occupancy_head}))
            m = self.cfg.model
            gen = torch.Generator().manual_seed(args.seed)
            self.motion = torch.randn(1, m.past_frames, m.lift_channels + 6,
                                      *self.cfg.grid.feature_shape, generator=gen)
            params = [p for p in self.module.parameters() if p.requires_grad]
        self.model = model
        self.optimizer = torch.optim.AdamW(params, lr=self.cfg.train.lr,  # as the trainer's
                                           weight_decay=self.cfg.train.weight_decay, fused=True)
        self.times: list[float] = []

    def loss(self) -> torch.Tensor:
        if self.part == "model":
            return self.criterion(self.model(self.batch), self.batch)["loss"]
        if self.part == "branch":
            out = {"occupancy": self.module["head"](self.module["branch"](self.motion))}
        else:
            out = self.module(self.motion)
        # a fixed, non-trivial read-out so every output element gets a gradient
        return sum((v * torch.linspace(-1, 1, v.numel()).view_as(v)).sum() for v in out.values())

    def step(self) -> float:
        start = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.loss()
        loss.backward()
        if self.part == "model":
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        return time.perf_counter() - start


def profile(variant: Variant, rows: int) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    variant.step()  # warm-up
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        variant.step()
    print(f"--- {variant.name}: top {rows} ops by self CPU time")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows,
                                    max_name_column_width=48))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="cpu-demo")
    p.add_argument("--set", action="append", default=[], metavar="K=V",
                   help="config override (repeatable), e.g. --set model.voxel_norm=group")
    p.add_argument("--part", choices=("model", "voxel", "both", "branch"), default="both",
                   help="both = model, then voxel; branch = one voxel branch + its head")
    p.add_argument("--reps", type=int, default=5, help="timed steps per variant (after warm-up)")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--progress", action="store_true", help="print every step as it ends")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--compare-ref", metavar="GITREF",
                   help="also time the code at GITREF, interleaved")
    p.add_argument("--ref-files", nargs="+", default=[f"{PACKAGE}/*"], metavar="GLOB",
                   help="which files come from GITREF (default: the whole package)")
    p.add_argument("--profile", type=int, default=0, metavar="ROWS",
                   help="instead of timing, print torch.profiler's top ROWS ops of one step")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    tmp = None
    packages = [("cur", PACKAGE)]
    if args.compare_ref:
        tmp = build_ref_package(args.compare_ref, args.ref_files)
        sys.path.insert(0, str(tmp))
        packages.insert(0, (f"ref({args.compare_ref})", f"{PACKAGE}_ref"))
    try:
        parts = ("model", "voxel") if args.part == "both" else (args.part,)
        for part in parts:
            args.part = part
            variants = [Variant(name, pkg, args) for name, pkg in packages]
            print(f"== {args.preset} {' '.join(args.set)} part={part} threads={args.threads} "
                  f"reps={args.reps}")
            if args.profile:
                for v in variants:
                    profile(v, args.profile)
                continue
            for _ in range(args.warmup):
                for v in variants:
                    v.step()
            for rep in range(args.reps):
                for v in variants:
                    v.times.append(v.step())
                    if args.progress:
                        print(f"  rep {rep} {v.name}: {1e3 * v.times[-1]:.1f} ms", flush=True)
            for v in variants:
                ms = [1e3 * s for s in v.times]
                print(f"{v.name:>24}: min {min(ms):9.1f} ms  median {statistics.median(ms):9.1f} ms"
                      f"  ({', '.join(f'{x:.0f}' for x in ms)})")
            if len(variants) == 2:
                a, b = (statistics.median(v.times) for v in variants)
                amin, bmin = (min(v.times) for v in variants)
                print(f"{'cur/ref':>24}: min {bmin / amin:.3f}  median {b / a:.3f}")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
