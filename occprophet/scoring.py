"""The one scoring pass: a model and/or the non-learned baselines over a stream of sequences.

In-training validation (``TrainRunner.validate``), ``occprophet evaluate`` and the demo's
comparison all call :func:`score`; it is the only place that moves a batch to the device to score
it, runs the model for a metric and feeds :class:`OccupancyMetric` (which owns logits -> labels).
Each sequence is read once and the model runs once per sequence for all model sources:

* ``model``: the model's own forecast;
* ``static-world-own-present``: the model's present-slot prediction copied into every slot;
* ``model-frozen-past``: the model's forecast when every observed frame is the present one (no
  motion visible, :func:`freeze_past`);
* the non-learned baselines of :mod:`occprophet.baselines` (except ``static-world``, which needs
  a present prediction: ``static-world-own-present`` above or ``oracle-static-world``).

The result, :class:`Scores`, is mergeable across ranks (:meth:`Scores.reduce_`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from .baselines import BASELINES, run_baseline, static_world
from .config import Config
from .data.batch import OBSERVED_FRAME_KEYS, observed_occupancy, to_device
from .metrics import PRESENT_SLOT, OccupancyMetric, predicted_labels

MODEL = "model"
OWN_PRESENT = "static-world-own-present"
FROZEN_PAST = "model-frozen-past"
MODEL_SOURCES = (MODEL, OWN_PRESENT, FROZEN_PAST)
#: the loss terms a validation pass averages (the criterion's keys)
LOSS_TERMS = ("loss", "loss_occupancy")

#: (outputs, on-device batch) -> loss terms, as the training criterion returns them
Criterion = Callable[[dict, dict], dict[str, torch.Tensor]]


def check_sources(sources: Sequence[str], with_model: bool) -> list[str]:
    """The sources deduplicated in order; ValueError for an unknown one or a model source
    without a model."""
    sources = list(dict.fromkeys(sources))
    if not sources:
        raise ValueError("scoring needs at least one source")
    for name in sources:
        if name not in MODEL_SOURCES and (name not in BASELINES or name == "static-world"):
            known = sorted(set(MODEL_SOURCES) | set(BASELINES) - {"static-world"})
            raise ValueError(f"unknown source {name!r}; available: {', '.join(known)}")
    if not with_model and any(name in MODEL_SOURCES for name in sources):
        raise ValueError(f"sources {', '.join(n for n in sources if n in MODEL_SOURCES)} need a model")
    return sources


def freeze_past(batch: dict, past_frames: int) -> dict:
    """A copy of ``batch`` whose observed frames all show the present: images, cameras (and the
    optional depth) and the observed occupancy (what a ``model.input: occupancy`` model reads)
    of frame T-1 in every observed slot, identity ego motion between them.  The labels and
    future motions are untouched, so only what the model can see of motion changes."""
    present = past_frames - 1
    frozen = dict(batch, observed_occupancy=observed_occupancy(batch, past_frames))
    for key in OBSERVED_FRAME_KEYS:
        if key in frozen:                                            # (B, T, ...)
            frozen[key] = frozen[key][:, present:present + 1].expand_as(frozen[key]).clone()
    ego_motion = batch["ego_motion"].clone()                         # (B, S, 4, 4)
    ego_motion[:, :present] = torch.eye(4, dtype=ego_motion.dtype, device=ego_motion.device)
    frozen["ego_motion"] = ego_motion
    return frozen


@dataclass
class Scores:
    """What a pass scored: one metric per source, the mean criterion loss when one was given,
    the first sequence's forecast when asked, and a snapshot after the first sequences."""

    sequences: int
    metrics: dict[str, OccupancyMetric]
    #: float64 (sum of each of LOSS_TERMS, sequences) when a criterion was given
    loss_sums: torch.Tensor | None = None
    example: dict[str, Any] | None = None
    at_prefix: dict[str, OccupancyMetric] | None = field(default=None, repr=False)

    def reduce_(self) -> Scores:
        """Sum the counts and losses over all ranks (collective; a no-op without a process group)."""
        from .collectives import all_reduce_sum_

        for metric in self.metrics.values():
            metric.reduce_()
        if self.loss_sums is not None:
            all_reduce_sum_(self.loss_sums)
        return self

    def mean_losses(self) -> dict[str, float]:
        """``{term: mean over the scored sequences}`` of the criterion's LOSS_TERMS."""
        if self.loss_sums is None:
            return {}
        count = max(self.loss_sums[-1], 1)
        return {term: float(self.loss_sums[i] / count) for i, term in enumerate(LOSS_TERMS)}


