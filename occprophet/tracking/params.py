"""What a run's params and metrics are made of, and writing them in MLflow-sized batches.

Params are immutable in MLflow: a re-opened run keeps the values it was logged with, and a
changed value is refused (:class:`ConfigMismatchError`).  Metrics: NaN and +-inf are dropped (an
undefined IoU is NaN by design; MLflow would store it, but it breaks sorting and chart scales).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from typing import Any

from .errors import ConfigMismatchError

MAX_PARAMS_PER_BATCH = 100  # mlflow.utils.validation.MAX_PARAMS_TAGS_PER_BATCH
MAX_METRICS_PER_BATCH = 1000
MAX_PARAM_LENGTH = 6000


def param_str(value: Any) -> str:
    text = str(value)  # what MLflow itself stores for a param value
    return text if len(text) <= MAX_PARAM_LENGTH else text[: MAX_PARAM_LENGTH - 3] + "..."


def flat_config(cfg: Any) -> dict[str, Any]:
    if hasattr(cfg, "to_flat_dict"):
        return cfg.to_flat_dict()
    if isinstance(cfg, Mapping):
        from ..config import flatten
        return flatten(dict(cfg))
    raise TypeError(f"expected a Config or a mapping, got {type(cfg).__name__}")


def finite(value: Any) -> float | None:
    try:
        number = float(value.item() if hasattr(value, "item") else value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def chunks(items: list, size: int) -> Iterable[list]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


def params_to_log(run: Any, flat: Mapping[str, Any], experiment: str, run_name: str) -> dict[str, str]:
    """Params of ``flat`` that ``run`` has not logged yet; raise if a logged one has another value."""
    logged = run.data.params
    todo: dict[str, str] = {}
    changed: list[str] = []
    for key, value in flat.items():
        text = param_str(value)
        if key not in logged:
            todo[key] = text
        elif logged[key] != text:
            changed.append(f"{key}: logged {logged[key]!r}, now {text!r}")
    if changed:
        shown = "; ".join(changed[:10]) + (f"; ... ({len(changed)} keys)" if len(changed) > 10 else "")
        raise ConfigMismatchError(
            f"MLflow run {run_name!r} ({run.info.run_id}) in experiment {experiment!r} was "
            f"logged with a different configuration: {shown}. A resumed run keeps its "
            "configuration (MLflow params are immutable and the checkpoints belong to the "
            "old one): give the changed configuration a new run name, or start a fresh run "
            "(resume=False).")
    return todo


def profile_values(report: Mapping[str, Any]) -> dict[str, float]:
    """``complexity.params_m/.params_all_m/.macs_g/.flops_g`` and per component
    ``complexity.<component>.params_m/.macs_g`` of :func:`occprophet.profiling.profile`."""
    values: dict[str, float] = {}
    for key in ("params_m", "params_all_m", "macs_g", "flops_g"):
        if report.get(key) is not None:
            values[f"complexity.{key}"] = float(report[key])
    for component, entry in (report.get("breakdown") or {}).items():
        for key in ("params_m", "macs_g"):
            if entry.get(key) is not None:
                values[f"complexity.{component}.{key}"] = float(entry[key])
    return values


def log_batches(client: Any, run_id: str, *, params: Mapping[str, str] | None = None,
                tags: Mapping[str, Any] | None = None, metrics: Mapping[str, float] | None = None,
                step: int = 0) -> None:
    """``client.log_batch`` in chunks MLflow accepts (params and tags 100, metrics 1000 a call)."""
    from mlflow.entities import Metric, Param, RunTag

    for chunk in chunks([Param(k, v) for k, v in (params or {}).items()], MAX_PARAMS_PER_BATCH):
        client.log_batch(run_id, params=chunk)
    for chunk in chunks([RunTag(k, str(v)) for k, v in (tags or {}).items()], MAX_PARAMS_PER_BATCH):
        client.log_batch(run_id, tags=chunk)
    now = int(time.time() * 1000)
    items = [Metric(k, v, now, int(step)) for k, v in (metrics or {}).items()]
    for chunk in chunks(items, MAX_METRICS_PER_BATCH):
        client.log_batch(run_id, metrics=chunk)
