"""Readers of the Cam4DOcc benchmark data (nuScenes, Lyft) into the batch contract.

On-disk layout (reference ``cam4docc_benchmark.md`` §1; ``root`` = ``cfg.data.root``)::

    <root>/nuscenes_occ_infos_{train,val}.pkl        OpenOccupancy infos (lyft: lyft_occ_infos_*.pkl)
    <root>/samples/CAM_*/<file>.jpg                  camera key frames (lyft: <root>/images/<file>.jpeg)
    <root>/samples/LIDAR_TOP/<file>.pcd.bin          LiDAR key frames, optional (lyft: <root>/lidar/<file>.bin)
    <label_root>/GMO/{segmentation,instance,flow}/<scene_token>_<lidar_token>.npz     (lyft: GMO_lyft)
    <label_root>/GMO_compact/<scene_token>_<lidar_token>.npz                    our compact format
    <occ_root>/scene_<scene_token>/occupancy/<lidar_token>.npy                  nuScenes-Occupancy

``label_root`` defaults to ``<root>/cam4docc`` or, upstream's layout, ``<root>/../cam4docc``
(the first that exists); ``occ_root`` likewise to ``<root>/nuScenes-Occupancy`` or
``<root>/../nuScenes-Occupancy``.  Label files are keyed by the **present** frame (index
``past_frames - 1``) of a window.

Windows ("sequences"): infos are sorted by ``timestamp``; a window is every run of
S = ``past_frames + future_frames`` (7) consecutive infos with the same ``scene_token``, stride 1.
So a scene of n key frames gives ``max(0, n - 6)`` windows and a dataset of K key frames in
``scenes`` scenes (all of >= 7 frames) gives ``K - 6 * scenes``: 28130 - 6*700 = 23930 (nuScenes
train), 6019 - 6*150 = 5119 (val).  Shorter scenes give none and are listed in
``dataset.skipped["short_scenes"]``.  The dataset uses the first ``cfg.data.{train,val}_sequences``
windows (upstream's ``train_capacity`` / ``test_capacity``), or all of them when there are fewer.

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
  no point lands; points nearer than ``min_depth`` are dropped.  "auto" produces it for windows
  whose observed frames all have their LiDAR file, "on" requires the files, "off" never reads them.

Fine-grained labels (OccProphet ``P:`` mappings, reference §2.4): raw class 0 (noise) -> 255,
voxel centres are moved from their key frame's LiDAR frame into the present one, floored to voxel
indices, voxels that leave the grid are **dropped** (upstream clips them onto the border faces),
then a per-voxel majority vote over the raw classes (ties -> the smallest id, noise last, like
``nb_process_label``), then the class map (applied directly, no uint8 -1 trick):
2-class ``{2,3,4,5,6,7,9,10} -> 1``, else 0; 3-class additionally ``{1,8,11,13,14,15,16} -> 2``.

Label formats: the original ragged ``np.savez`` files (object array ``arr_0`` of S arrays; loaded
with ``allow_pickle=True``, so only read files you trust) and our compact one (one pickle-free
``.npz`` per window, see :func:`write_compact`); ``label_format="auto"`` prefers the compact file.

Errors name the file: missing info pickle / image / label -> ``FileNotFoundError`` (``.filename``);
bad shapes, out-of-grid coordinates, undecodable images -> :class:`Cam4DOccDataError` (a
``ValueError``).  ``on_error="skip"`` drops windows with missing files at construction and, at
load time, replaces a bad window by the next good one; both are counted in ``dataset.skipped``
and logged -- never a silent wrong sample.
"""

from __future__ import annotations

import errno
import logging
import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..config import Config
from .batch import collate, sequence_frames
from .npz import save_npz
from .transforms import augmentation_rng, draw_augmentation, normalise_into, resize_crop

log = logging.getLogger(__name__)

COMPACT_VERSION = 1


class Cam4DOccDataError(ValueError):
    """Bad content in a data file; ``path`` names it."""

    def __init__(self, path: str | os.PathLike, message: str):
        self.path = str(path)
        super().__init__(f"{self.path}: {message}")


def missing(path: str | os.PathLike, what: str) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, f"{what} not found", str(path))


# ----------------------------------------------------------------------------------- layouts

@dataclass(frozen=True)
class Layout:
    info_file: str  # with {split}
    label_dir: str  # under label_root
    image_dir: str  # where an exporter puts images (relative to root)
    image_components: int  # how many trailing components of data_path are kept
    image_ext: str
    fine_labels: bool  # nuScenes-Occupancy exists for this dataset
    lidar_components: int  # trailing components of lidar_path kept (samples/LIDAR_TOP/<f>, lidar/<f>)

    @property
    def compact_dir(self) -> str:
        return self.label_dir + "_compact"


