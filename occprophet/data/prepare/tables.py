"""The nuScenes devkit JSON tables, read directly (json + numpy), into info dicts and boxes.

Why not the devkit: nuscenes-devkit 1.2.0 pins ``numpy<2`` (and Shapely 2.0.x), which our stack
(numpy 2.x) cannot take; the tables are plain JSON, and the few relations the preparation needs
(sample -> key-frame sample_data per channel -> calibrated_sensor / ego_pose, sample ->
annotations -> instance -> category) are indexed here the way the devkit indexes them, in
particular ``sample['anns']`` in ``sample_annotation.json`` file order (that order decides the
per-window instance ids, as it does upstream).

Lyft's nuScenes-shaped release reads the same way (tables in ``<root>/train_data``; no
``visibility_token`` on its annotations).

Per key frame, :meth:`Tables.frame` gives the OpenOccupancy info (reference §1.2, the mmdet3d
``create_data`` fields plus ``lidar_token`` / ``lidarseg``) and the frame's annotation boxes.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from ..cam4docc.layout import rigid

REQUIRED = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
            "sample_annotation", "instance", "category")
OPTIONAL = ("lidarseg",)
LIDAR_CHANNEL = "LIDAR_TOP"
MAX_SWEEPS = 10  # mmdet3d create_data default
CAN_BUS_ZEROS = 18  # mmdet3d fills can_bus with 18 zeros when the CAN-bus expansion is absent


class PrepareDataError(ValueError):
    """Bad or inconsistent raw data; the message names the table, key or token."""


class Tables:
    """The tables of one nuScenes-format version directory, indexed by token."""

    def __init__(self, root: str | os.PathLike, version: str):
        """Load ``<root>/<version>/*.json``; a missing required table names its path."""
        self.root = Path(root)
        self.version = version
        self.table_dir = self.root / version
        if not self.table_dir.is_dir():
            raise FileNotFoundError(2, f"nuScenes table directory for version {version!r} not found "
                                       f"(expected <root>/{version}/*.json)", str(self.table_dir))
        self.rows: dict[str, list[dict]] = {}
        for name in REQUIRED:
            self.rows[name] = self._load(name, required=True)
        for name in OPTIONAL:
            self.rows[name] = self._load(name, required=False)
        self.by_token = {name: {r["token"]: r for r in rows} for name, rows in self.rows.items()}
        self._matrices: dict[str, np.ndarray] = {}  # 4x4 of an ego_pose / calibrated_sensor token
        self._index()

    def _load(self, name: str, required: bool) -> list[dict]:
        """One ``<name>.json`` table (a list of records with a ``token``)."""
        path = self.table_dir / f"{name}.json"
        if not path.is_file():
            if required:
                raise FileNotFoundError(2, f"nuScenes table {name!r} not found", str(path))
            return []
        try:
            rows = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise PrepareDataError(f"{path}: not a JSON table ({err})") from err
        if not isinstance(rows, list) or any(not isinstance(r, dict) or "token" not in r for r in rows):
            raise PrepareDataError(f"{path}: expected a list of records, each with a 'token'")
        return rows

    def _index(self) -> None:
        """Reverse indexes: key-frame sample_data per (sample, channel), annotations per sample."""
        self.key_data: dict[str, dict[str, dict]] = defaultdict(dict)  # sample -> channel -> sample_data
        self.camera_channels: set[str] = set()
        for sd in self.rows["sample_data"]:
            if sd.get("is_key_frame"):
                sensor = self.sensor_of(sd)
                self.key_data[sd["sample_token"]][sensor["channel"]] = sd
                if sensor.get("modality") == "camera":
                    self.camera_channels.add(sensor["channel"])
        self.anns: dict[str, list[dict]] = defaultdict(list)
        for ann in self.rows["sample_annotation"]:
            self.anns[ann["sample_token"]].append(ann)  # file order, as the devkit's sample['anns']

    # ---------------------------------------------------------------------------- look-ups

    def get(self, table: str, token: str, referrer: str) -> dict:
        """The record ``token`` of ``table``; a clear error names the table, token and referrer."""
        record = self.by_token[table].get(token)
        if record is None:
            raise PrepareDataError(f"{self.table_dir / (table + '.json')}: no record with token "
                                   f"{token!r} (referenced by {referrer})")
        return record

    def field(self, record: dict, key: str, table: str):
        """``record[key]`` or an error naming the table, record and key."""
        if key not in record:
            raise PrepareDataError(f"{self.table_dir / (table + '.json')}: record "
                                   f"{record.get('token')!r} lacks key {key!r}")
        return record[key]

    def sensor_of(self, sd: dict) -> dict:
        """The sensor record (channel, modality) of a sample_data record."""
        cs = self.get("calibrated_sensor", self.field(sd, "calibrated_sensor_token", "sample_data"),
                      f"sample_data {sd['token']}")
        return self.get("sensor", self.field(cs, "sensor_token", "calibrated_sensor"),
                        f"calibrated_sensor {cs['token']}")

    def scene_names(self) -> list[str]:
        """Scene names in table order (the order Lyft's split indices refer to)."""
        return [self.field(s, "name", "scene") for s in self.rows["scene"]]

    def scene_samples(self, scene: dict) -> list[dict]:
        """The key frames of a scene, following ``first_sample_token`` -> ``next``."""
        out, token, seen = [], self.field(scene, "first_sample_token", "scene"), set()
        while token:
            if token in seen:
                raise PrepareDataError(f"sample.json: the 'next' chain of scene {scene['name']!r} loops "
                                       f"at sample {token!r}")
            seen.add(token)
            sample = self.get("sample", token, f"scene {scene['name']} / sample chain")
            if sample.get("scene_token") != scene["token"]:
                raise PrepareDataError(f"sample.json: sample {token!r} in the chain of scene "
                                       f"{scene['name']!r} has scene_token {sample.get('scene_token')!r}")
            out.append(sample)
            token = sample.get("next", "")
        return out

    # ---------------------------------------------------------------------------- frames

    def frame(self, sample: dict) -> dict:
        """``{"info": OpenOccupancy info, "boxes": [box dicts]}`` of one key frame."""
        return {"info": self.info(sample), "boxes": self.boxes(sample)}

    def _pose(self, sd: dict) -> tuple[dict, dict]:
        """(calibrated_sensor, ego_pose) records of a sample_data record."""
        where = f"sample_data {sd['token']}"
        cs = self.get("calibrated_sensor", self.field(sd, "calibrated_sensor_token", "sample_data"), where)
        pose = self.get("ego_pose", self.field(sd, "ego_pose_token", "sample_data"), where)
        return cs, pose

    def _matrix(self, record: dict) -> np.ndarray:
        """4x4 of a pose record (rotation, translation), cached by token (many sensors share one)."""
        m = self._matrices.get(record["token"])
        if m is None:
            m = self._matrices[record["token"]] = rigid(record["rotation"], record["translation"])
        return m

    def info(self, sample: dict) -> dict:
        """The OpenOccupancy / mmdet3d info dict of a key frame (fields of reference §1.2)."""
        data = self.key_data.get(sample["token"], {})
        lidar = data.get(LIDAR_CHANNEL)
        if lidar is None:
            raise PrepareDataError(f"{self.table_dir / 'sample_data.json'}: sample {sample['token']!r} has "
                                   f"no key-frame {LIDAR_CHANNEL} sample_data")
        cs, pose = self._pose(lidar)
        to_lidar = _rigid_inverse(self._matrix(pose) @ self._matrix(cs))  # global -> key-frame LiDAR
        info = {
            "token": sample["token"],
            "timestamp": int(self.field(sample, "timestamp", "sample")),
            "scene_token": sample["scene_token"],
            "prev": sample.get("prev", ""),
            "next": sample.get("next", ""),
            "lidar_token": lidar["token"],
            "lidar_path": self._path(lidar),
            "lidar2ego_translation": list(cs["translation"]),
            "lidar2ego_rotation": list(cs["rotation"]),
            "ego2global_translation": list(pose["translation"]),
            "ego2global_rotation": list(pose["rotation"]),
            "can_bus": np.zeros(CAN_BUS_ZEROS),
            "lidarseg": self._lidarseg(lidar["token"]),
            "sweeps": self._sweeps(lidar, to_lidar),
            "cams": {},
        }
        for channel in sorted(set(data) & self.camera_channels):
            sd = data[channel]
            cam = self._sensor_entry(sd, to_lidar)
            cs_cam = self._pose(sd)[0]
            cam["cam_intrinsic"] = np.asarray(self.field(cs_cam, "camera_intrinsic", "calibrated_sensor"),
                                              np.float64)
            if cam["cam_intrinsic"].shape != (3, 3):
                raise PrepareDataError(f"calibrated_sensor.json: {cs_cam['token']!r} camera_intrinsic of "
                                       f"shape {cam['cam_intrinsic'].shape}, expected 3x3")
            cam["width"], cam["height"] = int(sd.get("width", 0)), int(sd.get("height", 0))
            info["cams"][channel] = cam
        return dict(sorted(info.items()))

    def _path(self, sd: dict) -> str:
        """``<root>/<filename>`` (the reader keeps only the last components)."""
        return f"{self.root}/{self.field(sd, 'filename', 'sample_data')}"

    def _lidarseg(self, lidar_token: str) -> str | None:
        """``lidarseg`` filename of a LiDAR key frame, when the table exists."""
        record = self.by_token["lidarseg"].get(lidar_token)
        return None if record is None else f"{self.root}/{record['filename']}"

    def _sensor_entry(self, sd: dict, global_to_lidar: np.ndarray) -> dict:
        """mmdet3d ``obtain_sensor2top``: the sensor's poses and its sensor -> key-frame-LiDAR transform."""
        cs, pose = self._pose(sd)
        to_lidar = global_to_lidar @ self._matrix(pose) @ self._matrix(cs)
        return {
            "data_path": self._path(sd), "type": self.sensor_of(sd)["channel"], "sample_data_token": sd["token"],
            "timestamp": int(sd.get("timestamp", 0)),
            "sensor2ego_translation": list(cs["translation"]), "sensor2ego_rotation": list(cs["rotation"]),
            "ego2global_translation": list(pose["translation"]), "ego2global_rotation": list(pose["rotation"]),
            "sensor2lidar_rotation": to_lidar[:3, :3].copy(), "sensor2lidar_translation": to_lidar[:3, 3].copy(),
        }

    def _sweeps(self, lidar: dict, global_to_lidar: np.ndarray) -> list[dict]:
        """Up to ``MAX_SWEEPS`` earlier LiDAR sample_data (mmdet3d follows ``prev``, key frames included)."""
        sweeps, sd = [], lidar
        while len(sweeps) < MAX_SWEEPS and sd.get("prev"):
            sd = self.by_token["sample_data"].get(sd["prev"])
            if sd is None:
                break  # a sweep chain cut short (e.g. a subset without sweeps) only ends the list
            sweeps.append(self._sensor_entry(sd, global_to_lidar))
        return sweeps

    def boxes(self, sample: dict) -> list[dict]:
        """The annotations of a key frame in file order, with their category name resolved."""
        out = []
        for ann in self.anns.get(sample["token"], []):
            where = f"sample_annotation {ann['token']}"
            inst = self.get("instance", self.field(ann, "instance_token", "sample_annotation"), where)
            cat = self.get("category", self.field(inst, "category_token", "instance"), f"instance {inst['token']}")
            box = {"instance_token": ann["instance_token"], "category_name": cat["name"],
                   "visibility_token": str(ann.get("visibility_token", "")),
                   "translation": [float(v) for v in self.field(ann, "translation", "sample_annotation")],
                   "size": [float(v) for v in self.field(ann, "size", "sample_annotation")],
                   "rotation": [float(v) for v in self.field(ann, "rotation", "sample_annotation")]}
            if len(box["translation"]) != 3 or len(box["size"]) != 3 or len(box["rotation"]) != 4:
                raise PrepareDataError(f"sample_annotation.json: {ann['token']!r} needs translation (3), "
                                       f"size (3) and rotation (4 wxyz) values")
            out.append(box)
        return out


def _rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: [R^T | -R^T t]."""
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out
