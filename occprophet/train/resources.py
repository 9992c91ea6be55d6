"""The Ray resources a training run's workers hold, and how we name them in tags and messages."""

from __future__ import annotations

#: the custom resource GPU requests become under ``mock_gpu`` (Ray's own Train benchmark does the
#: same): the scheduling path of a GPU cluster runs on CPU machines, the workers train on CPU
MOCK_GPU = "MOCK_GPU"


def worker_resources(spec) -> dict[str, float]:
    """Ray resources of one training worker of a ``RunSpec`` (GPUs as ``MOCK_GPU`` under
    ``spec.mock_gpu``)."""
    resources = {"CPU": spec.cpus_per_worker}
    if spec.gpus_per_worker:
        resources[MOCK_GPU if spec.mock_gpu else "GPU"] = spec.gpus_per_worker
    return resources


def format_resources(resources: dict[str, float]) -> str:
    """``{"CPU": 1.0, "MOCK_GPU": 1.0}`` -> ``"1 CPU, 1 MOCK_GPU"`` (tags and messages)."""
    return ", ".join(f"{v:g} {k}" for k, v in resources.items())
