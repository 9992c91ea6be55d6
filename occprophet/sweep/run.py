"""Run a sweep on Ray Tune: one function trial per row × seed, each a distributed ``TorchTrainer``.

The driver opens the sweep's MLflow parent run, builds a ``Tuner`` over :func:`run_trial` and,
when the trials are done, writes the table (:mod:`occprophet.sweep.report`) to the parent run.
A trial composes its config (:class:`SweepPlan`), derives a deterministic run name from the
sweep name, the variant and the seed (or the Tune trial id of a searched sweep) and fits one
Train V2 ``TorchTrainer`` with :class:`ValidationReport`, which forwards the validation
results to Tune.  The Train run lives under ``<storage>/<sweep>/train_runs/<trial run name>``,
so a resumed sweep finds every interrupted trial's checkpoints and a re-run trial continues
where it stopped; the MLflow child run is re-opened by the same name.

Layout of ``<storage>/<sweep name>/``: Tune's experiment state (``Tuner.restore``), one
directory per Tune trial, ``train_runs/`` and ``table.md|csv|png``.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..storage import check_storage, join, list_names, read_text, resolve_storage
from ..tracking import PARENT_TAG, RunTracker, check_tracking, find_runs, resolve_tracking_uri
from ..train.preflight import check_data
from ..train.resources import MOCK_GPU, format_resources, worker_resources
from ..train.driver import RunSpec, build_trainer
from ..train.ray_env import init_ray, worker_env
from ..train.run_spec import TRACKING_ERROR_KEY, WORKER_FIELDS
from .report import build_table, publish_table
from .spec import Resources, SweepPlan, SweepSpecError
from .tags import LABEL_TAG, PARAM_TAG_PREFIX, ROLE_TAG, SEED_TAG, STOPPED_TAG, SWEEP_TAG, VARIANT_TAG

SPEC_ARTIFACT = "sweep.yaml"


class SweepSettings(BaseModel):
    """Where and how a sweep runs (the plan says what its trials train).

    ``run``: the ``RunSpec`` fields given for every trial's Train run (tracking, Ray address,
    mock GPUs, restarts, console, and resources over the spec's); the sweep fills in each
    trial's name and storage.  They may also be given flat,
    ``SweepSettings(tracking_uri=..., workers=1)``.
    """

    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, description="sweep name; same storage + name resumes "
                             "(default: <spec>-<preset>-<digest of the plan>)")
    storage: str = Field("outputs/sweeps", description="root of the sweep's trials: shared dir "
                         "or s3://bucket/prefix")
    max_concurrent: int | None = Field(None, ge=1)
    resume: bool = False
    run: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _flat_run_fields(cls, data: Any) -> Any:
        if isinstance(data, dict):
            flat = {k: data[k] for k in data if k in RunSpec.model_fields and k not in cls.model_fields}
            if flat:
                data = {k: v for k, v in data.items() if k not in flat} | {
                    "run": {**data.get("run", {}), **flat}}
        return data

    @field_validator("run")
    @classmethod
    def _valid_run_fields(cls, run: dict[str, Any]) -> dict[str, Any]:
        return RunSpec.model_validate(run).model_dump(include=set(run))

    def trial_run(self, resources: Resources, **fixed: Any) -> RunSpec:
        """The template of every trial's run: RunSpec's defaults < the spec's ``resources`` <
        the given ``run`` fields < ``fixed`` (what the sweep decides: storage, tracking URI)."""
        return RunSpec(**resources.model_dump(include=set(WORKER_FIELDS)) | self.run | fixed)


class _Runtime(BaseModel):
    """What every trial needs, shipped once with ``tune.with_parameters``."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    plan: SweepPlan
    sweep_name: str
    run: RunSpec  # the template of every trial's Train run
    parent_run_id: str | None
    worker_env: dict[str, Any]  # the training workers' runtime_env, decided on the driver


# ------------------------------------------------------------------------------- trials

def _validation_report_callback(metric: str):
    """Tune's report callback, forwarding only the results that carry ``metric``.

    The training loop reports every ``log_every`` steps and again at each validation; only the
    validations hold the metric, so one Tune iteration is one validation (what ASHA counts).
    """
    from ray.tune.integration.ray_train import TuneReportCallback

    class ValidationReport(TuneReportCallback):
        def after_report(self, run_context, metrics, checkpoint):
            if metrics and metric in metrics[0]:
                super().after_report(run_context, metrics, checkpoint)

    return ValidationReport()


