"""``occprophet doctor``: is this node (or cluster) ready for a long training job?

Run before the first real job on a fresh node, locally or as ``ray job submit -- occprophet
doctor``.  It checks, in order, and prints one pass/fail table (exit code 1 on a failure):

1. the environment: torch / CUDA / cuDNN / NCCL, the GPUs and their memory, bf16, ``/dev/shm``,
   MLflow's GPU system metrics (``pynvml``);
2. the Ray cluster (reachable, its resources) and the MLflow store (reachable, writable);
3. the real training path on the cluster's device with the backend training uses: a short
   ``cpu-smoke`` run through Ray Train (one worker; two when the cluster has two GPUs), with
   validations and checkpoints, recorded in MLflow; a second run resumed from its first
   checkpoint, which must end where the first one did; an ``evaluate`` of the resumed run's
   checkpoint; and every random generator a checkpoint must carry, restored;
4. the paper model in the precision its preset trains with: forward and train-step latency,
   peak memory, FPS against the paper's 4.5 FPS / 24 GB (RTX 4090) -- skipped by ``--quick``;
5. the data path: sequences/s of one data worker against the training rate, and the number of
   loader workers the device needs not to wait.

A step whose prerequisite failed is skipped, with the reason.  The runs go to a throwaway
storage directory and, without ``--mlflow-uri``, a throwaway MLflow store (kept, and named, when
a step failed).
"""

from __future__ import annotations

import math
import os
import shutil
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

#: the paper's efficiency figures (Table 1 / Sec. 4.3, RTX 4090): what the paper-model row compares with
PAPER_FPS, PAPER_MEMORY_GB = 4.5, 24.0
#: the MLflow experiment the doctor's runs are recorded in
DOCTOR_EXPERIMENT = "occprophet-doctor"
#: the training run: 4 steps, a validation and a checkpoint every 2; the resume starts at step 2.
#: Every stage recomputed in the backward pass: on two GPUs that is SyncBN under recompute
STEPS, VAL_EVERY = 4, 2
TRAIN_OVERRIDES = [f"train.max_steps={STEPS}", f"train.val_every={VAL_EVERY}", "train.val_limit=2",
                   f"train.log_every={VAL_EVERY}", "train.figures=false", "train.keep_checkpoints=2",
                   "train.warmup_iters=1", "train.recompute=true"]
#: how close the resumed run's final validation loss must come to the uninterrupted run's
#: (relative): exact on CPU kernels; a GPU's atomic sums (index_add_) differ in the last bits
RESUME_TOLERANCE = 1e-3

PASS, FAIL, WARN, SKIP, INFO = "pass", "FAIL", "warn", "skip", "info"


@dataclass
class Row:
    check: str
    status: str
    detail: str
    seconds: float = 0.0


class StepFailed(Exception):
    """A check that ran and found a problem (its message is the table's one-line reason)."""


@dataclass
class DoctorOptions:
    quick: bool = False
    address: str | None = None
    mlflow_uri: str | None = None
    storage: str | None = None
    overrides: list[str] = field(default_factory=list)  # for the training run (cpu-smoke)
    paper_preset: str = "paper-nuscenes"
    progress: Callable[[str], None] | None = None