def _progress_line(done: int, count: int, start: float) -> str:
    rate = done / max(time.perf_counter() - start, 1e-9)
    return (f"{done}/{count} sequences  {rate:.2f}/s  "
            f"ETA {(count - done) / rate:.0f} s")


@torch.no_grad()
def score(cfg: Config, sequences: Iterable[tuple[int, dict]], sources: Sequence[str], *,
          model=None, device: str | torch.device = "cpu", criterion: Criterion | None = None,
          tracks: Callable[[int], Any] | None = None, keep_example: bool = False,
          prefix: int | None = None, count: int | None = None,
          progress: Callable[[str], None] | None = None) -> Scores:
    """Score ``sources`` over ``sequences``: (dataset index, CPU batch of one sequence) pairs.

    The model (eval mode for the pass, its previous mode restored after) runs once per sequence
    for ``model`` and ``static-world-own-present``, once more for ``model-frozen-past``.
    ``criterion`` (validation) also averages its loss terms over the model's forecasts;
    ``tracks(index)`` gives the constant-velocity baseline its box tracks; ``prefix`` snapshots
    the metrics after that many sequences; ``count`` (the expected number) paces ``progress``.
    """
    sources = check_sources(sources, model is not None)
    metrics = {name: OccupancyMetric.from_config(cfg) for name in sources}
    scores = Scores(0, metrics, torch.zeros(len(LOSS_TERMS) + 1, dtype=torch.float64)
                    if criterion is not None else None)
    if criterion is not None and MODEL not in metrics:
        raise ValueError("a criterion scores the model's forecast: include the 'model' source")
    if "constant-velocity" in metrics and tracks is None:
        raise ValueError("the constant-velocity baseline needs the synthetic world's box tracks "
                         f"(data.dataset={cfg.data.dataset})")
    needs_model = any(name in MODEL_SOURCES for name in sources)
    was_training = bool(model is not None and model.training)
    if model is not None:
        model.eval()
    start = time.perf_counter()
    try:
        for index, batch in sequences:
            target = batch["occupancy"]
            if needs_model:
                on_device = to_device(batch, device)
            if MODEL in metrics or OWN_PRESENT in metrics:
                outputs = model(on_device)
                logits = outputs["occupancy"]
                if MODEL in metrics:
                    metrics[MODEL].update_logits(logits, on_device["occupancy"])
                if criterion is not None:
                    losses = criterion(outputs, on_device)
                    scores.loss_sums += torch.tensor(
                        [float(losses[term]) for term in LOSS_TERMS] + [1.0], dtype=torch.float64)
                if keep_example and scores.example is None:
                    scores.example = {"pred": predicted_labels(logits[0], target.shape[-3:]),
                                      "target": target[0, -logits.shape[1]:].cpu(),
                                      "sequence_id": batch["sequence_id"][0]}
                if OWN_PRESENT in metrics:
                    present = predicted_labels(logits[0, PRESENT_SLOT:PRESENT_SLOT + 1],
                                               target.shape[-3:])
                    metrics[OWN_PRESENT].update_labels(static_world(present, cfg), target)
                del outputs, logits
            if FROZEN_PAST in metrics:
                logits = model(freeze_past(on_device, cfg.model.past_frames))["occupancy"]
                metrics[FROZEN_PAST].update_logits(logits, on_device["occupancy"])
                del logits
            for name in sources:
                if name in MODEL_SOURCES:
                    continue
                extra = {"tracks": tracks(index)} if name == "constant-velocity" else {}
                metrics[name].update_labels(run_baseline(name, batch, cfg, **extra), target)
            scores.sequences += 1
            if prefix is not None and scores.sequences == prefix:
                scores.at_prefix = {k: OccupancyMetric.from_state_dict(m.state_dict())
                                    for k, m in metrics.items()}
            if progress and count and (scores.sequences % 10 == 0 or scores.sequences == count):
                progress(_progress_line(scores.sequences, count, start))
    finally:
        if was_training:
            model.train()
    return scores


__all__ = ["FROZEN_PAST", "LOSS_TERMS", "MODEL", "MODEL_SOURCES", "OWN_PRESENT", "Scores",
           "check_sources", "freeze_past", "score"]
