"""Score a trained model or a non-learned baseline on a dataset split with the benchmark metric.

The protocol is Cam4DOcc's (``occprophet.metrics``): logits upsampled to the label grid,
IoU_c on the present slot, IoU_f on the last slot, ~IoU_f pooled over all future slots, plus the
per-horizon IoUs.

:func:`score_sources` is the one data pass behind everything here (:func:`occprophet.scoring.score`
over a split): each sequence is read once and the model (if any) runs once per sequence,
feeding one :class:`OccupancyMetric` per *source*:

* ``model``: the model's own forecast;
* ``static-world-own-present``: the model's present-slot prediction (output slot 1 = t) copied
  into every slot (``evaluate --checkpoint C --baseline static-world``);
* ``model-frozen-past``: the model's forecast when every observed frame is the present one (no
  motion visible, ``evaluate --checkpoint C --frozen-past``): a forecaster that uses its history
  scores lower here than as ``model``;
* ``all-free``, ``oracle-static-world``, ``constant-velocity`` (synthetic world only): the
  non-learned baselines of :mod:`occprophet.baselines`, which need no model.

:func:`compare_with_baselines` scores a model and every baseline on the same sequences and
returns the demo's summary (GMO IoUs in percent, NaN as None so the JSON stays valid).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from .baselines import BASELINES
from .config import Config
from .data import build_dataset, collate
from .metric_keys import GMO_KEYS
from .metrics import OccupancyMetric
from .scoring import FROZEN_PAST, MODEL, OWN_PRESENT, check_sources, score

#: the baselines of the demo's comparison, in table order
COMPARED_BASELINES = ("all-free", OWN_PRESENT, "oracle-static-world", "constant-velocity")


def score_sources(cfg: Config, sources: Sequence[str], split: str = "val", *, model=None,
                  limit: int | None = None, device: str | torch.device = "cpu",
                  progress: Callable[[str], None] | None = None, prefix: int | None = None,
                  ) -> tuple[int, dict[str, OccupancyMetric], dict[str, OccupancyMetric] | None]:
    """:func:`occprophet.scoring.score` over the first ``limit`` sequences of ``split``.

    Returns ``(sequences, {source: metric}, {source: metric after the first prefix sequences}
    or None)``; ``prefix`` takes a snapshot on the way (the in-training validation scores the
    first ``val_limit``).
    """
    sources = check_sources(sources, model is not None)
    dataset = build_dataset(cfg, split)
    count = min(len(dataset), limit or len(dataset))
    sequences = ((index, collate([dataset[index]])) for index in range(count))
    scores = score(cfg, sequences, sources, model=model, device=device,
                   tracks=getattr(dataset, "tracks", None), prefix=prefix, count=count,
                   progress=progress)
    return scores.sequences, scores.metrics, scores.at_prefix


def check_source(baseline: str | None, with_model: bool, frozen_past: bool = False) -> None:
    """ValueError unless (baseline, model) is something :func:`evaluate` scores.

    A model alone, a baseline alone, or ``static-world`` with a model (its own present
    prediction copied forward); any other baseline with a model is refused, naming it, and
    ``frozen_past`` takes a model alone.
    """
    if baseline is not None and baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; available: {', '.join(sorted(BASELINES))}")
    if baseline is None and not with_model:
        raise ValueError("evaluate needs a baseline or a model")
    if frozen_past and (baseline is not None or not with_model):
        raise ValueError("--frozen-past scores a model alone: give a checkpoint or run id and no "
                         "baseline")
    if baseline is not None and with_model and baseline != "static-world":
        raise ValueError(f"baseline {baseline!r} does not use a model; only 'static-world' takes one "
                         "(the model's own present prediction copied forward): evaluate "
                         f"{baseline!r} without a checkpoint or run id")


def evaluate(cfg: Config, split: str = "val", *, baseline: str | None = None, model=None,
             limit: int | None = None, device: str | torch.device = "cpu",
             progress: Callable[[str], None] | None = None,
             frozen_past: bool = False) -> dict[str, Any]:
    """Metric JSON for ``baseline`` (a name in ``BASELINES``) or ``model`` over ``split``.

    ``frozen_past`` (a model alone): score the model on inputs whose observed frames all show the
    present (source ``model-frozen-past``).

    ``static-world`` copies the model's present-frame prediction (output slot 1) forward when a
    model is given ("static-world-on-own-present"), and the ground-truth present frame otherwise
    (the result's ``source`` says which).  Only ``static-world`` takes a model.
    """
    check_source(baseline, model is not None, frozen_past)
    if model is not None:
        source = (FROZEN_PAST if frozen_past else MODEL) if baseline is None else OWN_PRESENT
    else:
        # without a model, the static world starts from the ground-truth present frame
        source = "oracle-static-world" if baseline == "static-world" else baseline
    count, metrics, _ = score_sources(cfg, [source], split, model=model, limit=limit,
                                      device=device, progress=progress)
    result = {
        "preset": cfg.preset, "dataset": cfg.data.dataset, "split": split, "task": cfg.data.task,
        "sequences": count, "source": baseline if model is None else "model",
        **({"model_input": cfg.model.input_label} if model is not None else {}),
        "metrics": metrics[source].compute(),
    }
    if frozen_past:
        result["source"] = "model, every observed frame replaced by the present (frozen past)"
    if baseline is not None and model is not None:
        result["source"] = f"{baseline} (present from the model)"
    elif baseline == "static-world":
        result["source"] = "static-world (present from ground truth)"
    return result


# ------------------------------------------------------------------------ the demo's comparison

def _finite(value: float) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def gmo_scores(metric: OccupancyMetric) -> dict[str, float | None]:
    """``{"iou_c", "iou_f", "iou_f_pooled"}`` of the GMO class in percent; undefined -> None."""
    values = metric.compute()
    return {key: _finite(values[name]) for key, name in GMO_KEYS.items()}


def _block(count: int, metrics: dict[str, OccupancyMetric]) -> dict[str, Any]:
    empty = dict.fromkeys(GMO_KEYS)
    return {"val_sequences": count, "model": gmo_scores(metrics[MODEL]),
            "baselines": {name: gmo_scores(metrics[name]) if name in metrics else dict(empty)
                          for name in COMPARED_BASELINES}}


def compare_with_baselines(cfg: Config, model, limit: int | None = None,
                           progress: Callable[[str], None] | None = None, *, split: str = "val",
                           device: str | torch.device = "cpu", prefix: int | None = None,
                           ) -> dict[str, Any]:
    """The model and every baseline of ``COMPARED_BASELINES`` on the same first ``limit`` sequences.

    One data pass (:func:`score_sources`): one read and one model forward per sequence.  Returns
    ``{"val_sequences": N, "model": {iou_c, iou_f, iou_f_pooled}, "baselines": {name: {...}},
    ...}`` with GMO IoUs in percent (None where undefined).  constant-velocity needs the synthetic
    world; elsewhere its values are None and ``notes`` says why.  With ``prefix`` (e.g.
    ``cfg.train.val_limit``), ``at_prefix`` holds the same block on the first ``prefix`` sequences.
    """
    sources = [MODEL, OWN_PRESENT, "all-free", "oracle-static-world"]
    notes = []
    if cfg.data.dataset == "synthetic":
        sources.append("constant-velocity")
    else:
        notes.append(f"constant-velocity skipped: it needs the synthetic world's box tracks "
                     f"(data.dataset={cfg.data.dataset})")
    count, metrics, early = score_sources(cfg, sources, split, model=model, limit=limit,
                                          device=device, progress=progress, prefix=prefix)
    summary = _block(count, metrics)
    summary.update({"split": split, "preset": cfg.preset, "dataset": cfg.data.dataset,
                    "model_input": cfg.model.input_label, "class": "gmo", "unit": "percent"})
    summary["verdict"] = verdict(summary)
    if notes:
        summary["notes"] = notes
    if early is not None:
        summary["at_prefix"] = _block(prefix, early)
    return summary


def verdict(summary: dict[str, Any]) -> str:
    """One line: the model's ~IoU_f against static-world-own-present, as a relative percentage."""
    mine = summary["model"]["iou_f_pooled"]
    base = summary["baselines"][OWN_PRESENT]["iou_f_pooled"]
    head = (f"model ~IoU_f {_fmt(mine).strip()} vs static-world-own-present {_fmt(base).strip()} "
            f"(GMO, {summary['val_sequences']} sequences): ")
    if mine is None or base is None:
        return head + "undefined (no GMO in the labels or predictions)"
    if base == 0:
        return head + ("baseline is 0, relative change undefined; model better" if mine > 0
                       else "both 0: the model forecasts no moving object correctly")
    rel = 100.0 * (mine - base) / base
    word = "better than" if rel > 0 else "worse than" if rel < 0 else "equal to"
    return head + f"{rel:+.1f}% relative: the model is {word} copying its own present forward"


def _fmt(value: float | None) -> str:
    return f"{value:7.2f}" if value is not None else "      -"


def format_comparison(summary: dict[str, Any]) -> str:
    """The side-by-side table (rows model + baselines; GMO IoU_c, IoU_f, ~IoU_f %) and verdict."""
    width = max(len(name) for name in (MODEL, *COMPARED_BASELINES)) + 2
    lines = [f"GMO IoU (%) on {summary['val_sequences']} {summary.get('split', 'val')} sequences"
             + (f"; model input: {summary['model_input']}" if "model_input" in summary else ""),
             f"{'':{width}s} {'IoU_c':>7s} {'IoU_f':>7s} {'~IoU_f':>7s}"]
    rows = [(MODEL, summary["model"])] + list(summary["baselines"].items())
    for name, row in rows:
        lines.append(f"{name:{width}s} " + " ".join(_fmt(row[k]) for k in GMO_KEYS))
    lines += [f"note: {note}" for note in summary.get("notes", [])]
    lines.append(f"verdict: {summary.get('verdict') or verdict(summary)}")
    return "\n".join(lines)


def save_summary(summary: dict[str, Any], path: str | Path) -> Path:
    """Write ``summary`` as strict JSON (NaN / inf become null); returns the path."""
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(summary), indent=2, allow_nan=False, default=str) + "\n")
    return path


def baseline_lines(block: dict[str, Any], key: str = "iou_f_pooled") -> dict[str, float]:
    """``{baseline: value}`` of one metric of a summary block, undefined ones left out (curves)."""
    return {name: row[key] for name, row in block["baselines"].items() if row[key] is not None}


__all__ = ["COMPARED_BASELINES", "GMO_KEYS", "baseline_lines", "check_source",
           "compare_with_baselines", "evaluate", "format_comparison", "gmo_scores", "save_summary",
           "score_sources", "verdict"]