class Doctor:
    def __init__(self, options: DoctorOptions) -> None:
        self.o = options
        self.rows: list[Row] = []
        self.facts: dict[str, Any] = {}        # what later checks read off earlier ones
        self.workdir = Path(tempfile.mkdtemp(prefix="occprophet-doctor-"))

    # ----------------------------------------------------------------------------- plumbing

    def check(self, name: str, fn: Callable[[], str | tuple[str, str]],
              needs: tuple[str, ...] = ()) -> bool:
        """Run one check: its row is pass (or the status it returns), FAIL with the first line
        of what it raised, or skip when a check it ``needs`` did not pass."""
        missing = [n for n in needs if self.facts.get(f"ok:{n}") is not True]
        if missing:
            self.rows.append(Row(name, SKIP, f"needs {', '.join(missing)}"))
            return False
        if self.o.progress:
            self.o.progress(f"doctor: {name} ...")
        start = time.perf_counter()
        try:
            out = fn()
            status, detail = (PASS, out) if isinstance(out, str) else out
        except Exception as err:  # noqa: BLE001 - every failure becomes a row, the rest goes on
            from .tracking import first_line
            status = FAIL
            detail = str(err) if isinstance(err, StepFailed) else \
                f"{type(err).__name__}: {first_line(err)}"
        self.rows.append(Row(name, status, detail, round(time.perf_counter() - start, 1)))
        self.facts[f"ok:{name}"] = status in (PASS, WARN, INFO)
        return status != FAIL

    @property
    def failed(self) -> bool:
        return any(r.status == FAIL for r in self.rows)

    def run(self) -> list[Row]:
        from .train.ray_env import RAY_ENV_DEFAULTS

        for key, value in RAY_ENV_DEFAULTS.items():
            os.environ.setdefault(key, value)
        try:
            self._environment()
            self.check("ray cluster", self._ray)
            self.check("mlflow store", self._mlflow)
            needs = ("ray cluster", "mlflow store")
            self.check("train (Ray Train)", self._train, needs)
            self.check("mlflow run", self._mlflow_run, ("train (Ray Train)",))
            self.check("resume from checkpoint", self._resume, ("train (Ray Train)",))
            self.check("evaluate checkpoint", self._evaluate, ("resume from checkpoint",))
            self.check("generators in checkpoints", _generators)
            if self.o.quick:
                self.rows.append(Row("paper model", SKIP, "--quick"))
            else:
                self.check("paper model", lambda: _paper_model(self.o, self.facts))
            self.check("data path", lambda: _data_path(self.o, self.facts))
        finally:
            self._shutdown()
        return self.rows

    def _shutdown(self) -> None:
        import ray

        if self.facts.get("started_ray") and ray.is_initialized():
            ray.shutdown()
        if self.failed:
            self.rows.append(Row("kept for inspection", INFO, str(self.workdir)))
        else:
            shutil.rmtree(self.workdir, ignore_errors=True)

    # ----------------------------------------------------------------------------- checks

    def _environment(self) -> None:
        import torch

        self.check("torch", lambda: (INFO, f"torch {torch.__version__}, CUDA build "
                                           f"{torch.version.cuda or 'none'}, cuDNN "
                                           f"{torch.backends.cudnn.version() or 'none'}, NCCL "
                                           f"{_nccl_version()}; python {sys.version.split()[0]}"))
        self.check("GPUs", _gpus)
        self.check("/dev/shm", _shm)

    def _ray(self) -> str:
        import ray

        from .train.ray_env import init_ray

        address = self.o.address or os.environ.get("RAY_ADDRESS")
        if address and address not in ("auto", "local"):
            _probe(address)
        self.facts["started_ray"] = not ray.is_initialized() and not address
        init_ray(address)
        resources = ray.cluster_resources()
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        self.facts["gpus"] = int(resources.get("GPU", 0))
        where = address or "embedded single-node Ray"
        return (f"{where}: {len(nodes)} node(s), {resources.get('CPU', 0):g} CPU, "
                f"{resources.get('GPU', 0):g} GPU, object store "
                f"{resources.get('object_store_memory', 0) / 2**30:.1f} GiB")

    def _mlflow(self) -> str:
        from .tracking import check_tracking, resolve_tracking_uri

        given = self.o.mlflow_uri or os.environ.get("MLFLOW_TRACKING_URI")
        uri = resolve_tracking_uri(given or f"sqlite:///{self.workdir / 'mlflow.db'}")
        check_tracking(uri)
        self.facts["mlflow_uri"] = uri
        return f"{uri} (experiment {DOCTOR_EXPERIMENT})" if given else f"throwaway store {uri}"

    def _run_spec(self, name: str, resume_from: str | None = None):
        from .train.run_spec import RunSpec

        gpus = self.facts.get("gpus", 0)
        return RunSpec(name=name, resume_from=resume_from, workers=2 if gpus >= 2 else 1,
                       gpus_per_worker=1 if gpus else 0,
                       storage=self.o.storage or str(self.workdir / "runs"),
                       tracking_uri=self.facts["mlflow_uri"], experiment=DOCTOR_EXPERIMENT,
                       address=self.o.address, max_failures=0, log_profile=False,
                       system_metrics=False)

    def _train(self) -> str:
        from .train.driver import check_run, process_group_backend, train_checked

        cfg = _train_config(self.o)
        spec = check_run(cfg, self._run_spec(f"doctor-{time.strftime('%Y%m%d-%H%M%S')}"))
        summary = train_checked(cfg, spec)
        self.facts["train"] = summary
        if summary.get("error"):
            raise StepFailed(f"the run failed: {summary['error']}")
        if summary.get("steps") != STEPS or not _finite(summary["metrics"].get("val/loss")):
            raise StepFailed(f"the run ended at step {summary.get('steps')} of {STEPS} with "
                             f"val/loss {summary['metrics'].get('val/loss')}")
        backend = process_group_backend(spec.gpus_per_worker > 0)
        return (f"{STEPS} steps on {spec.workers} worker(s) "
                f"({'GPU' if spec.gpus_per_worker else 'CPU'}, {backend}) in {summary['wall_s']} s, "
                f"{STEPS // VAL_EVERY} validations + checkpoints, val/loss "
                f"{summary['metrics']['val/loss']:.4f}")

    def _mlflow_run(self) -> str:
        from mlflow import MlflowClient

        summary = self.facts["train"]
        run = MlflowClient(self.facts["mlflow_uri"]).get_run(summary["mlflow_run_id"])
        metrics = run.data.metrics
        missing = [k for k in ("val/loss", "val/iou_f_pooled/gmo", "train/loss") if k not in metrics]
        if run.info.status != "FINISHED" or missing:
            raise StepFailed(f"run {run.info.run_id}: status {run.info.status}, "
                             f"missing metrics {', '.join(missing) or 'none'}")
        self.facts["samples_per_s"] = metrics.get("perf/samples_per_s")
        return (f"run {run.info.run_id}: FINISHED, {len(run.data.params)} params, "
                f"{len(metrics)} metrics")

    def _resume(self) -> str:
        from .storage import join
        from .train.driver import train_checked

        first = self.facts["train"]
        start = join(first["storage"], f"checkpoint_step={VAL_EVERY:07d}")
        cfg = _train_config(self.o)
        spec = self._run_spec(f"{first['name']}-resumed", resume_from=start)
        summary = train_checked(cfg, spec.model_copy(update={"tags": {"occprophet.doctor": "resume"}}))
        self.facts["resumed"] = summary
        if summary.get("error"):
            raise StepFailed(f"the resumed run failed: {summary['error']}")
        want, got = first["metrics"]["val/loss"], summary["metrics"].get("val/loss")
        if summary.get("steps") != STEPS or not _finite(got):
            raise StepFailed(f"resumed at step {VAL_EVERY}, ended at {summary.get('steps')} "
                             f"with val/loss {got}")
        gap = abs(got - want) / max(abs(want), 1e-12)
        if gap > RESUME_TOLERANCE:
            raise StepFailed(f"resumed at step {VAL_EVERY}: val/loss {got:.6f} at step {STEPS}, "
                             f"the uninterrupted run {want:.6f} (relative gap {gap:.1e} > "
                             f"{RESUME_TOLERANCE:g}): a resume does not continue the run")
        return (f"from checkpoint_step={VAL_EVERY:07d} to step {STEPS}: val/loss {got:.6f} "
                f"against {want:.6f} uninterrupted (relative gap {gap:.1e})")

    def _evaluate(self) -> str:
        from .evaluate import evaluate
        from .profiling import default_device
        from .train.steps import load_model

        checkpoint = self.facts["resumed"]["latest_checkpoint"]
        device = default_device()
        model, cfg, _ = load_model(checkpoint, device)
        result = evaluate(cfg, "val", model=model, limit=2, device=device)
        score = result["metrics"].get("iou_c/gmo")
        if result["metrics"].get("samples_counted") != 2:
            raise StepFailed(f"{checkpoint}: scored {result['metrics'].get('samples_counted')} "
                             "sequences of 2")
        return f"{Path(checkpoint).name} on {device}: 2 sequences, GMO IoU_c {score:.2f}"


