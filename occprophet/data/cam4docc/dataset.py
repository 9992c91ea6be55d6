"""Readers of the Cam4DOcc benchmark data (nuScenes, Lyft) into the batch contract.

One sample (the contract of ``data/batch.py``, without the batch dimension):

- ``images``: only the T observed frames are decoded (``cv2``, BGR -> RGB), resized/cropped
  (``transforms.py``; train augmentation when ``split == "train"``), ImageNet-normalised.
- ``intrinsics`` = ``cam_intrinsic``; ``cam_to_ego`` = ``[sensor2lidar_rotation | sensor2lidar_translation]``
  (the contract's "ego" frame is the LiDAR frame of that key frame, as in Cam4DOcc).
- ``ego_motion[k] = inv(L2E_{k+1}) inv(E2G_{k+1}) E2G_k L2E_k``; identity for the last window frame
  (the contract), or, with ``motion_beyond_window=True``, upstream's rule: the motion to the next
  key frame of the scene when there is one.
- ``occupancy`` uint8 (S, X, Y, Z) per ``cfg.data.task``:
  ``inflated-gmo`` = Cam4DOcc segmentation; ``fine-gmo`` = nuScenes-Occupancy 2-class;
  ``fine-gmo+fine-gso`` = 3-class; ``inflated-gmo+fine-gso`` = 3-class with the box (segmentation)
  voxels overwritten to GMO (OccProphet's detector).  Segmentation semantic ids 1..254 are GMO
  (the MMO ids 1..8 collapse to 1), 255 is kept as ignore.
- ``flow`` float32 (S, 3, X', Y', Z') from the Cam4DOcc flow file, 0 where ``flow_valid`` is False.
- ``depth`` (optional, ``depth=`` / ``cfg.data.depth_targets``) float32 (T, N, H, W): sparse depth
  targets for a depth-supervision loss -- the camera-z distance (m) of the nearest LiDAR point of
  that key frame's sweep (``info["lidar_path"]``, float32 rows of :data:`LIDAR_COLUMNS`) at each
  network pixel (``img_aug @ K @ inv(cam_to_ego)``, pixel (i, j) covers [j, j+1) x [i, i+1)), 0 where
  no point lands; points nearer than ``min_depth`` are dropped.  A key frame with a prepared depth
  file (``<root>/depth/<lidar_token>.npz``, ``data prepare --depth``) takes its targets from it
  instead (``depth.prepared_depth_image``).  "auto" produces it for windows whose observed frames
  all have a prepared depth or LiDAR file, "on" requires them, "off" never reads them.

Where the files are: ``layout.py``; which windows: ``windows.py``; label formats: ``labels.py``;
depth targets: ``depth.py``.

Errors name the file: missing info pickle / image / label -> ``FileNotFoundError`` (``.filename``);
bad shapes, out-of-grid coordinates, undecodable images -> :class:`Cam4DOccDataError` (a
``ValueError``).  ``on_error="skip"`` drops windows with missing files at construction and, at
load time, replaces a bad window by the next good one; both are counted in ``dataset.skipped``
and logged -- never a silent wrong sample.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ...config import Config
from ..batch import sequence_frames
from ..transforms import augmentation_rng, draw_augmentation
from .cameras import has_depth_source, prepared_depth_file, read_cameras
from .depth import DEPTH_MODES, LIDAR_COLUMNS, MIN_DEPTH
from .labels import (SEGMENTATION_TASKS, dense_labels, fine_occupancy, read_ragged_labels, read_window_labels,
                     write_compact)
from .layout import (LAYOUTS, Cam4DOccDataError, DatasetFiles, default_subdir, info_paths_of, label_key,
                     layout_of, load_split_infos)
from .windows import build_windows, first_windows, window_ego_motion

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------- the dataset

class Cam4DOccDataset(Dataset):
    """Cam4DOcc windows of nuScenes or Lyft (``cfg.data.dataset``) in the batch contract.

    Args:
        cfg: the config (grid, cameras, ``data.task``, ``data.dataset``, ``data.seed``).
        split: ``"train"`` or ``"val"`` (the info pickle ``..._{split}.pkl``).
        root: dataset root; default ``cfg.data.root``.
        label_root / occ_root / info_path: override the default locations (module docstring);
            ``info_path`` may be a list of pickles, whose infos are merged (then sorted).
        label_format: ``"auto"`` (compact if present, else ragged), ``"ragged"`` or ``"compact"``.
        augment: train-time image augmentation; default ``split == "train"``.
        on_error: ``"raise"`` (default) or ``"skip"`` (see the module docstring).
        limit: number of windows to use; default ``cfg.data.{train,val}_sequences`` (capped at the
            number of windows); 0 = all.
        motion_beyond_window: ``ego_motion[S-1]`` = motion to the next key frame of the scene
            (upstream) instead of the identity (the contract).
        dataset: ``"nuscenes"`` or ``"lyft"``; default ``cfg.data.dataset``.
        depth: the optional ``depth`` targets (module docstring): ``None`` (default) follows
            ``cfg.data.depth_targets`` -- "auto": for each window whose observed frames all have
            a prepared depth or LiDAR file, "on" (= ``True``): always, a missing file is an error (or, with
            ``on_error="skip"``, a skipped window), "off" (= ``False``): never.
        lidar_columns: float32 values per LiDAR point in the sweep files (x, y, z first).
        min_depth: depth targets keep LiDAR points with camera z above this (m).
    """

    def __init__(self, cfg: Config, split: str = "train", root: str | os.PathLike | None = None, *,
                 label_root: str | os.PathLike | None = None, occ_root: str | os.PathLike | None = None,
                 info_path: str | os.PathLike | list | None = None, label_format: str = "auto",
                 augment: bool | None = None, on_error: str = "raise", limit: int | None = None,
                 motion_beyond_window: bool = False, dataset: str | None = None,
                 depth: bool | None = None, lidar_columns: int = LIDAR_COLUMNS,
                 min_depth: float = MIN_DEPTH):
        if label_format not in ("auto", "ragged", "compact"):
            raise ValueError(f"label_format must be 'auto', 'ragged' or 'compact', got {label_format!r}")
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        root = root if root is not None else cfg.data.root
        if root is None:
            raise ValueError("Cam4DOccDataset needs a dataset root: pass root= or set data.root")
        self.cfg, self.split = cfg, split
        self.dataset_name = dataset or cfg.data.dataset
        if self.dataset_name not in LAYOUTS:
            raise ValueError(f"Cam4DOccDataset reads {' / '.join(LAYOUTS)}, not data.dataset="
                             f"{self.dataset_name!r}; set data.dataset (or pass dataset=)")
        self.layout = layout_of(self.dataset_name)
        self.root = Path(root)
        self.label_root = Path(label_root) if label_root else default_subdir(self.root, "cam4docc")
        self.occ_root = Path(occ_root) if occ_root else default_subdir(self.root, "nuScenes-Occupancy")
        self.info_paths = info_paths_of(self.root, self.layout, split, info_path)
        self.info_path = self.info_paths[0]
        self.files = DatasetFiles(self.root, self.label_root, self.occ_root, self.layout, self.info_path)
        self.label_format, self.on_error = label_format, on_error
        self.augment = (split == "train") if augment is None else bool(augment)
        self.motion_beyond_window = motion_beyond_window
        #: camera inputs (images, K, extrinsics, img_aug, depth) only for ``model.input: cameras``
        self.cameras = cfg.model.uses_cameras
        self.depth = (DEPTH_MODES[cfg.data.depth_targets] if depth is None else bool(depth)) \
            if self.cameras else False
        if int(lidar_columns) < 3:
            raise ValueError(f"lidar_columns must be >= 3 (x, y, z first), got {lidar_columns}")
        self.lidar_columns, self.min_depth = int(lidar_columns), float(min_depth)
        self.task = cfg.data.task
        self.fine = self.task != "inflated-gmo"
        if self.fine and not self.layout.fine_labels:
            raise ValueError(f"data.task={self.task!r} needs nuScenes-Occupancy labels, which do not "
                             f"exist for dataset {self.dataset_name!r}; use task 'inflated-gmo'")
        self.frames = sequence_frames(cfg)
        self.past = cfg.model.past_frames
        self.label_shape = tuple(cfg.grid.label_shape)
        self.feature_shape = tuple(cfg.grid.feature_shape)
        self.epoch = 0

        self.infos, self.metadata = load_split_infos(self.info_paths)
        windows, report = build_windows(self.infos, self.frames)
        self.skipped: dict[str, dict] = {"short_scenes": report["short_scenes"], "missing_files": {},
                                         "bad_windows": {}}
        self.scene_count, self.keyframe_count = report["scenes"], report["keyframes"]
        self.available = len(windows)
        if on_error == "skip":
            windows = [w for w in windows if self._precheck(w)]
        capacity = (cfg.data.train_sequences if split == "train" else cfg.data.val_sequences) \
            if limit is None else limit
        self.windows = first_windows(windows, capacity, f"{self.dataset_name} {split}")
        if self.skipped["short_scenes"] or self.skipped["missing_files"]:
            log.warning("%s; short scenes: %s", self.summary(), self.skipped["short_scenes"])
        else:
            log.info(self.summary())

    # ------------------------------------------------------------------ reporting / paths

    def summary(self) -> str:
        s = self.skipped
        return (f"{self.dataset_name} {self.split}: {len(self.windows)} windows used of "
                f"{self.available} ({self.keyframe_count} key frames, {self.scene_count} scenes; "
                f"K - {self.frames - 1}*scenes = {self.keyframe_count - (self.frames - 1) * self.scene_count}); "
                f"skipped: {len(s['short_scenes'])} short scenes, {len(s['missing_files'])} windows "
                f"with missing files, {len(s['bad_windows'])} bad windows")

    def __len__(self) -> int:
        return len(self.windows)

    def set_epoch(self, epoch: int) -> None:
        """Re-seed the train augmentation (call before each epoch; needs non-persistent workers)."""
        self.epoch = int(epoch)

    def image_path(self, cam: dict) -> Path:
        return self.files.image(cam)

    def lidar_path(self, info: dict) -> Path:
        return self.files.lidar(info)

    def _wants_depth(self, observed: list[dict]) -> bool:
        """Whether a window with these observed infos gets ``depth`` (auto: every frame has a source)."""
        if self.depth is not None:
            return self.depth
        return all(has_depth_source(self.files, info, self.min_depth) for info in observed)

    def label_paths(self, present: dict) -> dict[str, Path]:
        return self.files.labels(present)

    def window_infos(self, index: int) -> list[dict]:
        return [self.infos[i] for i in self.windows[index]]

    def _precheck(self, window: list[int]) -> bool:
        infos = [self.infos[i] for i in window]
        cameras = self.cfg.cameras.names if self.cameras else ()
        absent, lacking_cams = missing_inputs(self.files, infos[:self.past], cameras,
                                              self.files.label_files(infos[self.past - 1], self.label_format,
                                                                     self.task in SEGMENTATION_TASKS),
                                              self.min_depth if self.depth else None,
                                              [self.files.fine(info) for info in infos] if self.fine else [])
        if absent or lacking_cams:
            key = label_key(infos[self.past - 1])
            self.skipped["missing_files"][key] = absent[:3] + [f"camera {c} not in infos" for c in lacking_cams[:1]]
            log.warning("skipping window %s: %d missing files, e.g. %s", key, len(absent),
                        (absent or lacking_cams)[0])
            return False
        return True

    # ------------------------------------------------------------------ loading

    def __getitem__(self, index: int) -> dict:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} windows")
        if self.on_error == "raise":
            return self.load(index)
        for attempt in range(len(self)):
            i = (index + attempt) % len(self)
            try:
                return self.load(i)
            except (FileNotFoundError, Cam4DOccDataError) as err:
                key = label_key(self.window_infos(i)[self.past - 1])
                self.skipped["bad_windows"][key] = str(err)
                log.warning("skipping bad window %d (%s): %s", i, key, err)
        raise RuntimeError(f"every window of {self.info_path} failed to load; see dataset.skipped")

    def load(self, index: int) -> dict:
        """Window ``index`` as a contract sample (raises on any data problem)."""
        infos = self.window_infos(index)
        present = infos[self.past - 1]
        observed = infos[:self.past]
        occupancy, flow, flow_valid = self._labels(infos)
        sample = {
            "ego_motion": torch.from_numpy(self._ego_motion(index)),
            "occupancy": torch.from_numpy(occupancy), "flow": torch.from_numpy(flow),
            "flow_valid": torch.from_numpy(flow_valid),
            "sequence_id": label_key(present), "present_token": str(present["token"]),
            "dataset": self.dataset_name,
        }
        if self.cameras:
            images, intrinsics, cam_to_ego, img_aug, depth = self._images(
                observed, index, self._wants_depth(observed))
            sample.update(images=images, intrinsics=intrinsics, cam_to_ego=cam_to_ego, img_aug=img_aug)
            if depth is not None:
                sample["depth"] = torch.from_numpy(depth)
        return sample

    def _images(self, observed: list[dict], index: int, with_depth: bool):
        """The camera inputs (``read_cameras``) under this window's augmentation draw."""
        rng = augmentation_rng(self.cfg.data.seed, index, self.epoch) if self.augment else None
        return read_cameras(self.cfg, self.files, observed, draw_augmentation(self.augment, rng),
                            with_depth=with_depth, lidar_columns=self.lidar_columns, min_depth=self.min_depth)

    def _ego_motion(self, index: int) -> np.ndarray:
        return window_ego_motion(self.infos, self.windows[index], self.motion_beyond_window)

    def _labels(self, infos: list[dict]):
        present = infos[self.past - 1]
        labels = read_window_labels(self.label_paths(present), self.files.uses_compact(present, self.label_format),
                                    self.frames, self.label_shape, self.feature_shape,
                                    need_seg=self.task in SEGMENTATION_TASKS)
        if self.fine:
            g = self.cfg.grid
            occ = fine_occupancy([self.files.fine(info) for info in infos], infos, present,
                                 self.cfg.model.num_classes, g.lower, g.label_voxel, self.label_shape)
        else:
            occ = np.zeros((self.frames,) + self.label_shape, np.uint8)
        return dense_labels(labels, occ, self.task, self.feature_shape)


