"""A nuScenes-like surround rig: where the six cameras sit and what they see.

Ego frame convention (as the LiDAR frame of nuScenes): x forward, y left, z up, metres; the
origin is ``lidar_height`` above the ground.  Cameras use the OpenCV convention (x right,
y down, z forward).  Values are rounded from the nuScenes calibration: front and side cameras
have ~64 deg horizontal field of view (fx = 1266 px at 1600 px width), the rear one ~90 deg.
"""

from __future__ import annotations

import math

import numpy as np

#: name -> (yaw deg, x m, y m, horizontal fov deg); same order as CameraConfig.names
NUSCENES_LIKE_RIG: dict[str, tuple[float, float, float, float]] = {
    "CAM_FRONT_LEFT": (55.0, 1.5, 0.5, 64.5),
    "CAM_FRONT": (0.0, 1.7, 0.0, 64.5),
    "CAM_FRONT_RIGHT": (-55.0, 1.5, -0.5, 64.5),
    "CAM_BACK_LEFT": (110.0, 1.0, 0.5, 64.5),
    "CAM_BACK": (180.0, 0.0, 0.0, 89.3),
    "CAM_BACK_RIGHT": (-110.0, 1.0, -0.5, 64.5),
}
LIDAR_HEIGHT = 1.84  # metres above ground of the ego-frame origin
CAMERA_HEIGHT = 1.54  # metres above ground


def cam_to_ego(yaw_deg: float, x: float, y: float, z: float) -> np.ndarray:
    """4x4 camera -> ego transform of a level camera looking along ``yaw`` (0 = ego forward)."""
    yaw = math.radians(yaw_deg)
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    m = np.eye(4)
    m[:3, :3] = np.stack([right, down, forward], axis=1)
    m[:3, 3] = (x, y, z)
    return m


def intrinsics(hfov_deg: float, image_size: tuple[int, int]) -> np.ndarray:
    """3x3 pinhole matrix with square pixels and the principal point at the image centre."""
    h, w = image_size
    f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def surround_rig(names: tuple[str, ...], image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(N,3,3) intrinsics and (N,4,4) camera->ego transforms for the named cameras."""
    unknown = [n for n in names if n not in NUSCENES_LIKE_RIG]
    if unknown:
        raise ValueError(f"unknown camera names {unknown}; known: {list(NUSCENES_LIKE_RIG)}")
    ks, exts = [], []
    for name in names:
        yaw, x, y, fov = NUSCENES_LIKE_RIG[name]
        ks.append(intrinsics(fov, image_size))
        exts.append(cam_to_ego(yaw, x, y, CAMERA_HEIGHT - LIDAR_HEIGHT))
    return np.stack(ks), np.stack(exts)