# --------------------------------------------------------------------------------- helpers

def _train_config(o: DoctorOptions):
    """The training check's config: cpu-smoke, the doctor's schedule, the user's overrides."""
    from .config import load_config

    return load_config("cpu-smoke", TRAIN_OVERRIDES + list(o.overrides))


def _paper_model(o: DoctorOptions, facts: dict[str, Any]) -> tuple[str, str]:
    """The paper model's latency, FPS and (GPU) train step and peak memory."""
    import torch

    from .config import load_config
    from .profiling import default_device, measure

    cfg = load_config(o.paper_preset)
    device = default_device()
    on_gpu = device == "cuda"
    # a CPU node gets the forward only: the paper train step needs ~15 GB and minutes there
    report = measure(cfg, device, iters=3 if on_gpu else 1, warmup=1 if on_gpu else 0,
                     train_step=on_gpu)
    forward = report["forward"]
    fps = 1000.0 / forward["latency_ms"] * cfg.train.batch_size
    facts["paper_train_per_s"] = report.get("train_step", {}).get("per_second")
    where = torch.cuda.get_device_name() if on_gpu else "CPU"
    text = (f"{cfg.preset} ({report['precision']}) on {where}: forward "
            f"{forward['latency_ms']:.0f} ms = {fps:.2f} FPS (paper {PAPER_FPS} FPS on an RTX 4090)")
    if on_gpu:
        step = report["train_step"]
        text += (f"; train step {step['latency_ms']:.0f} ms, peak "
                 f"{step['peak_memory_mb'] / 1024:.1f} GB (paper {PAPER_MEMORY_GB:g} GB)")
        return PASS, text
    return INFO, text + "; train step: GPU only"


