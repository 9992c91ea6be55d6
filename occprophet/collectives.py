"""Every ``torch.distributed`` call of the package: the process group's shape and its collectives.

Why one module: a collective's tensor must live on a device the process group's backend serves.
NCCL serves CUDA tensors only, so a CPU tensor (a metric's counts, a loss sum) handed to a plain
``"nccl"`` group raises "No backend type associated with device type cpu" -- and gloo, which the
CPU tests run, takes any device, so no CPU test would ever see that bug.  Here each collective
moves its tensor to a device the group's backend serves (:func:`collective_device`) and writes the
result back into the caller's tensor, on the caller's device.  GPU runs start with the mixed
backend ``cpu:gloo,cuda:nccl`` (``occprophet.train.driver``), under which a CPU tensor stays on
the CPU; a plain ``nccl`` group (a user's own, an old cluster) works too, through the GPU.

``tests/test_structure.py`` checks that no other module of the package imports
``torch.distributed``.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist

#: the backend a training run with GPUs starts (every CPU tensor through gloo, CUDA through NCCL)
GPU_BACKEND = "cpu:gloo,cuda:nccl"
#: and without GPUs
CPU_BACKEND = "gloo"


def is_distributed() -> bool:
    """A process group is initialised (collectives below are otherwise no-ops)."""
    return dist.is_available() and dist.is_initialized()


def rank_and_world_size() -> tuple[int, int]:
    """(this process's rank, number of ranks); (0, 1) without a process group."""
    if is_distributed():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


#: plain backend names that serve one accelerator's tensors only
_ACCELERATOR_OF = {"xccl": "xpu", "hccl": "hpu"}


def backend_devices(backend: str) -> dict[str, str]:
    """``device type -> backend`` of a process group's backend string.

    ``"cpu:gloo,cuda:nccl"`` -> {cpu: gloo, cuda: nccl}; a plain name serves what it can:
    ``"nccl"`` -> {cuda: nccl}; ``"gloo"`` -> {cpu: gloo, cuda: gloo}; any other plain name (an
    accelerator's own, e.g. ``"xccl"``) serves that accelerator only.
    """
    served: dict[str, str] = {}
    for item in str(backend).lower().split(","):
        item = item.strip()
        if ":" in item:
            device, name = item.split(":", 1)
            served[device] = name
        elif item == "gloo":
            served.update(cpu="gloo", cuda="gloo")
        elif item == "nccl":
            served["cuda"] = "nccl"
        elif item:
            served[_ACCELERATOR_OF.get(item, item)] = item
    return served


def collective_device(backend: str, device: torch.device) -> torch.device:
    """Where a tensor on ``device`` must be for a collective of ``backend``: its own device when
    the backend serves it, else the current CUDA device (NCCL), else the CPU."""
    served = backend_devices(backend)
    if device.type in served:
        return device
    if "cuda" in served and torch.cuda.is_available():
        return torch.device("cuda", torch.cuda.current_device())
    if "cpu" in served:
        return torch.device("cpu")
    raise RuntimeError(f"process group backend {backend!r} serves no device this process has "
                       f"(tensor on {device}, CUDA available: {torch.cuda.is_available()})")


def _through_backend(tensor: torch.Tensor, operation) -> torch.Tensor:
    """Run ``operation(t)`` in place on ``tensor`` or, when the backend cannot take its device,
    on a copy on a device it can, copied back into ``tensor``."""
    device = collective_device(dist.get_backend(), tensor.device)
    if device == tensor.device:
        operation(tensor)
        return tensor
    moved = tensor.to(device)
    operation(moved)
    tensor.copy_(moved)
    return tensor


def all_reduce_sum_(tensor: torch.Tensor) -> torch.Tensor:
    """Sum ``tensor`` over all ranks, in place, on its own device; a no-op without a group."""
    if is_distributed():
        _through_backend(tensor, lambda t: dist.all_reduce(t, op=dist.ReduceOp.SUM))
    return tensor


def broadcast_(tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
    """Every rank's ``tensor`` becomes rank ``src``'s, in place; a no-op without a group."""
    if is_distributed():
        _through_backend(tensor, lambda t: dist.broadcast(t, src=src))
    return tensor


def all_gather_object(obj: Any) -> list[Any]:
    """Every rank's picklable ``obj``, in rank order (``[obj]`` without a group).

    torch pickles through the device the group's default backend uses for objects (the current
    CUDA device under NCCL), which needs no care here."""
    if not is_distributed():
        return [obj]
    gathered: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, obj)
    return gathered


__all__ = ["CPU_BACKEND", "GPU_BACKEND", "all_gather_object", "all_reduce_sum_", "backend_devices",
           "broadcast_", "collective_device", "is_distributed", "rank_and_world_size"]
