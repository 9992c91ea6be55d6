"""Cam4DOcc label formats, read and write, and their dense per-window form.

Formats: the original ragged ``np.savez`` files (object array ``arr_0`` of S arrays; loaded with
``allow_pickle=True``, so only read files you trust) and our compact one (one pickle-free ``.npz``
per window, see :func:`write_compact`); the reader's ``label_format="auto"`` prefers the compact
file.  Segmentation semantic ids 1..254 are GMO (the MMO ids 1..8 collapse to 1), 255 is kept as
ignore.

Fine-grained labels (OccProphet ``P:`` mappings, reference §2.4): raw class 0 (noise) -> 255,
voxel centres are moved from their key frame's LiDAR frame into the present one, floored to voxel
indices, voxels that leave the grid are **dropped** (upstream clips them onto the border faces),
then a per-voxel majority vote over the raw classes (ties -> the smallest id, noise last, like
``nb_process_label``), then the class map (applied directly, no uint8 -1 trick):
2-class ``{2,3,4,5,6,7,9,10} -> 1``, else 0; 3-class additionally ``{1,8,11,13,14,15,16} -> 2``.
"""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..batch import IGNORE_LABEL
from ..npz import save_npz
from .layout import Cam4DOccDataError, lidar_to_global, load_npz, missing

COMPACT_VERSION = 1
#: ``data.task`` values whose occupancy uses the Cam4DOcc segmentation (box) labels
SEGMENTATION_TASKS = ("inflated-gmo", "inflated-gmo+fine-gso")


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
    return np.where(v == 255, IGNORE_LABEL, np.where(v > 0, 1, 0)).astype(np.uint8)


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
    z = load_npz(path, "compact label file")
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


def read_window_labels(paths: dict[str, Path], compact: bool, frames: int, label_shape, feature_shape,
                       need_seg: bool = True) -> WindowLabels:
    """A window's labels from its ``compact`` file or its ragged ``segmentation`` (when ``need_seg``)
    and ``flow`` files (``paths`` as ``DatasetFiles.labels`` gives them)."""
    if compact:
        return read_compact_labels(paths["compact"], frames, label_shape, feature_shape, need_seg=need_seg)
    return read_ragged_labels(paths["segmentation"] if need_seg else None, paths["flow"], frames,
                              label_shape, feature_shape)


def dense_labels(labels: WindowLabels, occupancy: np.ndarray, task: str,
                 feature_shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse window labels -> dense ``(occupancy, flow, flow_valid)`` of the batch contract.

    ``occupancy`` (S, X, Y, Z) uint8 arrives filled with the fine-grained classes (or zeros) and
    gets the segmentation voxels: for ``inflated-gmo+fine-gso`` only the GMO box voxels, which
    overwrite the fine map (OccProphet's detector); for ``inflated-gmo`` every class as read.
    ``flow`` is (S, 3, X', Y', Z') float32, 0 where ``flow_valid`` is False.
    """
    if task in SEGMENTATION_TASKS:
        for f, (coords, cls) in enumerate(labels.seg):
            if task == "inflated-gmo+fine-gso":
                gmo = cls == 1
                occupancy[f, coords[gmo, 0], coords[gmo, 1], coords[gmo, 2]] = 1
            else:
                occupancy[f, coords[:, 0], coords[:, 1], coords[:, 2]] = cls
    frames = len(occupancy)
    flow = np.zeros((frames, 3) + tuple(feature_shape), np.float32)
    valid = np.zeros((frames,) + tuple(feature_shape), bool)
    for f, (coords, vec) in enumerate(labels.flow):
        x, y, z = coords[:, 0], coords[:, 1], coords[:, 2]
        flow[f][:, x, y, z] = vec.T
        valid[f, x, y, z] = True
    return occupancy, flow, valid


def fine_occupancy(paths: list[Path], infos: list[dict], present: dict, num_classes: int,
                   lower, voxel: float, shape: tuple[int, int, int]) -> np.ndarray:
    """(S, X, Y, Z) uint8 fine-grained classes of a window in the ``present`` LiDAR frame.

    ``paths[f]`` is the nuScenes-Occupancy file of ``infos[f]``; each frame's voxels are moved
    into the present frame and voted (:func:`fine_to_present`), then class-mapped.
    """
    lut = fine_class_map(num_classes)
    inv_present = np.linalg.inv(lidar_to_global(present))
    occ = np.zeros((len(infos),) + tuple(shape), np.uint8)
    for f, (path, info) in enumerate(zip(paths, infos)):
        coords, raw = read_fine_rows(path, shape)
        moved = inv_present @ lidar_to_global(info)
        coords, raw = fine_to_present(coords, raw, moved, lower, voxel, shape)
        occ[f, coords[:, 0], coords[:, 1], coords[:, 2]] = lut[raw]
    return occ
