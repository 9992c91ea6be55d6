"""Write small datasets in the raw nuScenes table format (devkit JSON tables + files).

Used by ``tests/test_prepare.py`` (hand-made scenes) and, as a script, to make a realistic
benchmark dataset for ``occprophet data prepare``::

    python tests/raw_nuscenes.py OUT --scenes 4 --frames 40 --objects 55

(nuScenes key frames carry ~40-70 annotated objects; scenes have ~40 key frames.)  The tables
have the devkit's fields; tokens are md5 digests of readable names.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np

CAMERAS = {"CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -55.0, "CAM_FRONT_LEFT": 55.0, "CAM_BACK": 180.0,
           "CAM_BACK_LEFT": 110.0, "CAM_BACK_RIGHT": -110.0}  # yaw of the optical axis in the ego frame
IMAGE_WH = (32, 16)
INTRINSIC = [[20.0, 0.0, 16.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]
CAMERA_AT = [1.5, 0.0, 1.5]  # camera position in the ego frame
LIDAR_AT = [1.0, 0.0, 0.5]  # LiDAR position in the ego frame (no rotation)
FRAME_US = 500_000  # 2 Hz key frames


def tok(*parts) -> str:
    """A 32-hex token from readable parts."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def yaw_quat(deg: float) -> list[float]:
    """wxyz quaternion of a rotation about z."""
    h = math.radians(deg) / 2
    return [math.cos(h), 0.0, 0.0, math.sin(h)]


