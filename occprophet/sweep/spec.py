"""Sweep specs: one YAML file per paper table (``tune_spaces/*.yaml``), validated here.

A spec names its base preset, the metric (maximised ~IoU_f GMO by default), the training budget
of that preset, the seeds every variant is repeated with, the resources of one trial, and either

* ``variants``: named rows of the table, each a set of config overrides (a grid: every variant ×
  every seed is one trial; Tune's ``grid_search``), or
* ``space``: dotted config keys with distributions (``{loguniform: [1e-4, 1e-3]}``, ``{choice:
  [...]}`` ...) sampled by ``search.algorithm`` (``optuna`` or ``random``), optionally stopped
  early by ASHA (``search.scheduler: asha``).

The config of one trial is composed in this order (later wins): preset (``--preset`` replaces
the spec's) → the spec's ``set`` → the spec's ``budget`` (only for the spec's own preset: a
replacement preset such as ``cpu-demo`` keeps its own schedule) → the variant's ``set`` or the
sampled values → ``train.seed`` → the command line's ``--set`` / ``--max-steps`` / ``--epochs``.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..config import Config, ConfigError, load_config, parse_override
from ..metric_keys import SCORE_METRIC
from ..train.run_spec import RunSpec, check_gpus_per_worker

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class SweepSpecError(ValueError):
    """A sweep spec file is invalid; the message names the file, the key and the value."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Budget(_Strict):
    """Training length of every trial (for the spec's own preset; at most one of the two)."""

    epochs: int | None = Field(None, ge=1)
    max_steps: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _one(self) -> Budget:
        if self.epochs is not None and self.max_steps is not None:
            raise ValueError("give epochs or max_steps, not both")
        return self

    def overrides(self) -> dict[str, Any]:
        if self.max_steps is not None:
            return {"train.max_steps": self.max_steps}
        if self.epochs is not None:
            return {"train.epochs": self.epochs, "train.max_steps": None}
        return {}


class Resources(_Strict):
    """What one trial asks Ray for: a ``TorchTrainer`` of ``workers`` plus its small driver.

    The worker fields are ``RunSpec``'s own (type, bounds, default): a trial's run starts from
    them (:meth:`occprophet.sweep.run.SweepSettings.trial_run`)."""

    workers: int = RunSpec.model_fields["workers"]
    cpus_per_worker: float = RunSpec.model_fields["cpus_per_worker"]
    gpus_per_worker: float = RunSpec.model_fields["gpus_per_worker"]
    # the trial's Tune function only waits on its trainer: no CPU by default, so N one-worker
    # trials fit N CPUs (Tune needs some request: it also reserves driver_memory_mb)
    driver_cpus: float = Field(0, ge=0)
    driver_memory_mb: int = Field(256, ge=1)

    @model_validator(mode="after")
    def _usable_gpus(self) -> Resources:
        check_gpus_per_worker(self.workers, self.gpus_per_worker)
        return self


