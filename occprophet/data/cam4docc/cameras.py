"""The camera inputs of a window's observed frames: images, intrinsics, extrinsics, img_aug, depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ...config import Config
from ..transforms import ImageAug, normalise_into, resize_crop
from .depth import MIN_DEPTH, prepared_depth_image, project_depth, read_lidar_points, read_prepared_depth
from .layout import Cam4DOccDataError, DatasetFiles, missing, sensor_to_lidar

#: OpenCV >= 4.10 decodes straight to RGB (the same pixels as BGR + cvtColor, one pass less)
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a camera image; errors name the file."""
    if not path.is_file():
        raise missing(path, "camera image")
    image = cv2.imread(str(path), _IMREAD_RGB or cv2.IMREAD_COLOR)
    if image is None:
        raise Cam4DOccDataError(path, "cannot decode camera image (corrupt or not an image)")
    return image if _IMREAD_RGB else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def prepared_depth_file(files: DatasetFiles, info: dict, min_depth: float) -> Path | None:
    """The ``data prepare --depth`` file of a key frame when it exists and holds the targets for
    ``min_depth`` (prepare keeps camera z > ``MIN_DEPTH``), else None: project the LiDAR sweep."""
    path = files.prepared_depth(info)
    return path if min_depth == MIN_DEPTH and path.is_file() else None


def has_depth_source(files: DatasetFiles, info: dict, min_depth: float) -> bool:
    """Whether a key frame's depth targets can be made: a prepared depth file or a LiDAR sweep."""
    return prepared_depth_file(files, info, min_depth) is not None or (
        "lidar_path" in info and files.lidar(info).is_file())


def read_cameras(cfg: Config, files: DatasetFiles, infos: list[dict], aug: ImageAug, *,
                 with_depth: bool = False, lidar_columns: int, min_depth: float):
    """Images, K, cam -> LiDAR, img_aug of the observed frames ``infos`` (the cameras of
    ``cfg.cameras``, augmentation ``aug``), and the (T, N, H, W) depth targets when ``with_depth``
    (else None)."""
    names = cfg.cameras.names
    h, w = cfg.cameras.image_size
    t, n = len(infos), len(names)
    images = torch.empty((t, n, 3, h, w), dtype=torch.float32)
    intr = np.zeros((t, n, 3, 3), np.float32)
    ext = np.zeros((t, n, 4, 4), np.float32)
    post = np.zeros((t, n, 3, 3), np.float32)
    depth = np.zeros((t, n, h, w), np.float32) if with_depth else None
    for ti, info in enumerate(infos):
        # one read per frame, shared by the cameras: the prepared targets, else the sweep (the key
        # frame's LIDAR_TOP one; the cameras fire tens of ms apart from it, and the ego moves
        # meanwhile; ignored, as BEVDepth does)
        prepared_path = prepared_depth_file(files, info, min_depth) if with_depth else None
        prepared = read_prepared_depth(prepared_path) if prepared_path else None
        points = read_lidar_points(files.lidar(info), lidar_columns) if with_depth and not prepared_path else None
        for ci, name in enumerate(names):
            if name not in info["cams"]:
                raise Cam4DOccDataError(files.info_path, f"info {info['token']!r} has no camera {name!r} "
                                                         f"(has {sorted(info['cams'])})")
            cam = info["cams"][name]
            rgb = read_image(files.image(cam))
            op = resize_crop(rgb.shape[:2], (h, w), aug)
            normalise_into(images[ti, ci], op.apply(rgb))
            post[ti, ci] = op.matrix
            k = np.asarray(cam["cam_intrinsic"], np.float64)
            if k.shape != (3, 3):
                raise Cam4DOccDataError(files.info_path, f"{name} cam_intrinsic of shape {k.shape}, "
                                                         f"expected (3, 3)")
            intr[ti, ci] = k
            ext[ti, ci] = sensor_to_lidar(cam)
            if prepared is not None:
                if name not in prepared:
                    raise Cam4DOccDataError(prepared_path, f"no depth targets for camera {name!r} "
                                                           f"(has {sorted(prepared)})")
                depth[ti, ci] = prepared_depth_image(prepared[name], op.matrix, (h, w))
            elif points is not None:
                depth[ti, ci] = project_depth(points, sensor_to_lidar(cam), k, op.matrix, (h, w), min_depth)
    return images, torch.from_numpy(intr), torch.from_numpy(ext), torch.from_numpy(post), depth