def camera_quat(yaw_deg: float) -> list[float]:
    """camera -> ego rotation: optical axis (cam z) along the ego direction ``yaw``, cam x right,
    cam y down (the nuScenes convention), as a wxyz quaternion."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    forward, right, down = np.array([c, s, 0.0]), np.array([s, -c, 0.0]), np.array([0.0, 0.0, -1.0])
    m = np.stack([right, down, forward], 1)  # columns: cam axes in ego coordinates
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    if w > 1e-6:
        return [w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)]
    x = math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2  # 180-degree case
    return [(m[2, 1] - m[1, 2]) / (4 * x), x, (m[0, 1] + m[1, 0]) / (4 * x), (m[0, 2] + m[2, 0]) / (4 * x)]


class RawWriter:
    """Collect scenes, then :meth:`write` the tables (and optionally images and LiDAR files)."""

    def __init__(self, root: str | Path, version: str = "v1.0-mini", lyft: bool = False):
        """Empty tables with the sensor rig (LIDAR_TOP + 6 cameras) already in; ``lyft``: Lyft's
        file layout (``images/*.jpeg``, ``lidar/*.bin``) and no visibility on annotations."""
        self.root, self.version, self.lyft = Path(root), version, lyft
        self.t = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                                  "sample_annotation", "instance", "category", "visibility", "log",
                                  "attribute", "map")}
        self.categories: dict[str, str] = {}
        self.instances: dict[str, dict] = {}
        for v, level in (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")):
            self.t["visibility"].append({"token": v, "level": level, "description": level})
        for channel in ["LIDAR_TOP", *CAMERAS]:
            modality = "lidar" if channel == "LIDAR_TOP" else "camera"
            self.t["sensor"].append({"token": tok("sensor", channel), "channel": channel, "modality": modality})
            cal = {"token": tok("cal", channel), "sensor_token": tok("sensor", channel)}
            if modality == "lidar":
                cal.update(translation=LIDAR_AT, rotation=[1.0, 0.0, 0.0, 0.0], camera_intrinsic=[])
            else:
                cal.update(translation=CAMERA_AT, rotation=camera_quat(CAMERAS[channel]), camera_intrinsic=INTRINSIC)
            self.t["calibrated_sensor"].append(cal)
        self.files: list[tuple[Path, str, object]] = []
        self.time = 1_533_151_603_000_000

    def category(self, name: str) -> str:
        """The token of a category, added on first use."""
        if name not in self.categories:
            self.categories[name] = tok("category", name)
            self.t["category"].append({"token": self.categories[name], "name": name, "description": ""})
        return self.categories[name]

    def add_scene(self, name: str, poses: list[tuple[list[float], list[float]]], boxes: list[list[dict]],
                  images: bool = False, lidar: dict | None = None) -> list[str]:
        """A scene of ``len(poses)`` key frames; ``poses[f]`` = ego (translation, wxyz rotation) in
        the world, ``boxes[f]`` = that frame's boxes in table order, each ``{"id", "category",
        "visibility", "translation", "size" (w l h), "rotation"}`` in global coordinates;
        ``lidar[f]`` = (P, 5) float32 points of that key frame.  Returns the sample tokens."""
        samples = [tok(name, "sample", f) for f in range(len(poses))]
        log = tok("log", name)
        self.t["log"].append({"token": log, "logfile": name, "vehicle": "v", "date_captured": "2018-08-01",
                              "location": "boston-seaport"})
        self.t["scene"].append({"token": tok("scene", name), "log_token": log, "nbr_samples": len(poses),
                                "first_sample_token": samples[0], "last_sample_token": samples[-1],
                                "name": name, "description": ""})
        for f, ((trans, rot), frame_boxes) in enumerate(zip(poses, boxes)):
            stamp = self.time + f * FRAME_US
            self.t["sample"].append({"token": samples[f], "timestamp": stamp, "scene_token": tok("scene", name),
                                     "prev": samples[f - 1] if f else "",
                                     "next": samples[f + 1] if f + 1 < len(poses) else ""})
            for channel in ["LIDAR_TOP", *CAMERAS]:
                sd = tok(name, channel, f)
                self.t["ego_pose"].append({"token": sd, "timestamp": stamp, "translation": list(trans),
                                           "rotation": list(rot)})
                ext = "pcd.bin" if channel == "LIDAR_TOP" else "jpg"
                filename = f"samples/{channel}/{name}__{channel}__{stamp}.{ext}"
                if self.lyft:
                    ext = "bin" if channel == "LIDAR_TOP" else "jpeg"
                    filename = f"{'lidar' if ext == 'bin' else 'images'}/{name}_{channel}_{stamp}.{ext}"
                w, h = IMAGE_WH if channel != "LIDAR_TOP" else (0, 0)
                self.t["sample_data"].append({
                    "token": sd, "sample_token": samples[f], "ego_pose_token": sd,
                    "calibrated_sensor_token": tok("cal", channel), "timestamp": stamp, "fileformat": ext,
                    "is_key_frame": True, "height": h, "width": w, "filename": filename,
                    "prev": tok(name, channel, f - 1) if f else "",
                    "next": tok(name, channel, f + 1) if f + 1 < len(poses) else ""})
                if ext in ("jpg", "jpeg") and images:
                    self.files.append((self.root / filename, "jpg", (f, channel)))
                if ext in ("pcd.bin", "bin") and lidar is not None:
                    self.files.append((self.root / filename, "bin", lidar[f]))
            for box in frame_boxes:
                inst = tok(name, "instance", box["id"])
                if inst not in self.instances:
                    self.instances[inst] = {"token": inst, "category_token": self.category(box["category"]),
                                            "nbr_annotations": 0, "first_annotation_token": "",
                                            "last_annotation_token": ""}
                    self.t["instance"].append(self.instances[inst])
                self.instances[inst]["nbr_annotations"] += 1
                ann = {"token": tok(name, "ann", box["id"], f), "sample_token": samples[f], "instance_token": inst,
                       "visibility_token": box.get("visibility", "4"), "attribute_tokens": [],
                       "translation": list(box["translation"]), "size": list(box["size"]),
                       "rotation": list(box["rotation"]), "prev": "", "next": "", "num_lidar_pts": 10,
                       "num_radar_pts": 0}
                if self.lyft:
                    del ann["visibility_token"]
                self.t["sample_annotation"].append(ann)
        self.time += len(poses) * FRAME_US + 100_000_000
        return samples

    def write(self) -> Path:
        """Write the tables and the collected files; returns the root."""
        self.t["map"] = [{"token": tok("map"), "log_tokens": [r["token"] for r in self.t["log"]],
                          "category": "semantic_prior", "filename": ""}]
        table_dir = self.root / self.version
        table_dir.mkdir(parents=True, exist_ok=True)
        for name, rows in self.t.items():
            (table_dir / f"{name}.json").write_text(json.dumps(rows))
        for path, kind, payload in self.files:
            path.parent.mkdir(parents=True, exist_ok=True)
            if kind == "bin":
                np.asarray(payload, "<f4").tofile(path)
            else:
                f, channel = payload
                img = np.full((IMAGE_WH[1], IMAGE_WH[0], 3), 40 + 20 * f, np.uint8)
                img[:, :, 1] = 10 * list(CAMERAS).index(channel)
                ok, data = cv2.imencode(".jpg", img)
                path.write_bytes(data.tobytes())
        return self.root


def realistic(root: str | Path, scenes: int = 4, frames: int = 40, objects: int = 55, seed: int = 0,
              version: str = "v1.0-mini") -> Path:
    """A benchmark dataset: ego driving ~5 m/s, ``objects`` boxes per key frame (nuScenes mix of
    cars, pedestrians, trucks, barriers, cones) moving or parked, within ~60 m."""
    rng = np.random.default_rng(seed)
    names = ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
             "scene-1100", "scene-0103", "scene-0916"]
    kinds = [("vehicle.car", (1.9, 4.6, 1.7), 0.45), ("human.pedestrian.adult", (0.7, 0.7, 1.8), 0.2),
             ("vehicle.truck", (2.5, 7.0, 3.0), 0.08), ("movable_object.barrier", (2.0, 0.5, 1.0), 0.15),
             ("movable_object.trafficcone", (0.4, 0.4, 1.0), 0.12)]
    writer = RawWriter(root, version)
    for s in range(scenes):
        yaw0 = rng.uniform(-180, 180)
        heading = np.array([math.cos(math.radians(yaw0)), math.sin(math.radians(yaw0)), 0.0])
        start = rng.uniform(-500, 500, 3) * [1, 1, 0]
        poses = [((start + heading * 2.5 * f).tolist(), yaw_quat(yaw0)) for f in range(frames)]
        objs = []
        for i in range(objects):
            k = rng.choice(len(kinds), p=[p for *_, p in kinds])
            cat, size, _ = kinds[k]
            pos = start + np.r_[rng.uniform(-45, 45, 2), rng.uniform(-1.5, 0.5)]
            speed = 0.0 if cat.startswith("movable") or rng.random() < 0.4 else rng.uniform(0.3, 6.0)
            yaw = yaw0 + rng.choice([0.0, 180.0, 90.0, -90.0], p=[.4, .4, .1, .1]) + rng.normal(0, 5)  # road-aligned
            vel = speed * np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw)), 0.0]) / 2
            objs.append((i, cat, size, pos, vel, yaw, str(rng.choice(["1", "2", "3", "4"], p=[.15, .15, .2, .5]))))
        boxes = [[{"id": i, "category": cat, "visibility": vis, "translation": (pos + vel * f).tolist(),
                   "size": list(size), "rotation": yaw_quat(yaw)} for i, cat, size, pos, vel, yaw, vis in objs]
                 for f in range(frames)]
        lidar = [np.c_[rng.uniform(-40, 40, (30000, 2)), rng.uniform(-2, 2, (30000, 1)),
                       np.zeros((30000, 2))].astype(np.float32) for _ in range(frames)]
        writer.add_scene(names[s % len(names)] if s < len(names) else f"scene-{2000 + s}", poses, boxes, lidar=lidar)
    return writer.write()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--objects", type=int, default=55)
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    print(realistic(a.out, a.scenes, a.frames, a.objects, a.seed))