def trial_identity(config: dict[str, Any], sweep_name: str) -> tuple[str, str, dict[str, str]]:
    """(run name, variant, tags) of a trial, from its Tune config."""
    if "variant" in config:
        variant, seed = config["variant"], int(config["seed"])
        name = f"{sweep_name}-{variant}-s{seed}"
    else:
        import ray.tune

        seed = int(config["seed"])
        variant = ray.tune.get_context().get_trial_id()  # stable across Tuner.restore
        name = f"{sweep_name}-{variant}"
    return name, variant, {SWEEP_TAG: sweep_name, VARIANT_TAG: variant, SEED_TAG: str(seed)}


def run_trial(config: dict[str, Any], runtime: _Runtime) -> None:
    """One Tune trial: compose the config, fit its ``TorchTrainer``, fail loudly on error."""
    from ..train.failures import fit  # torch: only where a trial trains

    plan = runtime.plan
    params = {k: v for k, v in config.get("params", {}).items()}
    cfg = plan.trial_config(config.get("variant"), int(config["seed"]), params)
    name, variant, tags = trial_identity(config, runtime.sweep_name)
    if config.get("variant"):
        tags[LABEL_TAG] = plan.spec.variant(variant).display
    tags.update({f"{PARAM_TAG_PREFIX}{k}": str(v) for k, v in params.items()})
    tags[STOPPED_TAG] = "false"  # a resumed trial is no longer the stopped one
    spec = runtime.run.model_copy(update={
        "name": name, "parent_run_id": runtime.parent_run_id,
        "tags": {**runtime.run.tags, **tags}})
    trainer = build_trainer(cfg, spec, callbacks=[_validation_report_callback(plan.spec.metric)],
                            runtime_env=runtime.worker_env)
    result = fit(trainer)
    if result.error is not None:  # Train V2 usually raises; be explicit when it does not
        raise result.error


# ------------------------------------------------------------------------------- driver

def _param_space(plan: SweepPlan) -> dict[str, Any]:
    from ray import tune

    if plan.spec.is_grid:
        return {"variant": tune.grid_search([v.name for v in plan.trial_variants]),
                "seed": tune.grid_search(plan.trial_seeds)}
    return {"params": {k: d.to_tune() for k, d in plan.spec.space.items()},
            "seed": tune.grid_search(plan.trial_seeds) if len(plan.trial_seeds) > 1
            else plan.trial_seeds[0]}


def _tune_config(plan: SweepPlan, max_concurrent: int, validations: int):
    from ray import tune

    spec = plan.spec
    search_alg = scheduler = None
    if spec.search.algorithm == "optuna":
        from ray.tune.search.optuna import OptunaSearch
        search_alg = OptunaSearch(metric=spec.metric, mode=spec.mode, seed=spec.search.seed)
    if spec.search.scheduler == "asha":
        from ray.tune.schedulers import ASHAScheduler
        # max_t one past the budget: ASHA never stops a trial that is finishing by itself
        scheduler = ASHAScheduler(time_attr="training_iteration", max_t=validations + 1,
                                  grace_period=min(spec.search.grace_period, max(validations, 1)),
                                  reduction_factor=spec.search.reduction_factor)
    return tune.TuneConfig(
        metric=spec.metric, mode=spec.mode, search_alg=search_alg, scheduler=scheduler,
        num_samples=plan.num_samples,
        max_concurrent_trials=max_concurrent,
        # a finished trial's Tune actor runs the next one: no new process and imports per trial
        reuse_actors=True,
        trial_name_creator=_trial_dir_name, trial_dirname_creator=_trial_dir_name)


def _trial_dir_name(trial) -> str:
    config = trial.config
    if "variant" in config:
        return f"{config['variant']}-s{config['seed']}"
    return f"trial-{trial.trial_id}"


def trial_resources(run: RunSpec, driver_cpus: float) -> dict[str, float]:
    """Ray resources one trial holds at once: its workers plus its Tune function."""
    need = {k: run.workers * v for k, v in worker_resources(run).items()}
    need["CPU"] += driver_cpus
    return need