def missing_inputs(files: DatasetFiles, observed: list[dict], cameras: list[str], label_files: list[Path],
                   depth_min: float | None, fine_files: list[Path]) -> tuple[list[str], list[str]]:
    """What a window lacks on disk: (absent files and, when depth targets are required (``depth_min``
    = their min_depth, else None), infos with neither a prepared depth file nor a lidar_path;
    the cameras missing from an observed info)."""
    needed = [files.image(info["cams"][c]) for info in observed for c in cameras if c in info["cams"]]
    needed += label_files
    projected = [info for info in observed
                 if depth_min is not None and prepared_depth_file(files, info, depth_min) is None]
    needed += [files.lidar(info) for info in projected if "lidar_path" in info]
    needed += fine_files
    absent = [str(p) for p in needed if not p.is_file()]
    absent += [f"info {info['token']!r} has no lidar_path" for info in projected if "lidar_path" not in info]
    lacking_cams = [c for c in cameras for info in observed if c not in info["cams"]]
    return absent, lacking_cams


def convert_labels(cfg: Config, root: str | os.PathLike, split: str = "train", *,
                   label_root: str | os.PathLike | None = None, overwrite: bool = False) -> dict:
    """Write the compact label file next to every ragged one of ``split``; returns byte totals."""
    ds = Cam4DOccDataset(cfg, split, root, label_root=label_root, label_format="ragged", limit=0)
    totals = {"windows": 0, "ragged_bytes": 0, "compact_bytes": 0}
    for w in range(len(ds)):
        present = ds.window_infos(w)[ds.past - 1]
        paths = ds.label_paths(present)
        if paths["compact"].is_file() and not overwrite:
            continue
        labels = read_ragged_labels(paths["segmentation"], paths["flow"], ds.frames, ds.label_shape,
                                    ds.feature_shape)
        totals["compact_bytes"] += write_compact(paths["compact"], labels, ds.label_shape, ds.feature_shape)
        totals["ragged_bytes"] += paths["segmentation"].stat().st_size + paths["flow"].stat().st_size
        totals["windows"] += 1
    return totals
