"""The driver side of a training run: check data and tracking, start or join Ray, fit, summarise.

``run_training`` builds one ``ray.train.torch.TorchTrainer`` (Train V2) whose workers run
:func:`occprophet.train.worker.train_loop_per_worker`.  The run's identity is ``(storage, name)``:
re-running with the same pair resumes from the latest checkpoint, and a worker that dies is
restarted from it (``FailureConfig``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from ..config import Config
from ..metric_keys import BEST, BEST_SCORE, GMO_KEYS, SCORE_METRIC, VAL
from ..storage import check_storage, join, resolve_storage
from ..tracking import check_tracking, first_line, ray_tags, resolve_tracking_uri
from .resources import MOCK_GPU, worker_resources
from .run_spec import RUN_ID_KEY, TRACKING_ERROR_KEY, RunSpec

#: quiet, deterministic Ray defaults for our processes (users can override in the environment)
RAY_ENV_DEFAULTS = {"RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS": "0", "RAY_USAGE_STATS_ENABLED": "0",
                    "RAY_TRAIN_ENABLE_PRINT_PATCH": "0",  # progress lines once, not twice
                    # Ray Train gives a worker group 60 s to start (new processes importing torch
                    # and Ray Train), then kills it and starts over: on a busy 2-core node one
                    # attempt can take longer than that, and every retry would die the same way
                    "RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S": "600"}

#: Ray starts one idle worker per CPU for the first driver, and more ahead of queued work: each
#: a Python process importing Ray, then ~1 CPU-s a minute while it idles, that may never run
#: anything (a run's actors, controller and workers, start processes of their own); on a
#: laptop, one per core.  Measured on a 2-core node: a one-worker run 2.2-2.6 CPU-s cheaper
#: without them, and not slower.
NO_IDLE_WORKERS = {"RAY_prestart_worker_first_driver": "0", "RAY_enable_worker_prestart": "0"}

#: and for a single-node Ray this process starts: no node of it is ever drained, so Ray Train's
#: preemption watcher (one more actor per run, polling for node drains) has nothing to watch.
#: Ray starts its workers at nice 15, right beside a dedicated node's raylet but starved on a
#: shared machine: with two busy processes beside it, a sweep's second trial waited 10+ min for
#: its worker actors (each getting ~4 % of a core) to finish importing.  On our own single-node
#: Ray the workers run at the priority of the command that started them.  And no warm idle
#: workers (``NO_IDLE_WORKERS``).
EMBEDDED_RAY_ENV_DEFAULTS = {**RAY_ENV_DEFAULTS, "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0",
                             "RAY_worker_niceness": "0", **NO_IDLE_WORKERS}


def default_run_name(cfg: Config) -> str:
    digest = hashlib.sha1(json.dumps(cfg.model_dump(mode="json"), sort_keys=True).encode())
    return f"{cfg.preset}-{digest.hexdigest()[:8]}"


def init_ray(address: str | None, num_cpus: int | None = None, mock_gpus: int = 0) -> None:
    """Join ``address`` (or ``RAY_ADDRESS``), else start an embedded single-node Ray.

    ``mock_gpus``: an embedded Ray advertises that many ``MOCK_GPU`` resources (see ``MOCK_GPU``).
    """
    import ray

    for key, value in RAY_ENV_DEFAULTS.items():
        os.environ.setdefault(key, value)
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, log_to_driver=True)
    else:
        start_local_ray(num_cpus or os.cpu_count() or 1,
                        resources={MOCK_GPU: mock_gpus} if mock_gpus else None)


def start_local_ray(num_cpus: int, resources: dict[str, float] | None = None,
                    object_store_mb: int = 512, log_to_driver: bool = True) -> str:
    """A new embedded single-node Ray (never a stale ``ray start`` one); returns its GCS address.

    Ray Train's placement-group cleaner (which frees the workers of a trial Tune stopped) finds
    its cluster through the state API, whose address defaults to ``/tmp/ray/ray_current_cluster``
    (the last ``ray start``, possibly another or a dead cluster).  Fixing the dashboard port and
    exporting it as ``RAY_API_SERVER_ADDRESS`` before the start gives every Ray process of this
    cluster the right one.
    """
    import socket

    import ray

    for key, value in EMBEDDED_RAY_ENV_DEFAULTS.items():  # every process of the cluster inherits them
        os.environ.setdefault(key, value)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    os.environ["RAY_API_SERVER_ADDRESS"] = f"http://127.0.0.1:{port}"
    ray.init(address="local", num_cpus=num_cpus, resources=resources,
             object_store_memory=object_store_mb * 2**20, log_to_driver=log_to_driver,
             include_dashboard=True, dashboard_host="127.0.0.1", dashboard_port=port)
    address = ray.get_runtime_context().gcs_address
    _EMBEDDED_CLUSTERS.add(address)
    return address


#: GCS addresses of the Ray clusters this process started (their processes share its environment)
_EMBEDDED_CLUSTERS: set[str] = set()


def worker_env() -> dict[str, Any]:
    """The ``runtime_env`` of the training workers: the variables they must be given, if any.

    Workers of a cluster this process started inherited its environment, RAY_ENV_DEFAULTS
    included, so they need none: a ``runtime_env`` would make Ray spawn every worker through its
    runtime-env setup instead of taking a pre-started one (measured: 2-3x the actor start time).
    Call it on the driver (a sweep's trials run in Ray workers, which do not know the cluster
    was embedded; they get the driver's answer).
    """
    import ray

    if ray.is_initialized() and ray.get_runtime_context().gcs_address in _EMBEDDED_CLUSTERS:
        return {}
    # the driver's own value of each (a user's choice, or our default) is what they get
    return {"env_vars": {key: os.environ.get(key, value) for key, value in RAY_ENV_DEFAULTS.items()}}


def build_trainer(cfg: Config, spec: RunSpec, callbacks: list | None = None,
                  runtime_env: dict[str, Any] | None = None):
    """The ``TorchTrainer`` for a run; sweeps build one per trial with Tune's report callback.

    ``runtime_env``: the workers' (default: :func:`worker_env` computed here, on the driver).
    """
    from ray.train import CheckpointConfig, FailureConfig, LoggingConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    from .failures import StopOnPermanentError

    name = spec.name or default_run_name(cfg)
    storage = resolve_storage(spec.storage)
    # the tracking URI travels in the spec only: the workers use exactly the driver's store
    loop_config = {"cfg": cfg.model_dump(mode="json"),
                   "run": spec.model_copy(update={"name": name, "storage": storage}).model_dump()}
    use_gpu = spec.gpus_per_worker > 0 and not spec.mock_gpu
    return TorchTrainer(
        _train_loop_per_worker,
        train_loop_config=loop_config,
        torch_config=TorchConfig(backend=process_group_backend(use_gpu)),
        scaling_config=ScalingConfig(num_workers=spec.workers, use_gpu=use_gpu,
                                     resources_per_worker=worker_resources(spec),
                                     placement_strategy=spec.placement_strategy),
        run_config=RunConfig(
            name=name, storage_path=storage,
            failure_config=FailureConfig(max_failures=spec.max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=cfg.train.keep_checkpoints,
                                               checkpoint_score_attribute=SCORE_METRIC,
                                               checkpoint_score_order="max"),
            callbacks=[StopOnPermanentError(), *(callbacks or [])],
            logging_config=LoggingConfig(log_level="INFO" if spec.verbose else "WARNING"),
            worker_runtime_env=worker_env() if runtime_env is None else runtime_env),
    )


def process_group_backend(use_gpu: bool) -> str:
    """The ``torch.distributed`` backend of a run: gloo on CPUs; on GPUs NCCL for CUDA tensors
    *and* gloo for CPU ones (Ray's default there is plain ``nccl``, on which any collective of a
    CPU tensor raises; ``occprophet.collectives`` would route it through the GPU, this makes
    the CPU path exist at all)."""
    from ..collectives import CPU_BACKEND, GPU_BACKEND

    return GPU_BACKEND if use_gpu else CPU_BACKEND


def _train_loop_per_worker(config: dict[str, Any]) -> None:
    """What each worker runs: :func:`.worker.train_loop_per_worker`, imported there only.  The
    driver and every sweep trial just build the trainer; importing the worker module (the model,
    torchvision, torch._dynamo) cost each of them ~1.5-2.5 CPU-s of start-up."""
    from .worker import train_loop_per_worker

    train_loop_per_worker(config)


def check_run(cfg: Config, spec: RunSpec) -> RunSpec:
    """``spec`` with its tracking URI and run name resolved, once the data, the tracking store
    and the storage answer: fail now, not after an hour of training (nor in every worker)."""
    from .preflight import check_data, check_voxel_init

    spec = spec.model_copy(update={"tracking_uri": resolve_tracking_uri(spec.tracking_uri),
                                   "name": spec.name or default_run_name(cfg)})
    check_data(cfg)
    check_voxel_init(cfg)
    check_tracking(spec.tracking_uri)
    check_storage(spec.storage)  # a bucket's credentials and endpoint too, before Ray starts
    return spec


def run_training(cfg: Config, spec: RunSpec) -> dict[str, Any]:
    """Train ``cfg`` as ``spec`` says and return a summary (also printed by the CLI)."""
    return train_checked(cfg, check_run(cfg, spec))


def train_checked(cfg: Config, spec: RunSpec) -> dict[str, Any]:
    """:func:`run_training` for a ``spec`` that :func:`check_run` returned (not checked again)."""
    from .failures import fit  # Ray and the model: imported once the checks passed
    init_ray(spec.address, mock_gpus=math.ceil(spec.workers * spec.gpus_per_worker) if spec.mock_gpu else 0)
    # the driver's Ray tags: the workers cannot see the job submission id
    spec = spec.model_copy(update={"tags": {**ray_tags(), **spec.tags}})
    start = time.perf_counter()
    result = fit(build_trainer(cfg, spec))
    wall = time.perf_counter() - start
    metrics = dict(result.metrics or {})
    scored = [(c, m) for c, m in (getattr(result, "best_checkpoints", None) or [])
              if isinstance(m.get(SCORE_METRIC), (int, float)) and m[SCORE_METRIC] == m[SCORE_METRIC]]
    best = max(scored, key=lambda cm: cm[1][SCORE_METRIC]) if scored else None
    run_id = metrics.get(RUN_ID_KEY)  # rank 0 reports the run it tracks
    if run_id:
        try:  # the store is still there (tracking may have degraded during training)
            from mlflow import MlflowClient
            MlflowClient(spec.tracking_uri).get_run(run_id)
        except Exception as err:  # noqa: BLE001 - the trained checkpoints still get their summary
            print(f"warning: MLflow run {spec.name!r} not looked up in {spec.tracking_uri}: "
                  f"{type(err).__name__}: {first_line(err)}", file=sys.stderr, flush=True)
    # Ray's paths are inside its filesystem (a bucket's lose the scheme): name them from the
    # storage the user gave, so every printed path can be pasted into another command
    run_dir = join(resolve_storage(spec.storage), spec.name)
    return {
        "name": spec.name,
        "storage": run_dir if result.path else None,
        "steps": metrics.get("step"),
        "wall_s": round(wall, 1),
        "metrics": {k: v for k, v in metrics.items() if k.startswith((VAL, BEST))},
        "latest_checkpoint": _checkpoint_uri(run_dir, result.checkpoint),
        "best_checkpoint": _checkpoint_uri(run_dir, best[0] if best else None),
        "tracking_uri": spec.tracking_uri,
        "mlflow_run_id": run_id,
        "tracking_error": metrics.get(TRACKING_ERROR_KEY),
        "error": repr(result.error) if result.error else None,
    }


def _checkpoint_uri(run_dir: str, checkpoint) -> str | None:
    """A Ray checkpoint of the run as a path or URI under ``run_dir``."""
    return join(run_dir, Path(checkpoint.path).name) if checkpoint is not None else None


def format_summary(summary: dict[str, Any]) -> str:
    m = summary.get("metrics", {})

    def pct(key: str) -> str:
        v = m.get(key)
        return f"{v:6.2f}" if isinstance(v, (int, float)) and v == v else "     -"

    lines = [
        f"run {summary['name']}: {summary.get('steps')} steps in {summary['wall_s']} s"
        + (f"  ERROR {summary['error']}" if summary.get("error") else ""),
        f"  GMO  IoU_c {pct(VAL + GMO_KEYS['iou_c'])}  IoU_f {pct(VAL + GMO_KEYS['iou_f'])}  "
        f"~IoU_f {pct(SCORE_METRIC)}  (best ~IoU_f {pct(BEST_SCORE)})",
        f"  checkpoints  {summary.get('storage')}",
        f"  best         {summary.get('best_checkpoint')}",
        f"  MLflow       {summary['tracking_uri']}  run {summary.get('mlflow_run_id')}",
        f"  dashboard    occprophet mlflow-ui --mlflow-uri {summary['tracking_uri']}",
    ]
    if summary.get("tracking_error"):  # training went on; what the run lacks must not go unseen
        lines.append(f"  NOT TRACKED  MLflow logging failed in {summary['tracking_error']}; later "
                     "metrics, pictures and the best_checkpoint artifact are missing from the run "
                     "(the checkpoints above are complete)")
    return "\n".join(lines)
