"""Forecast pictures for runs and reports (matplotlib, Agg; no display, no pyplot state).

Figures are built as ``matplotlib.figure.Figure`` objects on an Agg canvas, so they are safe in
Ray workers and threads and need no ``plt.close`` (drop the reference; ``save_figure`` or
``RunTracker.log_figure`` write them).

BEV convention (as :mod:`occprophet.data.synthetic.pictures`): looking down on the present ego frame,
x (forward) up, y (left) to the left, ego at the grid centre (a triangle pointing forward).  A
column's class is the max over Z of its occupancy: GMO over GSO over free.  A column is *ignore*
(grey) when every voxel of it is 255 in the target.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from .data.batch import IGNORE_LABEL

PANEL_INCH = 2.2

# class maps: 0 free, 1 GMO, 2 GSO, 3 ignore (colours match data/synthetic/pictures.py)
CLASS_COLORS = ("#ffffff", "#d91a1a", "#73737f", "#d4d4d4")
CLASS_LABELS = ("free", "GMO", "GSO", "ignore")
# GMO error map: 0 TN, 1 TP, 2 FP, 3 FN, 4 ignore (Okabe-Ito: colour-blind safe)
ERROR_COLORS = ("#ffffff", "#009e73", "#e69f00", "#0072b2", "#d4d4d4")
ERROR_LABELS = ("TN", "TP (GMO)", "FP (GMO)", "FN (GMO)", "ignore")


def _np(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def bev_classes(occ: np.ndarray, ignore_index: int = IGNORE_LABEL) -> np.ndarray:
    """(..., X, Y, Z) labels -> (..., X, Y): 0 free, 1 GMO, 2 GSO, 3 ignore (all-255 column)."""
    occ = _np(occ)
    gmo = (occ == 1).any(-1)
    gso = (occ == 2).any(-1)
    ignore = (occ == ignore_index).all(-1)
    return np.select([gmo, gso, ignore], [1, 2, 3], 0).astype(np.uint8)


def error_map(pred: np.ndarray, target: np.ndarray, ignore_index: int = IGNORE_LABEL) -> np.ndarray:
    """(..., X, Y, Z) -> (..., X, Y) GMO errors in BEV: 0 TN, 1 TP, 2 FP, 3 FN, 4 ignore."""
    pred, target = _np(pred), _np(target)
    p = (pred == 1).any(-1)
    t = (target == 1).any(-1)
    ignore = (target == ignore_index).all(-1)
    return np.select([ignore, p & t, p & ~t, ~p & t], [4, 1, 2, 3], 0).astype(np.uint8)


def gmo_iou(pred: np.ndarray, target: np.ndarray, ignore_index: int = IGNORE_LABEL) -> float:
    """3-D voxel IoU of GMO (%) over the non-ignored voxels; NaN when GMO is absent in both."""
    pred, target = _np(pred), _np(target)
    valid = target != ignore_index
    p, t = (pred == 1) & valid, (target == 1) & valid
    union = np.count_nonzero(p | t)
    return 100.0 * np.count_nonzero(p & t) / union if union else float("nan")


def _bev_extent(shape: tuple[int, int], lower, upper) -> tuple[tuple[float, ...], float, float, str]:
    """imshow extent for the x-up / y-left view, the ego position, and the axis unit."""
    nx, ny = shape
    if lower is None or upper is None:  # voxel units, centred on the ego
        lower, upper, unit = (-nx / 2, -ny / 2), (nx / 2, ny / 2), "voxels"
    else:
        unit = "m"
    return (upper[1], lower[1], lower[0], upper[0]), 0.0, 0.0, unit


def forecast_figure(pred, target, slot_names: Sequence[str], title: str = "", *,
                    lower: Sequence[float] | None = None, upper: Sequence[float] | None = None,
                    ignore_index: int = IGNORE_LABEL, panel_inch: float = PANEL_INCH) -> Figure:
    """Ground truth / prediction / GMO error map in BEV, one column per output slot.

    ``pred`` (T', X, Y, Z) uint8 labels, ``target`` (T', X, Y, Z) uint8 with ``ignore_index``;
    ``slot_names`` one per slot (e.g. ``["t-1", "t", "t+1", ...]``).  ``lower``/``upper`` (the
    grid's, metres) label the axes in metres; without them the axes count voxels.  Each error
    panel shows that slot's 3-D GMO IoU.  Exactly 3 x T' axes.
    """
    pred, target = _np(pred), _np(target)
    if pred.shape != target.shape or pred.ndim != 4:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must both be (T', X, Y, Z)")
    slots = pred.shape[0]
    if len(slot_names) != slots:
        raise ValueError(f"{len(slot_names)} slot names for {slots} slots")
    extent, ego_x, ego_y, unit = _bev_extent(pred.shape[1:3], lower, upper)
    fig = _figure(panel_inch * slots + 0.4, panel_inch * 3 + 0.9)
    axes = fig.subplots(3, slots, squeeze=False, sharex=True, sharey=True)
    cls_cmap, err_cmap = ListedColormap(CLASS_COLORS), ListedColormap(ERROR_COLORS)
    gt_bev = bev_classes(target, ignore_index)
    pred_bev = bev_classes(np.where(pred == ignore_index, 0, pred), ignore_index)
    errors = error_map(pred, target, ignore_index)
    rows = (("ground truth", gt_bev, cls_cmap, len(CLASS_COLORS)),
            ("prediction", pred_bev, cls_cmap, len(CLASS_COLORS)),
            ("GMO error", errors, err_cmap, len(ERROR_COLORS)))
    for r, (row_name, maps, cmap, n) in enumerate(rows):
        for s in range(slots):
            ax = axes[r, s]
            # array (X, Y) -> image rows = x descending (forward up), columns = y descending (left left)
            ax.imshow(maps[s][::-1, ::-1], cmap=cmap, vmin=-0.5, vmax=n - 0.5, extent=extent,
                      interpolation="nearest", aspect="equal")
            ax.plot([ego_y], [ego_x], marker="^", markersize=6, color="black",
                    markeredgecolor="white", markeredgewidth=0.6, linestyle="none")
            ax.tick_params(labelsize=6, length=2)
            ax.xaxis.set_major_locator(MaxNLocator(5, prune="both"))
            ax.yaxis.set_major_locator(MaxNLocator(5, prune="both"))
            ax.label_outer()
            if r == 0:
                ax.set_title(slot_names[s], fontsize=9)
            if s == 0:
                ax.set_ylabel(f"{row_name}\nx ({unit})", fontsize=8)
            if r == 2:
                ax.set_xlabel(f"y ({unit})", fontsize=7)
                iou = gmo_iou(pred[s], target[s], ignore_index)
                text = "IoU n/a" if np.isnan(iou) else f"IoU {iou:.1f}"
                ax.text(0.03, 0.97, text, transform=ax.transAxes, fontsize=7, va="top", ha="left",
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.6", "alpha": 0.85})
    handles = [Patch(facecolor=c, edgecolor="0.5", label=l) for c, l in zip(CLASS_COLORS[1:], CLASS_LABELS[1:])]
    handles += [Patch(facecolor=c, edgecolor="0.5", label=l) for c, l in zip(ERROR_COLORS[1:4], ERROR_LABELS[1:4])]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False,
               handlelength=1.2, columnspacing=1.0)
    heading = "BEV forecast, present ego frame (x forward up, max over z; 3-D GMO IoU %)"
    fig.suptitle(f"{title}\n{heading}" if title else heading, fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 1), h_pad=0.8, w_pad=0.2)
    return fig


def curve_figure(history: Mapping[str, Sequence[tuple[float, float]]],
                 baselines: Mapping[str, float] | None = None, title: str = "", *,
                 xlabel: str = "step", ylabel: str = "", size: tuple[float, float] = (5.0, 3.2)) -> Figure:
    """Metric curves vs step, with a dashed horizontal line per baseline.

    ``history``: ``{"val/iou_f_pooled/gmo": [(step, value), ...]}``; ``baselines``:
    ``{"static world": 21.3}``.  Non-finite values are skipped.
    """
    fig = _figure(*size)
    ax = fig.add_subplot(1, 1, 1)
    drawn = 0
    for name, points in history.items():
        pts = [(float(s), float(v)) for s, v in points if v is not None and np.isfinite(v)]
        if not pts:
            continue
        steps, values = zip(*sorted(pts))
        ax.plot(steps, values, marker="o" if len(pts) < 30 else None, markersize=3, linewidth=1.4, label=name)
        drawn += 1
    colors = ("0.25", "#cc79a7", "#56b4e9", "#d55e00", "#009e73")
    for i, (name, value) in enumerate((baselines or {}).items()):
        if value is None or not np.isfinite(value):
            continue
        ax.axhline(float(value), color=colors[i % len(colors)], linestyle="--", linewidth=1.1,
                   label=f"{name} ({value:.3g})")
        drawn += 1
    if not drawn:
        ax.text(0.5, 0.5, "no data yet", transform=ax.transAxes, ha="center", va="center", color="0.4")
    ax.set_xlabel(xlabel, fontsize=8)
    if ylabel:
        ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.3, linewidth=0.6)
    if drawn:
        ax.legend(fontsize=7, frameon=False)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` (PNG, PDF, SVG by suffix), creating parent folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path