class Variant(_Strict):
    """One row of a table: a name, a display label, config overrides, the paper's figures."""

    name: str
    label: str | None = None
    set: dict[str, Any] = Field(default_factory=dict)
    #: the paper's numbers for this row: params_m, macs_g, iou_c, iou_f, iou_f_pooled
    paper: dict[Literal["params_m", "macs_g", "iou_c", "iou_f", "iou_f_pooled"], float] = Field(
        default_factory=dict)

    @field_validator("name")
    @classmethod
    def _slug(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError(f"variant name {v!r} must be letters, digits, '-', '_' or '.' "
                             "(it becomes part of run names and paths)")
        return v

    @property
    def display(self) -> str:
        return self.label or self.name


_DISTRIBUTIONS = ("uniform", "loguniform", "quniform", "randint", "qrandint", "choice")


class Distribution(_Strict):
    """One searched key: ``{loguniform: [low, high]}``, ``{choice: [a, b]}``, ``{randint: [a, b]}``..."""

    kind: Literal["uniform", "loguniform", "quniform", "randint", "qrandint", "choice"]
    args: list[Any]

    @model_validator(mode="before")
    @classmethod
    def _from_yaml(cls, value: Any) -> Any:
        if isinstance(value, dict) and "kind" not in value:
            if len(value) != 1:
                raise ValueError(f"a distribution is one of {{{', '.join(_DISTRIBUTIONS)}}}: "
                                 f"[...], got {value!r}")
            (kind, args), = value.items()
            return {"kind": kind, "args": args if isinstance(args, list) else [args]}
        return value

    @model_validator(mode="after")
    def _arity(self) -> Distribution:
        want = {"uniform": 2, "loguniform": 2, "quniform": 3, "randint": 2, "qrandint": 3}
        if self.kind == "choice":
            if not self.args:
                raise ValueError("choice needs at least one value")
        elif len(self.args) != want[self.kind]:
            raise ValueError(f"{self.kind} takes {want[self.kind]} numbers, got {self.args!r}")
        elif not all(isinstance(a, (int, float)) for a in self.args) or self.args[0] >= self.args[1]:
            raise ValueError(f"{self.kind} needs numbers low < high, got {self.args!r}")
        return self

    def to_tune(self):
        from ray import tune
        return getattr(tune, self.kind)(*self.args) if self.kind != "choice" else tune.choice(self.args)

    def examples(self) -> list[Any]:
        """Values that must all give a valid config (both ends, every choice)."""
        if self.kind == "choice":
            return list(self.args)
        return [self.args[0], self.args[1] - (1 if "randint" in self.kind else 0)]


class Search(_Strict):
    algorithm: Literal["grid", "optuna", "random"] = "grid"
    num_samples: int = Field(1, ge=1)  # samples of the space (HPO); grids: 1
    seed: int = 0  # the search algorithm's seed
    scheduler: Literal["none", "asha"] = "none"
    grace_period: int = Field(1, ge=1)  # ASHA: validations before a trial may be stopped
    reduction_factor: int = Field(2, ge=2)


class SweepSpec(_Strict):
    name: str
    description: str = ""
    preset: str
    set: dict[str, Any] = Field(default_factory=dict)  # overrides of every trial
    metric: str = SCORE_METRIC
    mode: Literal["max", "min"] = "max"
    budget: Budget = Budget()
    seeds: list[int] = Field(default_factory=lambda: [2], min_length=1)  # train.seed repeats
    resources: Resources = Resources()
    max_concurrent: int | None = Field(None, ge=1)  # default: what the cluster fits
    variants: list[Variant] = Field(default_factory=list)
    reference: str | None = None  # the row the delta column compares with (default: first)
    space: dict[str, Distribution] = Field(default_factory=dict)
    search: Search = Search()

    @field_validator("name")
    @classmethod
    def _slug(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError(f"sweep name {v!r} must be letters, digits, '-', '_' or '.'")
        return v

    @model_validator(mode="after")
    def _shape(self) -> SweepSpec:
        grid = self.search.algorithm == "grid"
        if grid and not self.variants:
            raise ValueError("search.algorithm 'grid' needs a non-empty 'variants' list")
        if grid and self.space:
            raise ValueError("a grid sweep lists 'variants'; 'space' is for search.algorithm "
                             "optuna or random")
        if not grid and not self.space:
            raise ValueError(f"search.algorithm {self.search.algorithm!r} needs a 'space'")
        if not grid and self.variants:
            raise ValueError("'variants' are grid rows; a searched sweep has only a 'space'")
        names = [v.name for v in self.variants]
        if len(set(names)) != len(names):
            raise ValueError(f"variant names must be unique, got {names}")
        if self.reference is not None and self.reference not in names:
            raise ValueError(f"reference {self.reference!r} is not a variant ({', '.join(names)})")
        if not grid and len(self.seeds) > 1:
            raise ValueError("a searched sweep trains each sample with one seed; list one in "
                             "'seeds' (repeat the best sample in a grid sweep)")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, got {self.seeds}")
        return self

    @property
    def is_grid(self) -> bool:
        return self.search.algorithm == "grid"

    @property
    def reference_variant(self) -> str | None:
        return self.reference or (self.variants[0].name if self.variants else None)

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise KeyError(f"sweep {self.name!r} has no variant {name!r} "
                       f"({', '.join(v.name for v in self.variants)})")

    def to_flat_dict(self) -> dict[str, Any]:
        """MLflow params of the parent run (``sweep.*``)."""
        flat = {"sweep.name": self.name, "sweep.preset": self.preset, "sweep.metric": self.metric,
                "sweep.mode": self.mode, "sweep.seeds": self.seeds,
                "sweep.algorithm": self.search.algorithm, "sweep.scheduler": self.search.scheduler,
                "sweep.num_samples": self.search.num_samples,
                "sweep.variants": [v.name for v in self.variants],
                "sweep.space": {k: f"{d.kind}{d.args}" for k, d in self.space.items()},
                "sweep.set": self.set}
        flat.update({f"sweep.budget.{k}": v for k, v in self.budget.model_dump().items()})
        flat.update({f"sweep.resources.{k}": v for k, v in self.resources.model_dump().items()})
        return flat


class SweepPlan(BaseModel):
    """A spec plus what the command line changed: composes every trial's config and name."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    spec: SweepSpec
    source: str  # the spec file, for messages
    preset: str | None = None  # --preset
    overrides: list[str] = Field(default_factory=list)  # --set, --max-steps, --epochs
    only: list[str] = Field(default_factory=list)  # --only: a subset of the variants
    seeds: list[int] | None = None  # --seeds
    samples: int | None = Field(None, ge=1)  # --samples: replaces search.num_samples

    @property
    def num_samples(self) -> int:
        return 1 if self.spec.is_grid else (self.samples or self.spec.search.num_samples)

    @property
    def trial_seeds(self) -> list[int]:
        return self.seeds or self.spec.seeds

    @property
    def trial_variants(self) -> list[Variant]:
        return [v for v in self.spec.variants if not self.only or v.name in self.only]

    def trial_config(self, variant: str | None = None, seed: int | None = None,
                     params: dict[str, Any] | None = None) -> Config:
        spec = self.spec
        preset = self.preset or spec.preset
        sets = dict(spec.set)  # later updates win, as if applied one after another
        if preset == spec.preset:
            sets.update(spec.budget.overrides())
        if variant is not None:
            sets.update(spec.variant(variant).set)
        sets.update(params or {})
        if seed is not None:
            sets["train.seed"] = seed
        sets.update(parse_override(text) for text in self.overrides)
        return load_config(preset, sets)

    def digest(self) -> str:
        """Identifies what the trials train (not how many run at once)."""
        payload = {"spec": self.spec.model_dump(mode="json"), "preset": self.preset,
                   "overrides": self.overrides, "only": self.only, "seeds": self.trial_seeds,
                   "samples": self.num_samples}
        return hashlib.sha1(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:8]

    def default_name(self) -> str:
        return f"{self.spec.name}-{self.preset or self.spec.preset}-{self.digest()}"

    def check(self) -> None:
        """Compose every grid trial's config (and both ends of every searched value) now."""
        where = self.source
        unknown = [name for name in self.only if name not in [v.name for v in self.spec.variants]]
        if unknown:
            raise SweepSpecError(f"{where}: --only {', '.join(unknown)}: no such variant "
                                 f"({', '.join(v.name for v in self.spec.variants)})")
        try:
            self.trial_config(seed=self.trial_seeds[0])
        except ConfigError as err:
            raise SweepSpecError(f"{where}: the base config is invalid: {err}") from err
        for v in self.trial_variants:
            try:
                self.trial_config(v.name, self.trial_seeds[0])
            except ConfigError as err:
                raise SweepSpecError(f"{where}: variant {v.name!r}: {err}") from err
        for key, dist in self.spec.space.items():
            for value in dist.examples():
                try:
                    self.trial_config(seed=self.trial_seeds[0], params={key: value})
                except ConfigError as err:
                    raise SweepSpecError(f"{where}: space.{key} value {value!r}: {err}") from err


#: the sweep specs of the paper's tables (a source checkout's tune_spaces/, not package data)
TUNE_SPACES = Path(__file__).resolve().parents[2] / "tune_spaces"


def __getattr__(name: str) -> Any:
    """``COMPONENT_VARIANTS``: the component table's rows as config overrides, read from
    ``tune_spaces/components.yaml`` when first asked for (the spec is the one place they live)."""
    if name == "COMPONENT_VARIANTS":
        return {v.name: dict(v.set) for v in load_spec(TUNE_SPACES / "components.yaml").variants}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec; errors name the file, the key and the value."""
    path = Path(path)
    if not path.is_file():
        shipped = sorted(p.name for p in Path(path.parent if str(path.parent) != "." else
                                              "tune_spaces").glob("*.yaml"))
        raise SweepSpecError(f"sweep spec {path} not found" +
                             (f" (there: {', '.join(shipped)})" if shipped else ""))
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SweepSpecError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(raw, dict):
        raise SweepSpecError(f"{path}: expected a mapping of sweep fields, got {type(raw).__name__}")
    try:
        return SweepSpec.model_validate(raw)
    except ValidationError as err:
        problems = []
        for e in err.errors():
            key = ".".join(str(p) for p in e["loc"]) or "(top level)"
            shown = "" if e["type"] == "missing" else f" (got {e.get('input')!r})"
            problems.append(f"{key}: {e['msg']}{shown}")
        raise SweepSpecError(f"{path}: invalid sweep spec: " + "; ".join(problems)) from err