LAYOUTS: dict[str, Layout] = {
    "nuscenes": Layout("nuscenes_occ_infos_{split}.pkl", "GMO", "samples", 3, ".jpg", True, 3),
    "lyft": Layout("lyft_occ_infos_{split}.pkl", "GMO_lyft", "images", 2, ".jpeg", False, 2),
}

#: float32 values per point of a LiDAR sweep file: x, y, z (LiDAR frame, m), intensity, ring index
#: (nuScenes ``.pcd.bin``; Lyft's nuScenes-format ``.bin`` has the same 5 columns)
LIDAR_COLUMNS = 5
#: depth targets: LiDAR points nearer than this along the camera's optical axis (m) are dropped
MIN_DEPTH = 0.1
DEPTH_MODES = {"auto": None, "on": True, "off": False}  # cfg.data.depth_targets -> ``depth=``


def layout_of(dataset: str) -> Layout:
    if dataset not in LAYOUTS:
        raise ValueError(f"no Cam4DOcc layout for dataset {dataset!r}; allowed: {', '.join(LAYOUTS)}")
    return LAYOUTS[dataset]


def label_key(info: dict) -> str:
    """``<scene_token>_<lidar_token>``: the Cam4DOcc file name (without .npz) of a present frame."""
    return f"{info['scene_token']}_{info['lidar_token']}"


def default_subdir(root: Path, name: str) -> Path:
    """``<root>/<name>`` or ``<root>/../<name>``, whichever exists (the first when neither)."""
    for candidate in (root / name, root.parent / name):
        if candidate.is_dir():
            return candidate
    return root / name


# ---------------------------------------------------------------------------------- geometry

