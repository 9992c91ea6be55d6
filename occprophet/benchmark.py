"""Speed and memory benchmark: forward (eval, no grad) and train step of a model part, two
variants interleaved in one run, every measurement in a fresh subprocess.

    occprophet profile --measure --part voxel-branch --preset paper-nuscenes --repeat 3 \\
        --compare-ref main~1
    occprophet profile --measure --part model --preset cpu-demo --repeat 5 \\
        --compare-set train.recompute=true

Parts: ``voxel-branch`` is one forecasting branch (Observer -> Forecaster -> Refiner, the
occupancy one) on a random F_motion (B, T, lift_channels + 6, X', Y', Z'), loss = a fixed linear
read-out of its output; ``model`` is the whole model on ``random_batch(cfg)`` with its own loss
and the trainer's grad clip.  A train step is zero_grad + forward + loss + backward (+ clip) +
fused AdamW step (the optimizer training builds), in training mode; a forward is one ``torch.no_grad`` eval-mode call.

Why a subprocess per measurement: on CPU the only honest peak-memory figure is the peak RSS of
a process that did nothing else (``ru_maxrss`` is a lifetime high-water mark, and the allocator
keeps pages), and a fresh process also keeps one variant's heap state from skewing the other.
Each subprocess builds the part, runs ``warmup`` untimed iterations, then one timed one, and
reports its time, its peak RSS (CPU) or ``max_memory_allocated`` (CUDA) and the RSS before the
first iteration (weights, inputs, interpreter).  Variants alternate (a, b, a, b, ...) for every
repetition, so both see the same machine load; min and median are printed per variant.

``--compare-ref GITREF`` runs the second variant on the code at GITREF: ``git worktree add
--detach`` into a temp dir (removed afterwards) and the subprocess's ``PYTHONPATH`` set to it.
``--compare-set k=v`` runs the same code with extra config overrides, ``--compare-env NAME=VALUE``
with extra environment variables (the torch allocator's, threads...).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PARTS = ("voxel-branch", "model")
#: each measurement reports the environment variables of these families (allocator, threads)
_REPORTED_ENV = ("THP_", "OMP_", "MKL_", "MALLOC_", "LD_PRELOAD")
PHASES = ("forward", "train")
ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------ one measurement

def _rss_mb() -> float:
    """Current resident set size (Linux /proc), MB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _build(part: str, preset: str, overrides: list[str], device: Any, seed: int):
    """(module, loss_fn, params) for one part; ``loss_fn()`` runs the module's forward."""
    import torch

    from occprophet.config import load_config
    from occprophet.data.batch import random_batch

    cfg = load_config(preset, overrides)
    torch.manual_seed(seed)
    try:
        from occprophet.train.model_setup import build_training_model
        model, criterion = build_training_model(cfg)
    except ImportError:  # --compare-ref with a checkout from before the criterion was split off
        from occprophet.model import build_model
        model = build_model(cfg)
        criterion = model.loss
    if part == "model":
        model.to(device)
        batch = random_batch(cfg, cfg.train.batch_size, device=device)
        return model, (lambda: criterion(model(batch), batch)["loss"]), cfg, batch

    branch = model.voxel_net.occupancy_branch
    # F_motion's channels: the lifted (or, model.input occupancy, the label-fraction) voxel
    # channels + 6 pose channels; read off the model so that older checkouts measure too
    occupancy_input = getattr(model, "occupancy_input", None)
    m = cfg.model
    voxel_channels = m.lift_channels if occupancy_input is None else occupancy_input.out_channels
    del model                                  # the image side is not part of this measurement
    branch.to(device)
    gen = torch.Generator().manual_seed(seed)
    motion = torch.randn(cfg.train.batch_size, m.past_frames, voxel_channels + 6,
                         *cfg.grid.feature_shape, generator=gen).to(device)

    def loss():
        out = branch(motion)                                   # (B, T', C, X, Y, Z)
        # a fixed, non-trivial read-out so every output element gets a gradient
        return (out * torch.linspace(-1, 1, out.numel(), device=device).view_as(out)).sum()

    return branch, loss, cfg, motion


