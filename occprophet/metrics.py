"""Cam4DOcc occupancy-forecasting IoU: exact, streaming, pooled confusion matrices.

The protocol (Cam4DOcc ``fast_hist`` / ``cm_to_ious``, used unchanged by OccProphet):

* The network predicts T' = future_frames + 2 slots: t-1, t (the present), t+1 .. t+F.
  Their targets are the **last T' frames** of the label sequence (``gt[:, -T':]``).
* Logits at the feature grid are upsampled one slot at a time to the label grid
  (``F.interpolate``, trilinear, ``align_corners=False``) and argmaxed over classes.
* One confusion matrix ``hist[gt, pred]`` per output slot is accumulated with ``bincount``
  over every voxel whose label is not ``ignore_index`` (255), summed over all samples and all
  workers.  Counts are int64 throughout: exact at any dataset size, merge order irrelevant.
* IoU of class c = TP / (TP + FP + FN) from a (possibly pooled) matrix, TP = hist[c, c],
  FP = column c minus TP, FN = row c minus TP.  Class 0 (free) is never reported.

Reported metrics (percent, like the paper; see :meth:`OccupancyMetric.compute`):

==========================  ==============================================================
``iou_c/<cls>``             slot 1 (present)                                   IoU_c
``iou_f/<cls>``             last slot (t+F: 2 s nuScenes, 0.8 s Lyft)          IoU_f
``iou_f_pooled/<cls>``      slots 2..T'-1 summed into one matrix                ~IoU_f
``iou_f_mean_of_horizons``  plain mean of the F per-horizon IoUs (close to, not equal to ~IoU_f)
``iou_h{k}/<cls>``          future slot k alone, k = 1..F                     per-horizon table
==========================  ==============================================================

``<cls>`` is ``gmo`` (class 1) and, for 3-class tasks, ``gso`` (class 2), plus ``mean``.

Empty classes: when a class has TP + FP + FN = 0 (never in the labels, never predicted) its
IoU is **NaN** (undefined, not 0 and not 100).  ``mean`` is the mean over the non-free classes
whose IoU is defined (NaN only if none is); ``iou_f_mean_of_horizons/<cls>`` likewise averages
the defined horizons.  The rule for ``mean`` is the same in every family: the mean over classes
of that family's per-class values.

Multi-worker evaluation: each worker updates its own metric, then either call
:meth:`OccupancyMetric.reduce_` once (all_reduce SUM under ``torch.distributed``; a no-op
without a process group) or ship :meth:`state_dict` to one place and :meth:`merge` them.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import torch
import torch.nn.functional as F

from .data.batch import IGNORE_LABEL


def slot_labels(logits: torch.Tensor, label_shape: tuple[int, ...]) -> torch.Tensor:
    """One slot's logits (B, K, x, y, z) -> labels (B, X, Y, Z) (int64, on the logits' device):
    float32, trilinear upsampling to the label grid (``align_corners=False``; skipped when
    already at label size), argmax over K (ties to the lower class, as ``torch.argmax``)."""
    slot = logits.float()
    if tuple(slot.shape[2:]) != tuple(label_shape):
        slot = F.interpolate(slot, size=tuple(label_shape), mode="trilinear", align_corners=False)
    return slot.argmax(dim=1)


def predicted_labels(logits: torch.Tensor, label_shape: tuple[int, int, int]) -> torch.Tensor:
    """(T', K, x, y, z) feature-grid logits of one sample -> (T', X, Y, Z) uint8 labels on the
    CPU (pictures, static-world baselines), one slot at a time as the metric scores them."""
    return torch.stack([slot_labels(slot[None], label_shape)[0].to(torch.uint8).cpu()
                        for slot in logits])


CLASS_NAMES: dict[int, tuple[str, ...]] = {2: ("gmo",), 3: ("gmo", "gso")}
PRESENT_SLOT = 1  # slot 0 is t-1, slot 1 the present, slots 2.. the future


def class_names(num_classes: int) -> tuple[str, ...]:
    """Names of the reported (non-free) classes, in class-index order from 1."""
    if num_classes not in CLASS_NAMES:
        raise ValueError(f"num_classes must be 2 (free, GMO) or 3 (free, GMO, GSO), got {num_classes}")
    return CLASS_NAMES[num_classes]


def confusion_matrix(pred: torch.Tensor, target: torch.Tensor, num_classes: int,
                     ignore_index: int = IGNORE_LABEL) -> torch.Tensor:
    """``hist[gt, pred]`` (K, K) int64 over voxels whose target is not ``ignore_index``.

    ``pred`` and ``target`` are integer label tensors of the same shape (any dtype that holds
    0..K-1; uint8 is fine).  Values outside 0..K-1 (other than ignored targets) raise: a
    2-class metric fed GSO labels is a data bug, not something to truncate silently (the
    upstream ``bincount`` truncation would miscount it).  Computed on the tensors' device.
    """
    if pred.shape != target.shape:
        raise ValueError(f"prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}")
    if pred.is_floating_point() or target.is_floating_point():
        raise TypeError("confusion_matrix takes integer labels; argmax the logits first")
    k = num_classes
    target = target.reshape(-1)
    pred = pred.reshape(-1)
    valid = target != ignore_index
    bad_t = valid & ((target < 0) | (target >= k)) if target.is_signed() else valid & (target >= k)
    if bool(bad_t.any()):
        raise ValueError(f"target labels {torch.unique(target[bad_t]).tolist()} outside 0..{k - 1} "
                         f"(and not ignore_index={ignore_index})")
    if pred.numel() and (int(pred.min()) < 0 or int(pred.max()) >= k):
        bad_p = (pred < 0) | (pred >= k)
        raise ValueError(f"predicted labels {torch.unique(pred[bad_p]).tolist()} outside 0..{k - 1}")
    # no boolean gather (memory at 512x512x40): ignored voxels go to an extra bin, then dropped
    idx = target.long() * k + pred
    idx.masked_fill_(~valid, k * k)
    return torch.bincount(idx, minlength=k * k + 1)[:k * k].reshape(k, k)


def iou_from_confusion(hist: torch.Tensor) -> torch.Tensor:
    """Per-class IoU (fraction, float64) from one (K, K) ``hist[gt, pred]``; NaN where empty."""
    hist = hist.to(torch.float64)
    tp = hist.diagonal()
    denom = hist.sum(0) + hist.sum(1) - tp  # TP + FP + FN
    out = torch.full_like(tp, float("nan"))
    nz = denom > 0
    out[nz] = tp[nz] / denom[nz]
    return out


def _nanmean(values: Iterable[float]) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return sum(vals) / len(vals) if vals else float("nan")


class OccupancyMetric:
    """Streaming exact confusion matrices, one per output slot: ``confusion`` (T', K, K) int64.

    ``num_classes`` K includes free (2 or 3); ``future_frames`` F gives T' = F + 2.
    Counts live on the CPU; per-update work (upsampling, argmax, bincount) runs on the
    inputs' device and only the (T', K, K) counts are copied back.
    """

    def __init__(self, num_classes: int, future_frames: int, ignore_index: int = IGNORE_LABEL):
        class_names(num_classes)  # validates
        if future_frames < 1:
            raise ValueError(f"future_frames must be >= 1, got {future_frames}")
        self.num_classes = int(num_classes)
        self.future_frames = int(future_frames)
        self.ignore_index = int(ignore_index)
        self.confusion = torch.zeros(self.output_frames, num_classes, num_classes, dtype=torch.int64)
        self.samples = 0

    @classmethod
    def from_config(cls, cfg: Any, ignore_index: int = IGNORE_LABEL) -> OccupancyMetric:
        return cls(cfg.model.num_classes, cfg.model.future_frames, ignore_index)

    @property
    def output_frames(self) -> int:
        return self.future_frames + 2

    @property
    def class_names(self) -> tuple[str, ...]:
        return class_names(self.num_classes)

    def reset(self) -> None:
        self.confusion.zero_()
        self.samples = 0

    # ------------------------------------------------------------------ updates
    def _targets(self, target_sequence: torch.Tensor, batch: int) -> torch.Tensor:
        if target_sequence.dim() != 5:
            raise ValueError(f"target_sequence must be (B, S, X, Y, Z), got {tuple(target_sequence.shape)}")
        b, s = target_sequence.shape[:2]
        if b != batch:
            raise ValueError(f"batch size mismatch: predictions {batch}, targets {b}")
        if s < self.output_frames:
            raise ValueError(f"target sequence has {s} frames, fewer than the {self.output_frames} "
                             f"output slots (future_frames={self.future_frames} + 2)")
        return target_sequence[:, s - self.output_frames:]

    def _add(self, per_slot: list[torch.Tensor], batch: int) -> None:
        self.confusion += torch.stack(per_slot).cpu()
        self.samples += batch

    @torch.no_grad()
    def update_labels(self, pred_labels: torch.Tensor, target_sequence: torch.Tensor) -> None:
        """Add predicted labels (B, T', X, Y, Z) against the last T' frames of (B, S, X, Y, Z)."""
        if pred_labels.dim() != 5 or pred_labels.shape[1] != self.output_frames:
            raise ValueError(f"pred_labels must be (B, T'={self.output_frames}, X, Y, Z), "
                             f"got {tuple(pred_labels.shape)}")
        targets = self._targets(target_sequence, pred_labels.shape[0])
        if targets.shape[2:] != pred_labels.shape[2:]:
            raise ValueError(f"label grid mismatch: predictions {tuple(pred_labels.shape[2:])}, "
                             f"targets {tuple(targets.shape[2:])}")
        per_slot = [confusion_matrix(pred_labels[:, t], targets[:, t].to(pred_labels.device),
                                     self.num_classes, self.ignore_index)
                    for t in range(self.output_frames)]
        self._add(per_slot, pred_labels.shape[0])

    @torch.no_grad()
    def update_logits(self, logits: torch.Tensor, target_sequence: torch.Tensor) -> None:
        """Add logits (B, T', K, x, y, z) at the feature grid against (B, S, X, Y, Z) labels.

        Slot by slot: cast to float32, trilinear upsampling to the label grid
        (``align_corners=False``; skipped when already at label size), argmax over K
        (ties go to the lower class index, as ``torch.argmax``), bincount.  Peak extra memory
        is one slot: B*K*X*Y*Z float32 (84 MB for B=1, K=2 at 512x512x40).
        """
        if logits.dim() != 6 or logits.shape[1] != self.output_frames or logits.shape[2] != self.num_classes:
            raise ValueError(f"logits must be (B, T'={self.output_frames}, K={self.num_classes}, x, y, z), "
                             f"got {tuple(logits.shape)}")
        targets = self._targets(target_sequence, logits.shape[0])
        size = tuple(targets.shape[2:])
        per_slot = []
        for t in range(self.output_frames):
            pred = slot_labels(logits[:, t], size)
            per_slot.append(confusion_matrix(pred, targets[:, t].to(pred.device),
                                             self.num_classes, self.ignore_index))
        self._add(per_slot, logits.shape[0])

    # ------------------------------------------------------------------ combining
    def _check_compatible(self, num_classes: int, future_frames: int, ignore_index: int) -> None:
        mine = (self.num_classes, self.future_frames, self.ignore_index)
        theirs = (num_classes, future_frames, ignore_index)
        if mine != theirs:
            raise ValueError(f"incompatible metrics (num_classes, future_frames, ignore_index): "
                             f"{mine} vs {theirs}")

    def merge(self, other: OccupancyMetric | dict) -> OccupancyMetric:
        """Add another metric's counts (or its ``state_dict()``) into this one; returns self."""
        if isinstance(other, dict):
            other = OccupancyMetric.from_state_dict(other)
        self._check_compatible(other.num_classes, other.future_frames, other.ignore_index)
        self.confusion += other.confusion.to(self.confusion.device, torch.int64)
        self.samples += other.samples
        return self

    def state_dict(self) -> dict:
        return {"num_classes": self.num_classes, "future_frames": self.future_frames,
                "ignore_index": self.ignore_index, "samples": self.samples,
                "confusion": self.confusion.clone()}

    def load_state_dict(self, state: dict) -> None:
        self._check_compatible(int(state["num_classes"]), int(state["future_frames"]),
                               int(state.get("ignore_index", IGNORE_LABEL)))
        conf = torch.as_tensor(state["confusion"])
        if conf.shape != self.confusion.shape:
            raise ValueError(f"confusion shape {tuple(conf.shape)} != {tuple(self.confusion.shape)}")
        if conf.is_floating_point():
            raise TypeError("confusion counts must be integers")
        self.confusion = conf.to("cpu", torch.int64).clone()
        self.samples = int(state.get("samples", 0))

    @classmethod
    def from_state_dict(cls, state: dict) -> OccupancyMetric:
        metric = cls(int(state["num_classes"]), int(state["future_frames"]),
                     int(state.get("ignore_index", IGNORE_LABEL)))
        metric.load_state_dict(state)
        return metric

    def reduce_(self) -> OccupancyMetric:
        """all_reduce SUM of the counts over all ranks when torch.distributed is initialised.

        A no-op otherwise.  Collective: every rank must call it, once, after its last update
        (calling it twice multiplies the counts by the world size).  The counts stay on the CPU
        (:mod:`occprophet.collectives` routes them through a device the backend serves).
        Returns self.
        """
        from .collectives import all_reduce_sum_

        packed = torch.cat([self.confusion.reshape(-1),
                            torch.tensor([self.samples], dtype=torch.int64)])
        all_reduce_sum_(packed)
        self.confusion = packed[:-1].reshape(self.confusion.shape).clone()
        self.samples = int(packed[-1])
        return self

    # ------------------------------------------------------------------ results
    def _family(self, hist: torch.Tensor) -> dict[str, float]:
        ious = iou_from_confusion(hist)[1:].tolist()
        vals = {name: 100.0 * v for name, v in zip(self.class_names, ious)}
        vals["mean"] = _nanmean(vals.values())
        return vals

    def compute(self) -> dict[str, float]:
        """Flat dict of floats, IoUs in percent; NaN for undefined (see module docstring)."""
        conf = self.confusion
        fut = conf[PRESENT_SLOT + 1:]
        families = {
            "iou_c": self._family(conf[PRESENT_SLOT]),
            "iou_f": self._family(conf[-1]),
            "iou_f_pooled": self._family(fut.sum(0)),
        }
        horizons = [self._family(fut[k]) for k in range(self.future_frames)]
        moh = {name: _nanmean(h[name] for h in horizons) for name in self.class_names}
        moh["mean"] = _nanmean(moh.values())
        families["iou_f_mean_of_horizons"] = moh
        for k, h in enumerate(horizons, start=1):
            families[f"iou_h{k}"] = h
        out = {f"{fam}/{name}": float(v) for fam, vals in families.items() for name, v in vals.items()}
        out["voxels_counted"] = float(conf.sum())
        out["samples_counted"] = float(self.samples)
        return out

    def __repr__(self) -> str:
        return (f"OccupancyMetric(num_classes={self.num_classes}, future_frames={self.future_frames}, "
                f"samples={self.samples}, voxels={int(self.confusion.sum())})")


def format_table(metrics: dict[str, float]) -> str:
    """A human-readable table of :meth:`OccupancyMetric.compute` output (NaN shown as '-')."""
    classes: list[str] = []
    for key in metrics:
        if key.startswith("iou_c/"):
            classes.append(key.split("/", 1)[1])
    horizons = sorted({int(k.split("/")[0][len("iou_h"):]) for k in metrics if k.startswith("iou_h")})
    columns = [("IoU_c", "iou_c"), ("IoU_f", "iou_f"), ("~IoU_f", "iou_f_pooled"),
               ("mean(h)", "iou_f_mean_of_horizons")] + [(f"+{k}", f"iou_h{k}") for k in horizons]

    def cell(v: float | None) -> str:
        return "-" if v is None or math.isnan(v) else f"{v:.2f}"

    width = max([5] + [len(c) for c in classes])
    head = "class".ljust(width) + "".join(f"{title:>9}" for title, _ in columns)
    lines = [head, "-" * len(head)]
    for name in classes:
        lines.append(name.ljust(width) + "".join(f"{cell(metrics.get(f'{fam}/{name}')):>9}"
                                                 for _, fam in columns))
    footer = []
    if "samples_counted" in metrics:
        footer.append(f"samples {int(metrics['samples_counted'])}")
    if "voxels_counted" in metrics:
        footer.append(f"voxels {int(metrics['voxels_counted'])}")
    if footer:
        lines.append(", ".join(footer) + "  (IoU %, ~IoU_f = future slots pooled, +k = horizon k)")
    return "\n".join(lines)