def fitting_trials(need: dict[str, float], available: dict[str, float]) -> int:
    """How many trials of ``need`` the cluster's ``available`` resources hold at once (>= 0)."""
    return int(min(math.floor(available.get(k, 0.0) / v + 1e-9) for k, v in need.items() if v > 0))


def _variant_configs(plan: SweepPlan) -> list:
    """Every grid row's config at the first seed (a searched sweep: its base config)."""
    variants = [v.name for v in plan.trial_variants] if plan.spec.is_grid else [None]
    return [plan.trial_config(variant, plan.trial_seeds[0]) for variant in variants]


def _validations(cfg, workers: int) -> int:
    """Validation points of a trial's budget (ASHA's max_t)."""
    from ..train.steps import schedule_steps

    _, total, val_every = schedule_steps(cfg.train, cfg.data.train_sequences // workers)
    return math.ceil(total / val_every)


def _say(msg: str) -> None:
    print(f"[occprophet sweep] {msg}", file=sys.stderr, flush=True)


def run_sweep(plan: SweepPlan, settings: SweepSettings) -> dict[str, Any]:
    """Run (or with ``settings.resume`` continue) a sweep; returns a summary with the table."""
    import ray
    from ray import tune

    plan.check()  # every variant's config composes before anything starts
    spec = plan.spec
    name = settings.name or plan.default_name()
    uri = resolve_tracking_uri(settings.run.get("tracking_uri"))
    workers = settings.trial_run(spec.resources).workers
    for cfg in _variant_configs(plan):  # on the driver, before Ray starts
        check_data(cfg, workers)
    check_tracking(uri)
    check_storage(settings.storage)  # a bucket's credentials and endpoint too, before Ray starts
    storage = resolve_storage(settings.storage)
    experiment_dir = join(storage, name)
    restorable = tune.Tuner.can_restore(experiment_dir)
    if restorable and not settings.resume:
        raise SweepSpecError(
            f"sweep {name!r} already exists at {experiment_dir}: pass --resume to continue it "
            "(finished trials are kept), or --name / another --storage for a new sweep")
    if settings.resume and not restorable:
        raise SweepSpecError(f"--resume: no sweep {name!r} to resume at {experiment_dir} "
                             "(check --name, --storage and the spec/overrides, which fix the name)")

    res = spec.resources
    run = settings.trial_run(res, storage=join(experiment_dir, "train_runs"), tracking_uri=uri)
    experiment = run.experiment
    need = trial_resources(run, res.driver_cpus)
    combos = len(plan.trial_variants) * len(plan.trial_seeds) if spec.is_grid else plan.num_samples
    mock = math.ceil(need.get(MOCK_GPU, 0) * combos) if run.mock_gpu else 0
    init_ray(run.address, mock_gpus=mock)
    local = not (run.address or os.environ.get("RAY_ADDRESS"))
    fits = fitting_trials(need, ray.cluster_resources())
    if fits < 1:
        have = ray.cluster_resources()
        text = (f"one trial needs {format_resources(need)} (its workers plus the trial driver) but "
                f"the Ray cluster has {format_resources({k: have.get(k, 0) for k in need})}")
        hint = ("; lower --workers / --cpus-per-worker, pass --gpus-per-worker 0 to train on CPU, "
                "or --mock-gpu to schedule GPU requests as the MOCK_GPU resource")
        if local:
            raise SweepSpecError(text + hint)
        _say(f"warning: {text}; waiting for the cluster to scale up{hint}")
    max_concurrent = settings.max_concurrent or spec.max_concurrent or max(fits, 1)

    first = plan.trial_config(plan.trial_variants[0].name if spec.is_grid else None,
                              plan.trial_seeds[0])
    tracker = RunTracker(uri, experiment, system_metrics=False)
    # "input": a sweep of the world-model setting is never mistaken for a camera sweep
    tracker.start(name, None, tags={ROLE_TAG: "sweep", SWEEP_TAG: name,
                                   "occprophet.sweep_spec": plan.source,
                                   "occprophet.storage": experiment_dir,
                                   "input": first.model.input})
    tracker.log_config(spec)  # sweep.* params + the resolved spec as config.yaml
    tracker.client.log_text(tracker.run_id, Path(plan.source).read_text(), SPEC_ARTIFACT)
    tracker.client.log_dict(tracker.run_id, plan.model_dump(mode="json"), "plan.json")
    runtime = _Runtime(plan=plan, sweep_name=name, run=run, parent_run_id=tracker.run_id,
                       worker_env=worker_env())
    trainable = tune.with_resources(tune.with_parameters(run_trial, runtime=runtime),
                                    {"CPU": res.driver_cpus, "memory": res.driver_memory_mb * 2**20})
    _say(f"{'resuming' if settings.resume else 'starting'} {name}: {combos} trial(s), "
         f"{max_concurrent} at a time, each {run.workers} worker(s) x {format_resources(worker_resources(run))}; "
         f"MLflow parent run {tracker.run_id} at {uri}")
    start = time.perf_counter()
    status = "FAILED"
    try:
        if settings.resume:
            tuner = tune.Tuner.restore(experiment_dir, trainable=trainable,
                                       resume_unfinished=True, resume_errored=True)
        else:
            tuner = tune.Tuner(
                trainable, param_space=_param_space(plan),
                tune_config=_tune_config(plan, max_concurrent, _validations(first, run.workers)),
                run_config=tune.RunConfig(name=name, storage_path=storage, verbose=1,
                                          failure_config=tune.FailureConfig(max_failures=1)))
        results = tuner.fit()
        trials = _trial_states(experiment_dir)
        unfinished = [t for t, s in trials.items() if s not in ("TERMINATED", "ERROR")]
        status = "KILLED" if unfinished else ("FAILED" if results.num_errors else "FINISHED")
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        _close_stopped_children(uri, experiment, tracker.run_id)
        wall = time.perf_counter() - start
        table = build_table(uri, tracker.run_id)
        written = publish_table(table, experiment_dir, tracker.client, tracker.run_id)
        tracker.log_metrics({"sweep/wall_s": wall}, step=0)
        tracker.end(status)
    errors = [f"{_trial_dir(experiment_dir, r)}: {type(r.error).__name__}: "
              f"{str(r.error).splitlines()[0] if str(r.error) else ''}"
              for r in results if r.error is not None]
    untracked = [f"{_trial_dir(experiment_dir, r)}: {r.metrics[TRACKING_ERROR_KEY]}"
                 for r in results if (r.metrics or {}).get(TRACKING_ERROR_KEY)]
    if not tracker.healthy:
        untracked.insert(0, f"sweep parent run: {tracker.error}")
    if status == "KILLED":
        _say(f"interrupted with {len(unfinished)} unfinished trial(s); continue with the same "
             "command plus --resume")
    return {"name": name, "status": status, "storage": experiment_dir, "wall_s": round(wall, 1),
            "trials": len(results), "errors": errors, "untracked": untracked, "tracking_uri": uri,
            "parent_run_id": tracker.run_id, "table": table, "files": written}


def _trial_dir(experiment_dir: str, result) -> str:
    """A Tune trial's directory with the storage's scheme (Tune's ``result.path`` lost it)."""
    return join(experiment_dir, Path(result.path).name)


def _trial_states(experiment_dir: str) -> dict[str, str]:
    """Tune trial id -> status, read from the experiment state Tune saved (locally or in a
    bucket)."""
    import json

    states: dict[str, str] = {}
    saved = [n for n in list_names(experiment_dir)
             if n.startswith("experiment_state-") and n.endswith(".json")]
    for name in saved[-1:]:
        data = json.loads(read_text(join(experiment_dir, name)))
        for entry in data.get("trial_data", []):
            trial = json.loads(entry[0]) if isinstance(entry, list) else entry
            states[str(trial.get("trial_id"))] = str(trial.get("status"))
    return states


def _close_stopped_children(uri: str, experiment: str, parent_run_id: str) -> None:
    """Children still RUNNING when the sweep ends were stopped (ASHA, Ctrl-C): mark them KILLED.

    (Their rank 0 was killed with the trial, so nobody else ends those runs.)
    """
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    for run in find_runs(uri, experiment, f"tags.`{PARENT_TAG}` = '{parent_run_id}' "
                                         "and attributes.status = 'RUNNING'"):
        client.set_tag(run.info.run_id, STOPPED_TAG, "true")
        client.set_terminated(run.info.run_id, status="KILLED")


__all__ = ["SweepSettings", "run_sweep", "run_trial", "trial_resources", "fitting_trials"]