def measure_once(part: str, phase: str, preset: str, overrides: list[str], device: str = "cpu",
                 warmup: int = 1, threads: int = 0, seed: int = 0,
                 profile_rows: int = 0) -> dict[str, Any]:
    """Time one ``phase`` iteration (after ``warmup``) of ``part``; meant for a fresh process."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    module, loss_fn, cfg, _ = _build(part, preset, overrides, dev, seed)
    if dev.type == "cuda":
        try:  # TF32 and cuDNN search as training sets them (a --compare-ref checkout may predate it)
            from occprophet.train.model_setup import apply_device_settings
            apply_device_settings(cfg.train)
        except ImportError:
            pass
    rss_built = _rss_mb()

    if phase == "forward":
        module.eval()

        def step() -> None:
            with torch.no_grad():
                loss_fn()
    else:
        module.train()
        params = [p for p in module.parameters() if p.requires_grad]
        # the optimizer training builds (fused AdamW, one kernel over every tensor): a per-tensor
        # loop here would time ~1000 small ops per step that no training run executes
        optimizer = torch.optim.AdamW(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                                      fused=True)

        # fp16 trains through a GradScaler (its unscale and inf check are part of the step)
        scaler = torch.amp.GradScaler(dev.type, enabled=cfg.train.precision == "fp16")

        def step() -> None:
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss_fn()).backward()
            if part == "model":
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
            scaler.step(optimizer)
            scaler.update()

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    for _ in range(warmup):
        step()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    sync()
    start = time.perf_counter()
    if profile_rows:
        from torch.profiler import ProfilerActivity, profile
        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        with profile(activities=activities) as prof:
            step()
            sync()
    else:
        step()
        sync()
    seconds = time.perf_counter() - start
    out = {"seconds": seconds, "rss_built_mb": rss_built, "threads": torch.get_num_threads(),
           "env": {k: v for k, v in os.environ.items() if k.startswith(_REPORTED_ENV)},
           "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"}
    if dev.type == "cuda":
        out["peak_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
    else:
        out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    if profile_rows:
        key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
        out["profile"] = prof.key_averages().table(sort_by=key, row_limit=profile_rows,
                                                   max_name_column_width=44)
    return out


def _worker(argv: list[str]) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--part", required=True, choices=PARTS)
    p.add_argument("--phase", required=True, choices=PHASES)
    p.add_argument("--preset", required=True)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--device", default="cpu")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", type=int, default=0)
    a = p.parse_args(argv)
    result = measure_once(a.part, a.phase, a.preset, a.set, a.device, a.warmup, a.threads,
                          a.seed, a.profile)
    print("BENCH-RESULT " + json.dumps(result))


# ------------------------------------------------------------------------------ the comparison

@dataclass
class Variant:
    """One side of the comparison: a code checkout (PYTHONPATH) and config overrides."""

    name: str
    pythonpath: Path
    overrides: list[str]
    env: dict[str, str] = field(default_factory=dict)  # environment variables set for it
    results: dict[str, list[dict]] = field(default_factory=lambda: {p: [] for p in PHASES})

    def run(self, part: str, phase: str, preset: str, device: str, warmup: int, threads: int,
            seed: int, profile_rows: int = 0, timeout: float | None = None) -> dict:
        # this file runs as the worker script, so a checkout without it can still be measured;
        # ``occprophet`` itself is imported from ``pythonpath``
        cmd = [sys.executable, str(Path(__file__).resolve()), "--part", part, "--phase", phase, "--preset", preset, "--device", device,
               "--warmup", str(warmup), "--threads", str(threads), "--seed", str(seed),
               "--profile", str(profile_rows)]
        for o in self.overrides:
            cmd += ["--set", o]
        env = {**os.environ, **self.env, "PYTHONPATH": os.pathsep.join(
            [str(self.pythonpath)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep)
                                      if p and Path(p).resolve() != ROOT])}
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout,
                              cwd=self.pythonpath)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH-RESULT ")]
        if proc.returncode or not lines:
            raise RuntimeError(f"{self.name} {part}/{phase} failed (rc {proc.returncode}):\n"
                               f"{proc.stderr[-3000:]}")
        result = json.loads(lines[-1].split(" ", 1)[1])
        self.results[phase].append(result)
        return result


def add_ref_worktree(ref: str) -> Path:
    """A detached ``git worktree`` of ``ref`` in a temp dir (remove with :func:`remove_worktree`)."""
    path = Path(tempfile.mkdtemp(prefix="occprophet_ref_")) / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", "--quiet", str(path), ref], cwd=ROOT,
                   check=True, capture_output=True, text=True)
    return path


def remove_worktree(path: Path) -> None:
    subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT,
                   capture_output=True, text=True)
    shutil.rmtree(path.parent, ignore_errors=True)


def _summary(values: list[float]) -> tuple[float, float]:
    return min(values), statistics.median(values)


def format_table(variants: list[Variant], phases: list[str]) -> str:
    lines = [f"  {'variant':34s} {'phase':8s} {'min s':>8s} {'median s':>9s} {'peak MB':>9s} "
             f"{'built MB':>9s}  runs"]
    for phase in phases:
        for v in variants:
            rs = v.results[phase]
            if not rs:
                continue
            tmin, tmed = _summary([r["seconds"] for r in rs])
            peak = statistics.median([r["peak_mb"] for r in rs])
            built = statistics.median([r["rss_built_mb"] for r in rs])
            runs = ", ".join(f"{r['seconds']:.2f}" for r in rs)
            lines.append(f"  {v.name:34s} {phase:8s} {tmin:8.2f} {tmed:9.2f} {peak:9.0f} "
                         f"{built:9.0f}  {runs}")
        if len(variants) == 2 and all(v.results[phase] for v in variants):
            (a_min, a_med), (b_min, b_med) = (_summary([r["seconds"] for r in v.results[phase]])
                                              for v in variants)
            a_pk, b_pk = (statistics.median([r["peak_mb"] for r in v.results[phase]])
                          for v in variants)
            lines.append(f"  {'speed-up (first / second)':34s} {phase:8s} {b_min / a_min:8.2f}x"
                         f" {b_med / a_med:8.2f}x  peak {a_pk / b_pk:.2f}x")
    return "\n".join(lines)


def run_benchmark(preset: str, part: str, overrides: list[str], device: str = "cpu",
                  repeat: int = 3, warmup: int = 1, threads: int = 0, seed: int = 0,
                  phases: list[str] | None = None, compare_ref: str | None = None,
                  compare_set: list[str] | None = None,
                  compare_env: dict[str, str] | None = None, profile_rows: int = 0,
                  log=print) -> list[Variant]:
    """Measure ``part`` of ``preset`` ``repeat`` times per phase and variant, interleaved."""
    phases = list(phases or PHASES)
    variants = [Variant("this tree" + (f" {' '.join(overrides)}" if overrides else ""),
                        ROOT, list(overrides))]
    ref_tree = None
    try:
        if compare_ref:
            ref_tree = add_ref_worktree(compare_ref)
            variants.append(Variant(f"{compare_ref} (git worktree)", ref_tree, list(overrides)))
        elif compare_set:
            variants.append(Variant(f"+ {' '.join(compare_set)}", ROOT,
                                    list(overrides) + list(compare_set)))
        elif compare_env:
            variants.append(Variant(" ".join(f"{k}={v}" for k, v in compare_env.items()), ROOT,
                                    list(overrides), env=dict(compare_env)))
        if profile_rows:
            for v in variants:
                for phase in phases:
                    r = v.run(part, phase, preset, device, warmup, threads, seed, profile_rows)
                    log(f"--- {v.name} {part}/{phase}: {r['seconds']:.2f} s, top ops\n"
                        f"{r['profile']}")
            return variants
        for rep in range(repeat):
            for phase in phases:
                for v in variants:
                    r = v.run(part, phase, preset, device, warmup, threads, seed)
                    log(f"  rep {rep + 1}/{repeat} {v.name} {phase}: {r['seconds']:.2f} s, "
                        f"peak {r['peak_mb']:.0f} MB")
    finally:
        if ref_tree is not None:
            remove_worktree(ref_tree)
    return variants


if __name__ == "__main__":
    sys.path.pop(0)         # the script's own folder (occprophet/) must not shadow anything
    _worker(sys.argv[1:])
