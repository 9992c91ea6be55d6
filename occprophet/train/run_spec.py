"""How and where a training run executes: the one typed spec from the CLI to the workers.

The driver (:mod:`.driver`) fills it once (run name, absolute storage, resolved tracking URI,
its Ray tags) and ships it in the loop config; each worker validates it once
(:class:`occprophet.train.worker.WorkerLoop`) and reads typed fields, never restated defaults.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..tracking.runs import DEFAULT_EXPERIMENT

#: the report key in which rank 0 hands the driver the id of the MLflow run it tracks
RUN_ID_KEY = "mlflow_run_id"
#: and why its tracking degraded, once it has (the driver's summary says so)
TRACKING_ERROR_KEY = "mlflow_tracking_error"


def check_gpus_per_worker(workers: int, gpus_per_worker: float) -> None:
    """ValueError (one line, naming the field and why) for a GPU request no run can use.

    A worker is one DDP rank on one GPU: more than one GPU per worker leaves the others idle,
    and NCCL refuses two ranks of one process group on the same GPU, so a fraction works for a
    one-worker run only (several one-worker sweep trials sharing a GPU).
    """
    if gpus_per_worker > 1:
        raise ValueError(
            f"gpus_per_worker={gpus_per_worker:g}: a worker trains on one GPU (one DDP rank "
            f"each), the other {math.ceil(gpus_per_worker) - 1:d} would sit idle; ask for "
            f"workers={workers * math.ceil(gpus_per_worker)} with gpus_per_worker=1")
    if 0 < gpus_per_worker < 1 and workers > 1:
        raise ValueError(
            f"gpus_per_worker={gpus_per_worker:g} with workers={workers}: NCCL refuses two ranks "
            "of one run on the same GPU; use gpus_per_worker=1 (a fraction is for a one-worker "
            "run, e.g. sweep trials sharing a GPU)")


class RunSpec(BaseModel):
    """How and where a training run executes (the Config says *what* is trained)."""

    model_config = ConfigDict(extra="forbid")

    # the descriptions are the --help of the run flags (``occprophet.cli_run``)
    name: str | None = Field(None, description="run name; same storage + name resumes "
                             "(default: <preset>-<digest of the config>)")
    workers: int = Field(1, ge=1, description="Ray Train workers (DDP processes)")
    cpus_per_worker: float = Field(1, gt=0, description="CPUs Ray reserves per worker, also its "
                                   "torch threads")
    gpus_per_worker: float = Field(0, ge=0, description="GPUs per worker, 0: train on CPU")
    mock_gpu: bool = Field(False, description="request GPUs as the MOCK_GPU resource and train on "
                           "CPU (CI, scheduling tests)")
    placement_strategy: Literal["PACK", "SPREAD", "STRICT_PACK", "STRICT_SPREAD"] = Field(
        "PACK", description="how the workers spread over nodes (STRICT_SPREAD: one per node)")
    storage: str = Field("outputs/ray", description="checkpoint root: shared dir or "
                         "s3://bucket/prefix")
    tracking_uri: str | None = Field(None, description="MLflow tracking URI (default: "
                                     "$MLFLOW_TRACKING_URI, else sqlite:///<cwd>/mlflow.db)")
    experiment: str = Field(DEFAULT_EXPERIMENT, description="MLflow experiment")
    address: str | None = Field(None, description="Ray cluster address (default: RAY_ADDRESS or "
                                "an embedded local Ray)")
    max_failures: int = Field(3, ge=0, description="worker restarts from checkpoint")
    parent_run_id: str | None = None  # MLflow parent (sweeps)
    # a checkpoint (directory or URI) a new run starts from; its own latest checkpoint, once it
    # has one (a restart, a resume), wins
    resume_from: str | None = None
    log_profile: bool = True
    system_metrics: bool = True  # MLflow system metrics (CPU, memory, GPU with pynvml)
    tags: dict[str, str] = Field(default_factory=dict)  # extra MLflow tags of the run
    verbose: bool = Field(False, description="also show Ray Train's INFO logs (a line per "
                          "reported result)")

    @model_validator(mode="after")
    def _usable_gpus(self) -> RunSpec:
        check_gpus_per_worker(self.workers, self.gpus_per_worker)
        return self


#: the fields that say what one run asks Ray for (a sweep spec's ``resources`` gives them too)
WORKER_FIELDS = ("workers", "cpus_per_worker", "gpus_per_worker")
