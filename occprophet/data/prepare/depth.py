"""Sparse per-camera depth targets of a key frame from its LiDAR sweep (``--depth``).

For each camera of the info, the key frame's LIDAR_TOP points (``info["lidar_path"]``, float32
rows of ``LIDAR_COLUMNS``) are projected into that camera's **original** image with the same rule
as the reader's on-the-fly targets (``cam4docc.project_depth`` with ``img_aug`` = identity: the
nearest point per pixel, camera z > ``MIN_DEPTH``).  Stored once per key frame, not per window:
``<out>/depth/<lidar_token>.npz``, one member per camera, ``(K, 3)`` float32 rows
``(row, col, depth_m)`` sorted by pixel.  Network-size targets follow from these by the image
transform (a pixel (row, col) maps through ``img_aug``), so no augmentation is baked in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cam4docc.depth import LIDAR_COLUMNS, MIN_DEPTH, project_depth, read_lidar_points
from ..cam4docc.layout import sensor_to_lidar
from ..npz import save_npz
from .tables import PrepareDataError


def lidar_file(info: dict, root: Path, components: int) -> Path:
    """The key frame's LiDAR file under ``root`` (its last ``components`` path parts)."""
    parts = Path(str(info["lidar_path"]).replace("\\", "/")).parts
    return root.joinpath(*parts[-components:])


def depth_targets(info: dict, points: np.ndarray, min_depth: float = MIN_DEPTH) -> dict[str, np.ndarray]:
    """``{camera: (K, 3) float32 (row, col, depth)}`` of one key frame."""
    out = {}
    for name, cam in sorted(info["cams"].items()):
        h, w = int(cam.get("height", 0)), int(cam.get("width", 0))
        if h <= 0 or w <= 0:
            raise PrepareDataError(f"sample_data {cam['sample_data_token']!r} ({name}) has no image "
                                   f"width/height; depth targets need the image size")
        image = project_depth(points, sensor_to_lidar(cam), np.asarray(cam["cam_intrinsic"]), np.eye(3),
                              (h, w), min_depth)
        rows, cols = np.nonzero(image)
        out[name] = np.stack([rows, cols, image[rows, cols]], 1).astype(np.float32)
    return out


def write_depth(info: dict, root: Path, components: int, out_dir: Path) -> int:
    """Write one key frame's depth file (skipped when complete); returns bytes written (0 if kept)."""
    path = out_dir / f"{info['lidar_token']}.npz"
    if path.is_file():
        return 0
    points = read_lidar_points(lidar_file(info, root, components), LIDAR_COLUMNS)
    return save_npz(path, depth_targets(info, points), compress=True)