def _data_path(o: DoctorOptions, facts: dict[str, Any]) -> tuple[str, str]:
    """One data worker's sequences/s against the measured training rate."""
    from .config import load_config
    from .data.bench import bench

    paper = not o.quick
    cfg = load_config(o.paper_preset) if paper else _train_config(o)
    report = bench(cfg, n=2 if paper else 8)
    per_worker = report["sequences_per_s"]
    rate = facts.get("paper_train_per_s") if paper else facts.get("samples_per_s")
    text = f"{cfg.preset} data ({report['source']}): {per_worker:.2f} sequences/s per loader worker"
    if not rate:
        return INFO, text + "; no training rate measured to compare with"
    needed = max(1, math.ceil(rate / per_worker))
    text += f"; training takes {rate:.2f} samples/s per worker"
    if cfg.data.num_workers == 0:   # loaded in the training process, between steps
        return PASS, text + (f": loading in the training process (data.num_workers=0) costs "
                             f"~{100 * rate / per_worker:.0f} % of its time")
    text += f": data.num_workers >= {needed} (preset: {cfg.data.num_workers})"
    return (WARN if cfg.data.num_workers < needed else PASS), text


def _generators() -> str:
    """Every generator a checkpoint carries for this node's device, saved, drawn from,
    restored: the same draws again."""
    import numpy as np
    import torch

    from .profiling import default_device
    from .train.steps import rng_state, set_rng_state

    device = torch.device(default_device())
    state = rng_state(device)

    def draws():
        values = [torch.rand(4).tolist(), np.random.rand(2).tolist(), __import__("random").random()]
        if device.type == "cuda":
            values.append(torch.rand(4, device=device).tolist())
        return values

    before = draws()
    set_rng_state(state, device)
    if draws() != before:
        raise StepFailed(f"a restored checkpoint does not replay the generators of {device}")
    return f"{', '.join(sorted(state))}: restored and replayed on {device}"


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _nccl_version() -> str:
    import torch

    try:
        version = torch.cuda.nccl.version()
    except Exception:  # noqa: BLE001 - a CPU build has none
        return "none"
    return ".".join(map(str, version)) if isinstance(version, tuple) else str(version)


def _gpus() -> tuple[str, str]:
    import torch

    if not torch.cuda.is_available():
        return INFO, "none visible: training runs on CPU (gloo)"
    names = []
    for i in range(torch.cuda.device_count()):
        p = torch.cuda.get_device_properties(i)
        names.append(f"{p.name} {p.total_memory / 2**30:.0f} GiB (sm {p.major}{p.minor})")
    bf16 = torch.cuda.is_bf16_supported()
    try:
        import pynvml  # noqa: F401 - MLflow's GPU system metrics read it
        nvml = "MLflow GPU metrics on"
    except ImportError:
        nvml = "MLflow GPU metrics off: pip install 'occprophet[gpu]' (nvidia-ml-py)"
    status = PASS if bf16 and "off" not in nvml else WARN
    return status, f"{len(names)}: {'; '.join(names)}; bf16 {'yes' if bf16 else 'NO'}; {nvml}"


def _shm() -> tuple[str, str]:
    try:
        stat = os.statvfs("/dev/shm")
    except OSError:
        return WARN, "no /dev/shm: Ray's object store and DataLoader workers fall back to disk"
    size = stat.f_frsize * stat.f_blocks / 2**30
    if size < 1:
        return WARN, (f"{size:.2f} GiB: Ray's object store and DataLoader workers need more "
                      "(docker: --shm-size=8g)")
    return PASS, f"{size:.1f} GiB"


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds, naming the address, when nothing listens there (ray.init would retry)."""
    host_port = address.split("://", 1)[-1]
    host, _, port = host_port.rpartition(":")
    if not host or not port.isdigit():
        raise StepFailed(f"Ray address {address!r}: expected HOST:PORT (or ray://HOST:PORT)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as err:
        raise StepFailed(f"Ray cluster at {address} unreachable: {err.strerror or err}") from None


def format_rows(rows: list[Row]) -> str:
    width = max(len(r.check) for r in rows)
    lines = [f"{'check':{width}s}  result  {'s':>6s}  detail", "-" * (width + 80)]
    for r in rows:
        lines.append(f"{r.check:{width}s}  {r.status:6s}  {r.seconds:6.1f}  {r.detail}")
    failed = [r.check for r in rows if r.status == FAIL]
    total = sum(r.seconds for r in rows)
    lines.append(f"{'FAILED: ' + ', '.join(failed) if failed else 'all checks passed'} "
                 f"({total:.0f} s)")
    return "\n".join(lines)


def run_doctor(options: DoctorOptions) -> tuple[list[Row], bool]:
    """(the table's rows, whether every check passed)."""
    doctor = Doctor(options)
    rows = doctor.run()
    return rows, not doctor.failed


def rows_as_json(rows: list[Row]) -> list[dict[str, Any]]:
    return [asdict(r) for r in rows]
