"""Sparse depth targets of the camera images from the key frames' LiDAR sweeps.

The target at a network pixel is the camera-z distance (m) of the nearest LiDAR point of that key
frame's sweep (``info["lidar_path"]``, float32 rows of :data:`LIDAR_COLUMNS`) landing in it
(``img_aug @ K @ inv(cam_to_ego)``, pixel (i, j) covers [j, j+1) x [i, i+1)), 0 where no point
lands; points nearer than ``min_depth`` are dropped.  ``occprophet data prepare --depth`` stores the
same targets per key frame at the original image resolution (``<root>/depth/<lidar_token>.npz``);
the reader maps those through ``img_aug`` (:func:`prepared_depth_image`) instead of projecting the
sweep when the file exists.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .layout import Cam4DOccDataError, load_npz, missing

#: float32 values per point of a LiDAR sweep file: x, y, z (LiDAR frame, m), intensity, ring index
#: (nuScenes ``.pcd.bin``; Lyft's nuScenes-format ``.bin`` has the same 5 columns)
LIDAR_COLUMNS = 5
#: depth targets: LiDAR points nearer than this along the camera's optical axis (m) are dropped
MIN_DEPTH = 0.1
DEPTH_MODES = {"auto": None, "on": True, "off": False}  # cfg.data.depth_targets -> ``depth=``

def read_lidar_points(path: str | os.PathLike, columns: int = LIDAR_COLUMNS) -> np.ndarray:
    """(P, columns) float32 rows of one LiDAR sweep file (little-endian float32, row-major)."""
    path = Path(path)
    if not path.is_file():
        raise missing(path, "LiDAR sweep file")
    size = path.stat().st_size
    if size % (4 * columns):
        raise Cam4DOccDataError(path, f"LiDAR file of {size} bytes is not a whole number of points of "
                                      f"{columns} float32 ({4 * columns} bytes): truncated, or not "
                                      f"{columns} columns")
    try:
        raw = np.fromfile(path, dtype="<f4")
    except (OSError, ValueError) as err:
        raise Cam4DOccDataError(path, f"cannot read LiDAR file ({type(err).__name__}: {err})") from err
    if raw.size * 4 != size:  # changed while we read it
        raise Cam4DOccDataError(path, f"read {raw.size * 4} of {size} bytes of the LiDAR file")
    return raw.reshape(-1, columns)


def project_depth(points: np.ndarray, cam_to_lidar: np.ndarray, intrinsic: np.ndarray,
                  img_aug: np.ndarray, image_hw: tuple[int, int],
                  min_depth: float = MIN_DEPTH) -> np.ndarray:
    """Sparse depth image of LiDAR-frame points seen by one camera: (H, W) float32, 0 = no point.

    ``points`` (P, >=3) x, y, z in the LiDAR frame; ``cam_to_lidar`` 4x4 (``sensor_to_lidar``);
    ``intrinsic`` the original image's K; ``img_aug`` 3x3 original pixel -> network pixel;
    ``image_hw`` the network image size.  A point at camera coordinates (x, y, z), z > ``min_depth``,
    lands in network pixel ``(floor(v), floor(u))`` with ``(u, v, 1) ~ img_aug @ K @ (x, y, z)``
    (the continuous-pixel convention of ``transforms.py``); each pixel keeps its smallest z.
    """
    h, w = (int(v) for v in image_hw)
    out = np.zeros((h, w), np.float32)
    xyz = np.asarray(points)[:, :3].astype(np.float64)
    if not len(xyz):
        return out
    lidar_to_cam = np.linalg.inv(np.asarray(cam_to_lidar, np.float64))
    cam = xyz @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
    z = cam[:, 2]
    front = z > min_depth  # also drops NaN rows
    cam, z = cam[front], z[front]
    uvw = cam @ (np.asarray(img_aug, np.float64) @ np.asarray(intrinsic, np.float64)).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)  # False for NaN / inf
    u, v, z = u[inside], v[inside], z[inside]
    if not len(z):
        return out
    pixel = np.floor(v).astype(np.int64) * w + np.floor(u).astype(np.int64)
    order = np.lexsort((z, pixel))  # by pixel, nearest first
    pixel, z = pixel[order], z[order]
    first = np.ones(len(pixel), bool)
    first[1:] = pixel[1:] != pixel[:-1]
    out.reshape(-1)[pixel[first]] = z[first]
    return out



def read_prepared_depth(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{camera: (K, 3) float32 (row, col, depth_m)}`` of one ``data prepare --depth`` file
    (``<root>/depth/<lidar_token>.npz``, rows at the original image resolution)."""
    cams = load_npz(path, "prepared depth file")
    for name, rows in cams.items():
        if rows.ndim != 2 or rows.shape[1] != 3:
            raise Cam4DOccDataError(path, f"{name}: rows of shape {rows.shape}, expected (K, 3) (row, col, depth)")
    return cams


def prepared_depth_image(rows: np.ndarray, img_aug: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """Sparse depth image (H, W) float32 of one camera from its prepared original-pixel rows.

    The centre ``(col + 0.5, row + 0.5)`` of each original pixel goes through ``img_aug`` to network
    pixel ``(floor(v), floor(u))``; each pixel keeps its smallest depth.  This equals
    :func:`project_depth` of the sweep whenever ``img_aug`` maps every original pixel into a single
    network pixel (no resize, or shrinking by 1/n with a whole-pixel crop, as nuScenes' test-time
    1600x900 -> 800x450 -> bottom 448 rows); otherwise (enlarging, or a fractional train-time
    scale) some pixels differ: a point may land in a neighbouring network pixel, or a nearer point
    of a shared original pixel hide it, as the file keeps only the nearest point of each original
    pixel, not where in it that point fell.
    """
    h, w = (int(v) for v in image_hw)
    out = np.zeros((h, w), np.float32)
    rows = np.asarray(rows, np.float64).reshape(-1, 3)
    if not len(rows):
        return out
    aug = np.asarray(img_aug, np.float64)
    uvw = np.stack([rows[:, 1] + 0.5, rows[:, 0] + 0.5, np.ones(len(rows))], 1) @ aug.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z = u[inside], v[inside], rows[inside, 2].astype(np.float32)
    pixel = np.floor(v).astype(np.int64) * w + np.floor(u).astype(np.int64)
    nearest = np.full(h * w, np.inf, np.float32)
    np.minimum.at(nearest, pixel, z)
    hit = np.isfinite(nearest)
    out.reshape(-1)[hit] = nearest[hit]
    return out
