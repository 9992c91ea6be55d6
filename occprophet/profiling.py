"""Model complexity: parameters, FLOPs/MACs per component, and measured latency / memory.

Counting runs on the ``meta`` device: the paper-size model is built and run without allocating
a byte of activation memory, so the full configs profile in seconds on a laptop CPU.  The engine
is ``torch.utils.flop_counter.FlopCounterMode`` with attention forced onto the MATH SDPA kernel
(the fused CPU kernel has no FLOP formula and would count 0) and a registered formula for
torchvision's deformable convolution.  MACs = FLOPs / 2; the paper's "FLOPs" are mmcv MACs.

What is counted: every convolution (incl. transposed and deformable), linear layer, matmul,
einsum and attention, and the Forecaster's dynamic conv.  Not counted (as in mmcv): voxel
pooling, grid_sample warping, interpolation, norms and activations.  Unlike mmcv, attention is
counted in full, which makes our totals slightly larger than an mmcv count of the same model.
The counts are the architecture's nominal MACs: the fast path (``model.fast_path``,
:mod:`occprophet.model.fast`, which skips most of the decoder's 3-D conv work at run time) is
off on the meta device.  For
timings of the executed model use ``occprophet.benchmark`` (``profile --measure --part``).
"""

from __future__ import annotations

import resource
import time
from collections import defaultdict
from typing import Any

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from .config import Config
from .data.batch import random_batch
from .model import build_model
from .train.model_setup import apply_device_settings, build_training_model
from .train.optim import build_optimizer

#: component -> module-path fragments that belong to it (first match wins, in this order)
COMPONENTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("image_encoder", ("image_encoder",)),
    ("depth_net", ("lift",)),
    ("observer", (".observer",)),
    ("forecaster", (".forecaster",)),
    ("refiner", (".refiner",)),
    ("heads", ("_head", ".head")),
    ("bev_encoder", (".bev_encoder",)),
    ("bev_neck", (".bev_neck",)),
    ("voxel_encoder", (".encoder",)),
    ("predictor", (".predictor.",)),
    ("fpn3d", (".neck",)),
)


def _deform_conv2d_flops(input_shape, weight_shape, *args, out_shape=None, **kwargs) -> int:
    """torchvision's deformable conv counted as the dense conv it generalises (2 * MACs).

    The bilinear sampling of the offsets (a few % of the conv) is not counted, like interpolation.
    """
    batch, _, out_h, out_w = out_shape
    c_out, c_in_per_group, k_h, k_w = weight_shape
    return 2 * batch * out_h * out_w * c_out * c_in_per_group * k_h * k_w


def _flop_counter() -> FlopCounterMode:
    return FlopCounterMode(display=False, depth=None, custom_mapping={
        torch.ops.torchvision.deform_conv2d: _deform_conv2d_flops})


def component_of(path: str) -> str:
    for name, fragments in COMPONENTS:
        if any(f in path for f in fragments):
            return name
    return "other"


def count_flops(cfg: Config, device: str = "meta", batch_size: int = 1) -> tuple[int, dict[str, int]]:
    """Total forward FLOPs and FLOPs per component for one batch (inference forward)."""
    with torch.device(device):
        model = build_model(cfg.model, cfg.grid, cfg.cameras)
    model.eval()
    batch = random_batch(cfg, batch_size, device=device)
    counter = _flop_counter()
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), counter:
        model(batch)
    # counts are inclusive (a module's ops include its children's): credit each op to the
    # deepest module that recorded it by subtracting every child's inclusive count once
    inclusive = {path: sum(ops.values()) for path, ops in counter.get_flop_counts().items()
                 if path != "Global"}
    exclusive = dict(inclusive)
    for path, flops in inclusive.items():
        parent = path
        while "." in parent:  # nearest recorded ancestor (containers like ModuleList never run)
            parent = parent.rsplit(".", 1)[0]
            if parent in exclusive:
                exclusive[parent] -= flops
                break
    totals: dict[str, int] = defaultdict(int)
    for path, flops in exclusive.items():
        totals[component_of("." + path.split(".", 1)[1] if "." in path else "")] += flops
    total = counter.get_total_flops()
    return total, dict(totals)


def count_parameters(cfg: Config) -> tuple[int, int, dict[str, int]]:
    """(trainable, all, trainable per component); built on meta, so free at any size."""
    with torch.device("meta"):
        model = build_model(cfg.model, cfg.grid, cfg.cameras)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    everything = sum(p.numel() for p in model.parameters())
    per: dict[str, int] = defaultdict(int)
    for name, p in model.named_parameters():
        if p.requires_grad:
            per[component_of("." + name)] += p.numel()
    return trainable, everything, dict(per)


