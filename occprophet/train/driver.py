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
import sys
import time
from pathlib import Path
from typing import Any

from ..config import Config
from ..metric_keys import BEST, BEST_SCORE, GMO_KEYS, SCORE_METRIC, VAL
from ..storage import check_storage, join, resolve_storage
from ..tracking import check_tracking, first_line, ray_tags, resolve_tracking_uri
from .ray_env import init_ray, worker_env
from .resources import worker_resources
from .run_spec import RUN_ID_KEY, TRACKING_ERROR_KEY, RunSpec

def default_run_name(cfg: Config) -> str:
    digest = hashlib.sha1(json.dumps(cfg.model_dump(mode="json"), sort_keys=True).encode())
    return f"{cfg.preset}-{digest.hexdigest()[:8]}"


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
    check_data(cfg, spec.workers)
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