def quaternion_to_matrix(q: Iterable[float]) -> np.ndarray:
    """(w, x, y, z) quaternion (need not be unit) -> 3x3 float64 rotation."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(np.asarray(q, np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit (w, x, y, z), w >= 0 (Shepperd's method; float64)."""
    m = np.asarray(r, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rigid(rotation: Any, translation: Any) -> np.ndarray:
    """4x4 float64 from a wxyz quaternion or a 3x3 matrix and a translation."""
    rot = np.asarray(rotation, np.float64)
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(rot) if rot.shape == (4,) else rot.reshape(3, 3)
    m[:3, 3] = np.asarray(translation, np.float64).reshape(3)
    return m


def lidar_to_global(info: dict) -> np.ndarray:
    """``E2G @ L2E`` of one key frame (float64)."""
    return (rigid(info["ego2global_rotation"], info["ego2global_translation"])
            @ rigid(info["lidar2ego_rotation"], info["lidar2ego_translation"]))


def frame_to_frame(info_from: dict, info_to: dict) -> np.ndarray:
    """LiDAR(from) -> LiDAR(to): ``inv(L2E_to) inv(E2G_to) E2G_from L2E_from`` (float64)."""
    return np.linalg.inv(lidar_to_global(info_to)) @ lidar_to_global(info_from)


def sensor_to_lidar(cam: dict) -> np.ndarray:
    return rigid(cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"])


# ------------------------------------------------------------------------------ infos, windows

def load_infos(path: str | os.PathLike) -> tuple[list[dict], dict]:
    """Infos of an OpenOccupancy-style pickle, sorted by timestamp, and its metadata."""
    path = Path(path)
    if not path.is_file():
        raise missing(path, "info pickle")
    try:
        with open(path, "rb") as fh:
            data = pickle.load(fh)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a bad file
        raise Cam4DOccDataError(path, f"cannot unpickle info file ({type(err).__name__}: {err})") from err
    if not isinstance(data, dict) or not isinstance(data.get("infos"), list):
        raise Cam4DOccDataError(path, "expected a dict with an 'infos' list (OpenOccupancy format)")
    need = ("token", "lidar_token", "scene_token", "timestamp", "lidar2ego_translation",
            "lidar2ego_rotation", "ego2global_translation", "ego2global_rotation", "cams")
    for i, info in enumerate(data["infos"]):
        lacking = [k for k in need if k not in info]
        if lacking:
            raise Cam4DOccDataError(path, f"info {i} (token {info.get('token')!r}) lacks keys {lacking}")
    infos = sorted(data["infos"], key=lambda info: info["timestamp"])
    return infos, dict(data.get("metadata", {}))


def build_windows(infos: list[dict], length: int = 7) -> tuple[list[list[int]], dict]:
    """All stride-1 windows of ``length`` consecutive infos of one scene (upstream ``get_indices``).

    ``infos`` must be sorted by timestamp.  A scene appears as one run of consecutive infos (if
    timestamps interleave scenes, each run counts on its own, as upstream).  Returns the windows
    (lists of info indices) and a report: ``scenes``, ``keyframes`` and ``short_scenes``
    ({scene_token: frames} of runs shorter than ``length``, which give no window).
    Count = ``sum(max(0, n_run - length + 1))`` = keyframes - (length-1) * scenes when no run is short.
    """
    windows: list[list[int]] = []
    short: dict[str, int] = {}
    runs = 0
    start = 0
    n = len(infos)
    while start < n:
        end = start
        token = infos[start]["scene_token"]
        while end + 1 < n and infos[end + 1]["scene_token"] == token:
            end += 1
        size = end - start + 1
        runs += 1
        if size < length:
            short[token] = short.get(token, 0) + size
        for first in range(start, end - length + 2):
            windows.append(list(range(first, first + length)))
        start = end + 1
    return windows, {"scenes": runs, "keyframes": n, "short_scenes": short}


# ------------------------------------------------------------------------------ label formats

def _as_frames(arr: np.ndarray, path: Path, frames: int, what: str) -> list[np.ndarray]:
    """``arr_0`` of a ragged file -> list of per-frame arrays (object array or a regular 3-D one)."""
    if arr.dtype == object:
        items = list(arr.reshape(-1)) if arr.ndim <= 1 else None
        if items is None:
            raise Cam4DOccDataError(path, f"{what}: object array of shape {arr.shape}, expected ({frames},)")
    elif arr.ndim == 3:  # np.savez stores equal-length frames as one regular array
        items = list(arr)
    else:
        raise Cam4DOccDataError(path, f"{what}: arr_0 has shape {arr.shape}, expected {frames} frames of rows")
    if len(items) != frames:
        raise Cam4DOccDataError(path, f"{what}: {len(items)} frames, expected {frames}")
    return [np.asarray(x) for x in items]


def check_rows(rows: np.ndarray, path: Path, what: str, frame: int, columns: int,
               shape: tuple[int, int, int], order: str = "xyz") -> np.ndarray:
    """Validate sparse rows: 2-D, ``columns`` wide, integral in-grid coordinates; -> int64 (N, 3) coords.

    ``order`` names the coordinate columns (nuScenes-Occupancy rows are ``zyx``); the result is
    always x, y, z.
    """
    rows = np.asarray(rows)
    if rows.size == 0:
        return np.zeros((0, 3), np.int64)
    if rows.ndim != 2 or rows.shape[1] != columns:
        raise Cam4DOccDataError(path, f"{what} frame {frame}: rows of shape {rows.shape}, "
                                      f"expected (N, {columns})")
    if not np.issubdtype(rows.dtype, np.number):
        raise Cam4DOccDataError(path, f"{what} frame {frame}: non-numeric dtype {rows.dtype}")
    raw = rows[:, :3]
    coords = raw.astype(np.int64)
    if not np.issubdtype(raw.dtype, np.integer) and not np.array_equal(coords, raw):
        raise Cam4DOccDataError(path, f"{what} frame {frame}: non-integral voxel coordinates")
    coords = coords[:, [order.index(a) for a in "xyz"]]
    lo, hi = coords.min(0), coords.max(0)
    for axis, name in enumerate("xyz"):
        if lo[axis] < 0 or hi[axis] >= shape[axis]:
            raise Cam4DOccDataError(
                path, f"{what} frame {frame}: {name} index extent [{lo[axis]}, {hi[axis]}] outside the "
                      f"grid [0, {shape[axis]}) of shape {tuple(shape)} -- does the config grid match "
                      f"the dataset?")
    return coords


def _linear(coords: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    return (coords[:, 0] * shape[1] + coords[:, 1]) * shape[2] + coords[:, 2]


def _unlinear(index: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    z = index % shape[2]
    y = (index // shape[2]) % shape[1]
    x = index // (shape[1] * shape[2])
    return np.stack([x, y, z], axis=1)


@dataclass
class WindowLabels:
    """Sparse labels of one window: per frame ``seg`` (coords (N,3) int64, cls (N,) uint8) and
    ``flow`` (coords (M,3) int64 on the feature grid, vectors (M,3) float32); optionally
    ``instance``: per frame the (N,) per-window instance ids of the ``seg`` voxels, same order."""

    seg: list[tuple[np.ndarray, np.ndarray]] | None
    flow: list[tuple[np.ndarray, np.ndarray]]
    instance: list[np.ndarray] | None = None


def _seg_classes(values: np.ndarray, path: Path, frame: int) -> np.ndarray:
    values = np.asarray(values)
    if values.size and (values.min() < 0 or values.max() > 255
                        or not np.array_equal(values, np.rint(values))):
        raise Cam4DOccDataError(path, f"segmentation frame {frame}: semantic ids in "
                                      f"[{values.min()}, {values.max()}], expected integers 0..255")
    v = values.astype(np.int64)
    return np.where(v == 255, 255, np.where(v > 0, 1, 0)).astype(np.uint8)


def read_ragged_labels(seg_path: Path | None, flow_path: Path, frames: int,
                       label_shape: tuple[int, int, int], feature_shape: tuple[int, int, int]) -> WindowLabels:
    """The original Cam4DOcc ``segmentation`` / ``flow`` npz files of one window."""
    seg = None
    if seg_path is not None:
        seg = []
        for f, rows in enumerate(_as_frames(_load_arr0(seg_path, "segmentation label"), seg_path,
                                            frames, "segmentation")):
            coords = check_rows(rows, seg_path, "segmentation", f, 4, label_shape)
            cls = _seg_classes(rows[:, 3], seg_path, f) if len(coords) else np.zeros(0, np.uint8)
            keep = cls > 0
            seg.append((coords[keep], cls[keep]))
    flow = []
    for f, rows in enumerate(_as_frames(_load_arr0(flow_path, "flow label"), flow_path, frames, "flow")):
        coords = check_rows(rows, flow_path, "flow", f, 6, feature_shape)
        vec = np.asarray(rows[:, 3:6], np.float32) if len(coords) else np.zeros((0, 3), np.float32)
        keep = ~np.any(vec == 255, axis=1)  # 255 = ignore (upstream keeps only flow != 255 anyway)
        flow.append((coords[keep], vec[keep]))
    return WindowLabels(seg, flow)


def _load_arr0(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise missing(path, what + " file")
    try:
        with np.load(path, allow_pickle=True) as data:
            if "arr_0" not in data.files:
                raise Cam4DOccDataError(path, f"no 'arr_0' in {what} file (keys: {data.files})")
            return data["arr_0"]
    except (OSError, ValueError, EOFError, KeyError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        if isinstance(err, Cam4DOccDataError):
            raise
        raise Cam4DOccDataError(path, f"cannot read {what} file ({type(err).__name__}: {err})") from err


def write_ragged(path: Path, frames_rows: list[np.ndarray]) -> None:
    """``np.savez(path, arr_0=<object array of the per-frame row arrays>)`` (Cam4DOcc layout)."""
    arr = np.empty(len(frames_rows), dtype=object)
    for i, rows in enumerate(frames_rows):
        arr[i] = rows
    save_npz(path, {"arr_0": arr}, compress=False, allow_pickle=True)  # deterministic, atomic


def _delta_encode(coords: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Sort by linear index and delta-encode; returns (uint32 deltas, row order of the kept rows)."""
    lin = _linear(coords.astype(np.int64), shape)
    # unique voxels, the last row of a repeated voxel wins (as a dense assignment would)
    rev_unique, rev_first = np.unique(lin[::-1], return_index=True)
    order = len(lin) - 1 - rev_first  # sorted by linear index
    return np.diff(rev_unique, prepend=0).astype(np.uint32), order


def write_compact(path: Path, labels: WindowLabels, label_shape, feature_shape) -> int:
    """Our compact label file of one window; returns its size in bytes.

    One ``np.savez_compressed`` archive, no object arrays (read with ``allow_pickle=False``):

    ==================  ===========  ==========================================================
    key                 dtype        content
    ==================  ===========  ==========================================================
    version             int32 ()     ``COMPACT_VERSION``
    label_shape         int32 (3,)   X, Y, Z of the segmentation grid (checked on read)
    feature_shape       int32 (3,)   X', Y', Z' of the flow grid
    seg_counts          uint32 (S,)  voxels per frame
    seg_delta           uint32 (N,)  per frame: sorted linear voxel index ``(x*Y + y)*Z + z``,
                                     delta-encoded (first delta from 0)
    seg_class           uint8 (N,)   1 GMO, 255 ignore, in the same order
    seg_instance        uint16 (N,)  optional: per-window instance ids, same order
    flow_counts         uint32 (S,)  valid flow voxels per frame
    flow_delta          uint32 (M,)  same encoding on the feature grid
    flow_vector         int8 or float32 (M, 3)  (fx, fy, fz); int8 when every value is an
                                     integer in [-128, 127] (always so for Cam4DOcc), exact
    ==================  ===========  ==========================================================

    Sorted linear indices make the deltas mostly 1 (voxel runs along z), so zlib shrinks them to
    a fraction of a byte per voxel, against 32 bytes per voxel of the int64 ragged rows.
    """
    seg = labels.seg or []
    seg_deltas, seg_cls, seg_counts, seg_inst = [], [], [], []
    for f, (coords, cls) in enumerate(seg):
        d, order = _delta_encode(coords, label_shape)
        seg_deltas.append(d)
        seg_cls.append(cls[order].astype(np.uint8))
        seg_counts.append(len(d))
        if labels.instance is not None:
            seg_inst.append(np.asarray(labels.instance[f])[order].astype(np.uint16))
    flow_deltas, flow_vecs, flow_counts = [], [], []
    for coords, vec in labels.flow:
        d, order = _delta_encode(coords, feature_shape)
        flow_deltas.append(d)
        flow_vecs.append(np.asarray(vec, np.float32)[order])
        flow_counts.append(len(d))
    vec = np.concatenate(flow_vecs) if flow_vecs else np.zeros((0, 3), np.float32)
    as_int = np.rint(vec)
    if np.array_equal(as_int, vec) and (vec.size == 0 or (vec.min() >= -128 and vec.max() <= 127)):
        vec = as_int.astype(np.int8)
    cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
    arrays = dict(
        version=np.int32(COMPACT_VERSION),
        label_shape=np.asarray(label_shape, np.int32), feature_shape=np.asarray(feature_shape, np.int32),
        seg_counts=np.asarray(seg_counts, np.uint32), seg_delta=cat(seg_deltas, np.uint32),
        seg_class=cat(seg_cls, np.uint8), flow_counts=np.asarray(flow_counts, np.uint32),
        flow_delta=cat(flow_deltas, np.uint32), flow_vector=vec)
    if labels.instance is not None:
        arrays["seg_instance"] = cat(seg_inst, np.uint16)
    return save_npz(path, arrays, compress=True)  # deterministic bytes, atomic


def read_compact_labels(path: Path, frames: int, label_shape, feature_shape,
                        need_seg: bool = True) -> WindowLabels:
    if not path.is_file():
        raise missing(path, "compact label file")
    try:
        with np.load(path, allow_pickle=False) as data:
            z = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise Cam4DOccDataError(path, f"cannot read compact label file ({type(err).__name__}: {err})") from err
    lacking = [k for k in ("version", "label_shape", "feature_shape", "seg_counts", "seg_delta",
                           "seg_class", "flow_counts", "flow_delta", "flow_vector") if k not in z]
    if lacking:
        raise Cam4DOccDataError(path, f"compact label file lacks {lacking}")
    if int(z["version"]) != COMPACT_VERSION:
        raise Cam4DOccDataError(path, f"compact format version {int(z['version'])}, this reader reads "
                                      f"{COMPACT_VERSION}")
    for key, want in (("label_shape", label_shape), ("feature_shape", feature_shape)):
        if tuple(int(v) for v in z[key]) != tuple(want):
            raise Cam4DOccDataError(path, f"{key} {tuple(int(v) for v in z[key])} does not match the "
                                          f"config grid {tuple(want)}")

    def split(counts, deltas, shape, what, extra):
        counts = counts.astype(np.int64)
        if len(counts) != frames:
            raise Cam4DOccDataError(path, f"{what}: {len(counts)} frames, expected {frames}")
        if counts.sum() != len(deltas) or any(len(e) != len(deltas) for e in extra):
            raise Cam4DOccDataError(path, f"{what}: counts sum {counts.sum()} but {len(deltas)} rows")
        out, start, total = [], 0, int(np.prod(shape))
        for f, c in enumerate(counts):
            lin = np.cumsum(deltas[start:start + c].astype(np.int64))
            if c and lin[-1] >= total:
                raise Cam4DOccDataError(path, f"{what} frame {f}: linear index {lin[-1]} outside the "
                                              f"grid of {total} voxels {tuple(shape)}")
            out.append((_unlinear(lin, shape), *(e[start:start + c] for e in extra)))
            start += c
        return out

    seg = instance = None
    if need_seg:
        extra = [z["seg_class"]] + ([z["seg_instance"]] if "seg_instance" in z else [])
        seg = split(z["seg_counts"], z["seg_delta"], label_shape, "segmentation", extra)
        if "seg_instance" in z:
            instance = [frame[2] for frame in seg]
        seg = [frame[:2] for frame in seg]
    flow = split(z["flow_counts"], z["flow_delta"], feature_shape, "flow",
                 [z["flow_vector"].astype(np.float32).reshape(-1, 3)])
    return WindowLabels(seg, flow, instance)


# ------------------------------------------------------------------------------ depth targets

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


# --------------------------------------------------------------------------- fine-grained labels

#: nuScenes-Occupancy class ids (0 noise ... 16 vegetation)
FINE_GMO = (2, 3, 4, 5, 6, 7, 9, 10)  # bicycle bus car construction_vehicle motorcycle pedestrian trailer truck
FINE_GSO = (1, 8, 11, 13, 14, 15, 16)  # barrier cone driveable_surface sidewalk terrain manmade vegetation


def fine_class_map(num_classes: int) -> np.ndarray:
    """256-entry uint8 look-up: raw nuScenes-Occupancy id (255 = noise) -> task class."""
    lut = np.zeros(256, np.uint8)
    lut[list(FINE_GMO)] = 1
    if num_classes == 3:
        lut[list(FINE_GSO)] = 2
    elif num_classes != 2:
        raise ValueError(f"fine-grained labels have 2 or 3 classes, got {num_classes}")
    return lut


def read_fine_rows(path: Path, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One nuScenes-Occupancy file: rows (z, y, x, cls) -> coords (N,3) x,y,z int64, raw cls (N,) int64."""
    if not path.is_file():
        raise missing(path, "nuScenes-Occupancy label file")
    try:
        rows = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise Cam4DOccDataError(path, f"cannot read nuScenes-Occupancy file ({type(err).__name__}: {err})") from err
    coords = check_rows(rows, path, "nuScenes-Occupancy", 0, 4, shape, order="zyx")
    if not len(coords):
        return coords, np.zeros(0, np.int64)
    cls = rows[:, 3]
    if cls.min() < 0 or cls.max() > 255 or not np.array_equal(cls, np.rint(cls)):
        raise Cam4DOccDataError(path, f"class ids in [{cls.min()}, {cls.max()}], expected integers 0..255")
    return coords, cls.astype(np.int64)


def fine_to_present(coords: np.ndarray, cls: np.ndarray, to_present: np.ndarray,
                    lower, voxel: float, shape) -> tuple[np.ndarray, np.ndarray]:
    """Move one key frame's fine voxels into the present frame and vote.

    Centres ``lower + (i + 0.5) * voxel`` -> ``to_present`` (4x4) -> floor index; out-of-grid
    voxels are dropped; per target voxel the most frequent raw class wins (ties: smallest id;
    raw 0 = noise counts as 255).  Returns (coords (K,3) int64, raw cls (K,) int64), unique voxels.
    """
    if not len(coords):
        return coords, cls
    lower = np.asarray(lower, np.float64)
    centres = lower + (coords + 0.5) * voxel
    moved = centres @ to_present[:3, :3].T + to_present[:3, 3]
    idx = np.floor((moved - lower) / voxel).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(shape)), axis=1)
    idx, raw = idx[inside], np.where(cls == 0, 255, cls)[inside]
    if not len(idx):
        return idx, raw
    key = _linear(idx, shape) * 256 + raw
    uniq, counts = np.unique(key, return_counts=True)
    lin, cl = uniq // 256, uniq % 256
    order = np.lexsort((cl, -counts, lin))  # by voxel, then most votes, then smallest class
    lin, cl = lin[order], cl[order]
    first = np.ones(len(lin), bool)
    first[1:] = lin[1:] != lin[:-1]
    return _unlinear(lin[first], shape), cl[first]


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
            their LiDAR file, "on" (= ``True``): always, a missing file is an error (or, with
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
        if isinstance(info_path, (list, tuple)):
            self.info_paths = [Path(p) for p in info_path]
        else:
            self.info_paths = [Path(info_path) if info_path else
                               self.root / self.layout.info_file.format(split=split)]
        self.info_path = self.info_paths[0]
        self.label_format, self.on_error = label_format, on_error
        self.augment = (split == "train") if augment is None else bool(augment)
        self.motion_beyond_window = motion_beyond_window
        self.depth = DEPTH_MODES[cfg.data.depth_targets] if depth is None else bool(depth)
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

        self.infos, self.metadata = [], {}
        for path in self.info_paths:
            infos, metadata = load_infos(path)
            self.infos += infos
            self.metadata = {**metadata, **self.metadata}
        self.infos.sort(key=lambda info: info["timestamp"])
        windows, report = build_windows(self.infos, self.frames)
        self.skipped: dict[str, dict] = {"short_scenes": report["short_scenes"], "missing_files": {},
                                         "bad_windows": {}}
        self.scene_count, self.keyframe_count = report["scenes"], report["keyframes"]
        self.available = len(windows)
        if on_error == "skip":
            windows = [w for w in windows if self._precheck(w)]
        capacity = (cfg.data.train_sequences if split == "train" else cfg.data.val_sequences) \
            if limit is None else limit
        if capacity and capacity < len(windows):
            windows = windows[:capacity]
        elif capacity > len(windows):
            log.info("%s %s: config asks for %d windows, %d exist; using all", self.dataset_name,
                     split, capacity, len(windows))
        self.windows = windows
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
        """``<root>/<last components of data_path>`` (upstream rebuilds paths the same way)."""
        parts = Path(str(cam["data_path"]).replace("\\", "/")).parts
        return self.root.joinpath(*parts[-self.layout.image_components:])

    def lidar_path(self, info: dict) -> Path:
        """``<root>/<last components of lidar_path>`` (``samples/LIDAR_TOP/<file>``, lyft ``lidar/<file>``)."""
        if "lidar_path" not in info:
            raise Cam4DOccDataError(self.info_path, f"info {info.get('token')!r} has no 'lidar_path' "
                                                    f"(needed for depth targets; pass depth=False)")
        parts = Path(str(info["lidar_path"]).replace("\\", "/")).parts
        return self.root.joinpath(*parts[-self.layout.lidar_components:])

    def _wants_depth(self, observed: list[dict]) -> bool:
        """Whether a window with these observed infos gets ``depth`` (auto: all LiDAR files exist)."""
        if self.depth is not None:
            return self.depth
        return all("lidar_path" in info and self.lidar_path(info).is_file() for info in observed)

    def label_paths(self, present: dict) -> dict[str, Path]:
        key = label_key(present) + ".npz"
        base = self.label_root / self.layout.label_dir
        return {"segmentation": base / "segmentation" / key, "flow": base / "flow" / key,
                "compact": self.label_root / self.layout.compact_dir / key}

    def fine_path(self, info: dict) -> Path:
        return self.occ_root / f"scene_{info['scene_token']}" / "occupancy" / f"{info['lidar_token']}.npy"

    def window_infos(self, index: int) -> list[dict]:
        return [self.infos[i] for i in self.windows[index]]

    def _use_compact(self, present: dict) -> bool:
        return self.label_format == "compact" or (
            self.label_format == "auto" and self.label_paths(present)["compact"].is_file())

    def _label_files(self, present: dict) -> list[Path]:
        paths = self.label_paths(present)
        if self._use_compact(present):
            return [paths["compact"]]
        need_seg = self.task in ("inflated-gmo", "inflated-gmo+fine-gso")
        return ([paths["segmentation"]] if need_seg else []) + [paths["flow"]]

    def _precheck(self, window: list[int]) -> bool:
        infos = [self.infos[i] for i in window]
        needed = [self.image_path(info["cams"][c]) for info in infos[:self.past]
                  for c in self.cfg.cameras.names if c in info["cams"]]
        needed += self._label_files(infos[self.past - 1])
        if self.depth:
            needed += [self.lidar_path(info) for info in infos[:self.past] if "lidar_path" in info]
        if self.fine:
            needed += [self.fine_path(info) for info in infos]
        absent = [str(p) for p in needed if not p.is_file()]
        if self.depth:
            absent += [f"info {info['token']!r} has no lidar_path" for info in infos[:self.past]
                       if "lidar_path" not in info]
        lacking_cams = [c for c in self.cfg.cameras.names for info in infos[:self.past] if c not in info["cams"]]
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
        images, intrinsics, cam_to_ego, img_aug, depth = self._images(observed, index,
                                                                      self._wants_depth(observed))
        occupancy, flow, flow_valid = self._labels(infos)
        sample = {
            "images": images, "intrinsics": intrinsics, "cam_to_ego": cam_to_ego, "img_aug": img_aug,
            "ego_motion": torch.from_numpy(self._ego_motion(index)),
            "occupancy": torch.from_numpy(occupancy), "flow": torch.from_numpy(flow),
            "flow_valid": torch.from_numpy(flow_valid),
            "sequence_id": label_key(present), "present_token": str(present["token"]),
            "dataset": self.dataset_name,
        }
        if depth is not None:
            sample["depth"] = torch.from_numpy(depth)
        return sample

    def _ego_motion(self, index: int) -> np.ndarray:
        window = self.windows[index]
        out = np.tile(np.eye(4), (self.frames, 1, 1))
        for k, i in enumerate(window):
            nxt = i + 1
            if k + 1 < len(window) or (self.motion_beyond_window and nxt < len(self.infos)
                                        and self.infos[nxt]["scene_token"] == self.infos[i]["scene_token"]):
                out[k] = frame_to_frame(self.infos[i], self.infos[nxt])
        return out.astype(np.float32)

    def _images(self, infos: list[dict], index: int, with_depth: bool = False):
        """Images, K, cam -> LiDAR, img_aug of the observed frames, and the (T, N, H, W) depth
        targets when ``with_depth`` (else None)."""
        names = self.cfg.cameras.names
        h, w = self.cfg.cameras.image_size
        t, n = len(infos), len(names)
        rng = augmentation_rng(self.cfg.data.seed, index, self.epoch) if self.augment else None
        aug = draw_augmentation(self.augment, rng)
        images = torch.empty((t, n, 3, h, w), dtype=torch.float32)
        intr = np.zeros((t, n, 3, 3), np.float32)
        ext = np.zeros((t, n, 4, 4), np.float32)
        post = np.zeros((t, n, 3, 3), np.float32)
        depth = np.zeros((t, n, h, w), np.float32) if with_depth else None
        for ti, info in enumerate(infos):
            # one read per frame, shared by the cameras.  The sweep is the key frame's LIDAR_TOP one;
            # the cameras fire tens of ms apart from it (and the ego moves meanwhile); ignored, as BEVDepth does.
            points = read_lidar_points(self.lidar_path(info), self.lidar_columns) if with_depth else None
            for ci, name in enumerate(names):
                if name not in info["cams"]:
                    raise Cam4DOccDataError(self.info_path, f"info {info['token']!r} has no camera {name!r} "
                                                            f"(has {sorted(info['cams'])})")
                cam = info["cams"][name]
                path = self.image_path(cam)
                rgb = read_image(path)
                op = resize_crop(rgb.shape[:2], (h, w), aug)
                normalise_into(images[ti, ci], op.apply(rgb))
                post[ti, ci] = op.matrix
                k = np.asarray(cam["cam_intrinsic"], np.float64)
                if k.shape != (3, 3):
                    raise Cam4DOccDataError(self.info_path, f"{name} cam_intrinsic of shape {k.shape}, "
                                                            f"expected (3, 3)")
                intr[ti, ci] = k
                ext[ti, ci] = sensor_to_lidar(cam)
                if points is not None:
                    depth[ti, ci] = project_depth(points, sensor_to_lidar(cam), k, op.matrix, (h, w),
                                                  self.min_depth)
        return images, torch.from_numpy(intr), torch.from_numpy(ext), torch.from_numpy(post), depth

    def _labels(self, infos: list[dict]):
        present = infos[self.past - 1]
        paths = self.label_paths(present)
        need_seg = self.task in ("inflated-gmo", "inflated-gmo+fine-gso")
        if self._use_compact(present):
            labels = read_compact_labels(paths["compact"], self.frames, self.label_shape,
                                         self.feature_shape, need_seg=need_seg)
        else:
            labels = read_ragged_labels(paths["segmentation"] if need_seg else None, paths["flow"],
                                        self.frames, self.label_shape, self.feature_shape)
        occ = np.zeros((self.frames,) + self.label_shape, np.uint8)
        if self.fine:
            lut = fine_class_map(self.cfg.model.num_classes)
            to_present = lidar_to_global(present)
            inv_present = np.linalg.inv(to_present)
            g = self.cfg.grid
            for f, info in enumerate(infos):
                coords, raw = read_fine_rows(self.fine_path(info), self.label_shape)
                moved = inv_present @ lidar_to_global(info)
                coords, raw = fine_to_present(coords, raw, moved, g.lower, g.label_voxel, self.label_shape)
                occ[f, coords[:, 0], coords[:, 1], coords[:, 2]] = lut[raw]
        if need_seg:
            for f, (coords, cls) in enumerate(labels.seg):
                if self.task == "inflated-gmo+fine-gso":
                    gmo = cls == 1  # box voxels overwrite the fine map as GMO (OccProphet detector)
                    occ[f, coords[gmo, 0], coords[gmo, 1], coords[gmo, 2]] = 1
                else:
                    occ[f, coords[:, 0], coords[:, 1], coords[:, 2]] = cls
        flow = np.zeros((self.frames, 3) + self.feature_shape, np.float32)
        valid = np.zeros((self.frames,) + self.feature_shape, bool)
        for f, (coords, vec) in enumerate(labels.flow):
            x, y, z = coords[:, 0], coords[:, 1], coords[:, 2]
            flow[f][:, x, y, z] = vec.T
            valid[f, x, y, z] = True
        return occ, flow, valid


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a camera image; errors name the file."""
    if not path.is_file():
        raise missing(path, "camera image")
    image = cv2.imread(str(path), _IMREAD_RGB or cv2.IMREAD_COLOR)
    if image is None:
        raise Cam4DOccDataError(path, "cannot decode camera image (corrupt or not an image)")
    return image if _IMREAD_RGB else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


#: OpenCV >= 4.10 decodes straight to RGB (the same pixels as BGR + cvtColor, one pass less)
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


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