def profile(cfg: Config) -> dict[str, Any]:
    """Params (M, 1e6), MACs and FLOPs (G, 1e9) with a per-component breakdown."""
    trainable, everything, params_per = count_parameters(cfg)
    flops, flops_per = count_flops(cfg)
    names = [n for n, _ in COMPONENTS] + ["other"]
    breakdown = {
        n: {"params_m": round(params_per.get(n, 0) / 1e6, 3),
            "macs_g": round(flops_per.get(n, 0) / 2e9, 2)}
        for n in names if params_per.get(n) or flops_per.get(n)
    }
    m = cfg.model
    return {
        "preset": cfg.preset,
        "architecture": m.architecture,
        "backbone": m.backbone,
        "representation": m.representation,
        "components": {"observer": m.observer, "forecaster": m.forecaster, "refiner": m.refiner},
        "downsample_layers": m.downsample_layers,
        "input": {"source": m.input, "frames": m.past_frames,
                  **({"cameras": cfg.cameras.num_cameras, "image_size": list(cfg.cameras.image_size)}
                     if m.uses_cameras else {}),
                  "feature_grid": list(cfg.grid.feature_shape),
                  "label_grid": list(cfg.grid.label_shape)},
        "params_m": round(trainable / 1e6, 3),
        "params_all_m": round(everything / 1e6, 3),
        "macs_g": round(flops / 2e9, 2),
        "flops_g": round(flops / 1e9, 2),
        "breakdown": breakdown,
        "counting": "FlopCounterMode on meta; attention counted (MATH SDPA); MACs = FLOPs/2; "
                    "params = trainable, 1e6 units",
    }


def cached_profile(cfg: Config) -> dict[str, Any]:
    """``profile(cfg)``, memoised on disk: every training run logs it, and at small sizes it
    costs as much as a few training steps (a sweep's seeds, resumed and repeated runs share it).

    The key is everything the count depends on (model, grid, cameras, loss and precision, the
    torch version and the source of this package), so a code or config change is a new entry.
    Cache: ``$OCCPROPHET_CACHE_DIR`` or ``~/.cache/occprophet``; ``OCCPROPHET_CACHE_DIR=`` (empty)
    turns it off.  An unwritable cache only costs the recount.
    """
    import hashlib
    import json
    import os
    from pathlib import Path

    root = os.environ.get("OCCPROPHET_CACHE_DIR", str(Path.home() / ".cache" / "occprophet"))
    if not root:
        return profile(cfg)
    defining = cfg.model_dump(mode="json", include={"model", "grid", "cameras", "loss"})
    defining["precision"] = cfg.train.precision
    digest = hashlib.sha1(json.dumps(defining, sort_keys=True).encode())
    digest.update(torch.__version__.encode())
    package = Path(__file__).resolve().parent
    for source in sorted(package.rglob("*.py")):
        digest.update(source.read_bytes())
    path = Path(root) / "profiles" / f"{digest.hexdigest()}.json"
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError):
        report = profile(cfg)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(report))
            os.replace(tmp, path)  # concurrent trials never read a half-written entry
        except OSError:
            pass
    return {**report, "preset": cfg.preset}  # the preset name is a label, not part of the key


# ------------------------------------------------------------------------------ measurement

def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def default_device() -> str:
    """Where a measurement runs when none is named: the GPU when there is one."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def peak_memory_mb(device: torch.device) -> float:
    """CUDA: max allocated; CPU: the process's peak RSS (Linux reports KiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # process peak RSS (Linux: KiB)


def measure(cfg: Config, device: str | None = None, iters: int = 3, warmup: int = 1,
            train_step: bool = True, progress=None) -> dict[str, Any]:
    """Real latency and peak memory of forward (eval, no grad) and of a full train step.

    On CUDA the peak is ``max_memory_allocated`` per phase; on CPU it is the process's peak RSS
    (a lifetime high-water mark, so the train-step figure includes the forward one).
    """
    dev = torch.device(device or default_device())
    if dev.type == "cuda":
        apply_device_settings(cfg.train)  # TF32 and cuDNN search as training runs them
    torch.manual_seed(cfg.train.seed)
    model, criterion = build_training_model(cfg)
    model.to(dev)
    batch = random_batch(cfg, cfg.train.batch_size, device=dev)
    out: dict[str, Any] = {"device": str(dev) if dev.type != "cuda" else torch.cuda.get_device_name(dev),
                           "precision": cfg.train.precision, "batch_size": cfg.train.batch_size,
                           "threads": torch.get_num_threads()}

    def timed(fn, phase: str) -> None:
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        times = []
        for i in range(warmup + iters):
            _sync(dev)
            start = time.perf_counter()
            fn()
            _sync(dev)
            if i >= warmup:
                times.append(time.perf_counter() - start)
            if progress:
                progress(f"{phase} {i + 1}/{warmup + iters}: {time.perf_counter() - start:.3f} s")
        mean = sum(times) / len(times)
        out[phase] = {"latency_ms": round(1000 * mean, 2), "min_ms": round(1000 * min(times), 2),
                      "per_second": round(cfg.train.batch_size / mean, 3),
                      "peak_memory_mb": round(peak_memory_mb(dev), 1)}

    model.eval()

    def forward() -> None:
        with torch.no_grad():
            model(batch)

    timed(forward, "forward")
    if train_step:
        model.train()
        optimizer = build_optimizer(model, cfg.train)
        # fp16 trains through a GradScaler (its unscale and inf check are part of the step)
        scaler = torch.amp.GradScaler(dev.type, enabled=cfg.train.precision == "fp16")

        def step() -> None:
            optimizer.zero_grad(set_to_none=True)
            losses = criterion(model(batch), batch)
            scaler.scale(losses["loss"]).backward()
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            scaler.step(optimizer)
            scaler.update()

        timed(step, "train_step")
    return out
