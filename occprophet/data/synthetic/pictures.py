"""Pictures of one sample (matplotlib, Agg): camera / depth mosaics, BEV labels, flow, overlay.

BEV pictures look down on the present ego frame with x (forward) up and y (left) to the left.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...config import Config
from ..batch import IGNORE_LABEL, IMAGE_MEAN, IMAGE_STD

CLASS_COLORS = np.array([[1.0, 1.0, 1.0], [0.85, 0.1, 0.1], [0.45, 0.45, 0.5]], np.float32)


def _np(x):
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _strip_batch(sample: dict) -> dict:
    if _np(sample["images"]).ndim == 6:  # a collated batch: show its first sample
        return {k: (v[0] if (torch.is_tensor(v) or isinstance(v, (list, np.ndarray))) else v)
                for k, v in sample.items()}
    return sample


def denormalise(images) -> np.ndarray:
    """(..., 3, H, W) normalised -> (..., H, W, 3) in [0, 1]."""
    im = _np(images).astype(np.float32)
    std = np.asarray(IMAGE_STD, np.float32)[:, None, None]
    im = im * std + np.asarray(IMAGE_MEAN, np.float32)[:, None, None]
    return np.clip(np.moveaxis(im, -3, -1), 0, 1)


def bev_classes(occ: np.ndarray) -> np.ndarray:
    """(X, Y, Z) labels -> (X, Y) top-down class: GMO over GSO over free (255 shows as free)."""
    occ = np.where(occ == IGNORE_LABEL, 0, occ)
    gmo = (occ == 1).any(-1)
    gso = (occ == 2).any(-1)
    return np.where(gmo, 1, np.where(gso, 2, 0)).astype(np.uint8)


def _bev_image(cls2d: np.ndarray) -> np.ndarray:
    return CLASS_COLORS[cls2d][::-1, ::-1]


def _extent(cfg: Config):
    lo, up = cfg.grid.lower, cfg.grid.upper
    return (up[1], lo[1], lo[0], up[0])


def present_to_frames(ego_motion: np.ndarray, n_past: int) -> np.ndarray:
    """(n_past, 4, 4): present ego frame -> observed frame k (inverse of the chained motions)."""
    out = []
    for k in range(n_past):
        m = np.eye(4)
        for j in range(k, n_past - 1):
            m = ego_motion[j].astype(np.float64) @ m
        out.append(np.linalg.inv(m))  # m: frame k -> present
    return np.stack(out)


def project_points(points_ego: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray,
                   image_size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego points (n, 3) -> pixel (u, v) and a visibility mask for one camera."""
    ego_to_cam = np.linalg.inv(cam_to_ego)
    pc = points_ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics[0, 0] * pc[:, 0] / z + intrinsics[0, 2]
        v = intrinsics[1, 1] * pc[:, 1] / z + intrinsics[1, 2]
    h, w = image_size
    ok = (z > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return u, v, ok


def show(sample: dict, cfg: Config, out_dir, prefix: str = "", dpi: int = 110) -> list[Path]:
    """Write ``cameras``, ``depth`` (if the sample has it), ``bev``, ``flow`` and ``overlay`` PNGs."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sample = _strip_batch(sample)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = cfg.cameras.names
    imgs = denormalise(sample["images"])  # (T,N,H,W,3)
    t, n, h, w = imgs.shape[:4]
    occ = _np(sample["occupancy"])
    s = occ.shape[0]
    written: list[Path] = []
    title = f"{sample.get('sequence_id', '')}  task={cfg.data.task}"
    scale = max(1.0, 96.0 / h)

    def save(fig, name):
        path = out / f"{prefix}{name}.png"
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    def mosaic(arrays, name, cmap=None, vmax=None, overlay=None):
        fig, axes = plt.subplots(t, n, figsize=(n * w * scale / 60, t * h * scale / 60 + 0.6),
                                 squeeze=False)
        for i in range(t):
            for j in range(n):
                ax = axes[i, j]
                ax.imshow(arrays[i, j], cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest")
                if overlay is not None:
                    overlay(ax, i, j)
                ax.set_xticks([])
                ax.set_yticks([])
                if i == 0:
                    ax.set_title(names[j].replace("CAM_", ""), fontsize=7)
                if j == 0:
                    ax.set_ylabel(f"t{i - (t - 1)}" if i < t - 1 else "t (present)", fontsize=7)
        fig.suptitle(f"{name}: {title}", fontsize=8)
        save(fig, name)

    mosaic(imgs, "cameras")
    if "depth" in sample:
        depth = _np(sample["depth"]).astype(np.float32)
        shown = np.where(depth > 0, depth, np.nan)
        vmax = float(np.nanpercentile(shown, 99)) if np.isfinite(shown).any() else 1.0
        mosaic(shown, "depth", cmap="viridis_r", vmax=vmax)

    # BEV of the labels over the S frames
    ext = _extent(cfg)
    fig, axes = plt.subplots(1, s, figsize=(2.3 * s, 2.6), squeeze=False)
    for f in range(s):
        ax = axes[0, f]
        ax.imshow(_bev_image(bev_classes(occ[f])), extent=ext, interpolation="nearest")
        ax.plot([0], [0], marker="^", color="tab:blue", markersize=5)
        rel = f - (t - 1)
        ax.set_title(f"t{rel:+d}" if rel else "t (present)", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"occupancy BEV (red GMO, grey GSO), present ego frame: {title}", fontsize=8)
    save(fig, "bev")

    # flow arrows on the BEV (one arrow per valid feature column)
    flow = _np(sample["flow"])
    valid = _np(sample["flow_valid"])
    fv = cfg.grid.feature_voxel
    lo = np.asarray(cfg.grid.lower)
    fig, axes = plt.subplots(1, s, figsize=(2.3 * s, 2.6), squeeze=False)
    for f in range(s):
        ax = axes[0, f]
        ax.imshow(_bev_image(bev_classes(occ[f])), extent=ext, interpolation="nearest", alpha=0.6)
        col = valid[f].any(-1)
        ii, jj = np.nonzero(col)
        if len(ii):
            kk = np.argmax(valid[f][ii, jj], axis=-1)
            fx, fy = flow[f, 0, ii, jj, kk], flow[f, 1, ii, jj, kk]
            x = lo[0] + (ii + 0.5) * fv
            y = lo[1] + (jj + 0.5) * fv
            ax.quiver(y, x, fy * fv, fx * fv, angles="xy", scale_units="xy", scale=1, width=0.006,
                      color="tab:blue")
        ax.set_title(f"flow t{f - (t - 1):+d}", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.suptitle("backward-centripetal flow (arrow to the previous instance centre)", fontsize=8)
    save(fig, "flow")

    # overlay: label voxel centres of frame k projected into the observed frame-k cameras
    k_mat = _np(sample["intrinsics"]).astype(np.float64)
    c2e = _np(sample["cam_to_ego"]).astype(np.float64)
    to_frame = present_to_frames(_np(sample["ego_motion"]), t)
    voxel = cfg.grid.label_voxel

    def centres(f, cls):
        idx = np.argwhere(occ[f] == cls)
        return lo + (idx + 0.5) * voxel

    pts = {f: (centres(f, 1), centres(f, 2)) for f in range(t)}

    def draw(ax, i, j):
        for cls, (color, size) in ((2, ("0.3", 0.5)), (1, ("red", 1.5))):
            p = pts[i][cls - 1]
            if not len(p):
                continue
            pe = p @ to_frame[i][:3, :3].T + to_frame[i][:3, 3]
            u, v, ok = project_points(pe, k_mat[i, j], c2e[i, j], (h, w))
            ax.scatter(u[ok] - 0.5, v[ok] - 0.5, s=size, c=color, linewidths=0, alpha=0.7)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)

    mosaic(imgs, "overlay", overlay=draw)
    return written
