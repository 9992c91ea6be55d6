"""How and where a training run executes: the one typed spec from the CLI to the workers.

The driver (:mod:`.driver`) fills it once (run name, absolute storage, resolved tracking URI,
its Ray tags) and ships it in the loop config; each worker validates it once
(:class:`occprophet.train.worker.WorkerLoop`) and reads typed fields, never restated defaults.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

#: the report key in which rank 0 hands the driver the id of the MLflow run it tracks
RUN_ID_KEY = "mlflow_run_id"
#: and why its tracking degraded, once it has (the driver's summary says so)
TRACKING_ERROR_KEY = "mlflow_tracking_error"


class RunSpec(BaseModel):
    """How and where a training run executes (the Config says *what* is trained)."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None  # default: <preset>-<digest of the config>
    workers: int = Field(1, ge=1)
    cpus_per_worker: float = Field(1, gt=0)
    gpus_per_worker: float = Field(0, ge=0)
    mock_gpu: bool = False  # request GPUs as the MOCK_GPU resource and train on CPU
    placement_strategy: Literal["PACK", "SPREAD", "STRICT_PACK", "STRICT_SPREAD"] = "PACK"
    storage: str = "outputs/ray"
    tracking_uri: str | None = None  # default: sqlite:///<cwd>/mlflow.db
    experiment: str = "occprophet"
    address: str | None = None  # Ray cluster; None: RAY_ADDRESS or an embedded local Ray
    max_failures: int = Field(3, ge=0)
    parent_run_id: str | None = None  # MLflow parent (sweeps)
    log_profile: bool = True
    system_metrics: bool = True  # MLflow system metrics (CPU, memory, GPU with pynvml)
    tags: dict[str, str] = Field(default_factory=dict)  # extra MLflow tags of the run
    verbose: bool = False  # Ray Train's INFO logs (one line per report) on the console too
