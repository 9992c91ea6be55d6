"""Where Cam4DOcc data lives, what an info pickle holds, and the pose / sensor maths on it.

On-disk layout (reference ``cam4docc_benchmark.md`` §1; ``root`` = ``cfg.data.root``)::

    <root>/nuscenes_occ_infos_{train,val}.pkl        OpenOccupancy infos (lyft: lyft_occ_infos_*.pkl)
    <root>/samples/CAM_*/<file>.jpg                  camera key frames (lyft: <root>/images/<file>.jpeg)
    <root>/samples/LIDAR_TOP/<file>.pcd.bin          LiDAR key frames, optional (lyft: <root>/lidar/<file>.bin)
    <root>/depth/<lidar_token>.npz                   prepared depth targets, optional (depth.py)
    <label_root>/GMO/{segmentation,instance,flow}/<scene_token>_<lidar_token>.npz     (lyft: GMO_lyft)
    <label_root>/GMO_compact/<scene_token>_<lidar_token>.npz                    our compact format
    <occ_root>/scene_<scene_token>/occupancy/<lidar_token>.npy                  nuScenes-Occupancy

``label_root`` defaults to ``<root>/cam4docc`` or, upstream's layout, ``<root>/../cam4docc``
(the first that exists); ``occ_root`` likewise to ``<root>/nuScenes-Occupancy`` or
``<root>/../nuScenes-Occupancy``.  Label files are keyed by the **present** frame (index
``past_frames - 1``) of a window.
"""

from __future__ import annotations

import errno
import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

class Cam4DOccDataError(ValueError):
    """Bad content in a data file; ``path`` names it."""

    def __init__(self, path: str | os.PathLike, message: str):
        self.path = str(path)
        super().__init__(f"{self.path}: {message}")


def missing(path: str | os.PathLike, what: str) -> FileNotFoundError:
    """The ``FileNotFoundError`` (``.filename`` = ``path``) for an absent ``what`` file."""
    return FileNotFoundError(errno.ENOENT, f"{what} not found", str(path))


def load_npz(path: str | os.PathLike, what: str) -> dict[str, np.ndarray]:
    """Every array of the ``what`` file at ``path`` (no pickles); a missing or unreadable file is
    an error that names it."""
    path = Path(path)
    if not path.is_file():
        raise missing(path, what)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise Cam4DOccDataError(path, f"cannot read {what} ({type(err).__name__}: {err})") from err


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
    """Camera -> LiDAR 4x4 (float64) of one info camera (``sensor2lidar_*``)."""
    return rigid(cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"])


# ------------------------------------------------------------------------------------ infos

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

def load_split_infos(paths: list[Path]) -> tuple[list[dict], dict]:
    """Infos of one or more pickles merged and sorted by timestamp; the first pickle's metadata wins."""
    infos, metadata = [], {}
    for path in paths:
        more, meta = load_infos(path)
        infos += more
        metadata = {**meta, **metadata}
    infos.sort(key=lambda info: info["timestamp"])
    return infos, metadata


def trailing_path(root: Path, path: str, components: int) -> Path:
    """``<root>/<last components of path>`` (upstream rebuilds data paths the same way)."""
    parts = Path(str(path).replace("\\", "/")).parts
    return root.joinpath(*parts[-components:])


@dataclass(frozen=True)
class DatasetFiles:
    """The file of each kind of data of one dataset root (the layout of the module docstring)."""

    root: Path
    label_root: Path
    occ_root: Path
    layout: Layout
    info_path: Path  # named in errors about info content

    def image(self, cam: dict) -> Path:
        return trailing_path(self.root, cam["data_path"], self.layout.image_components)

    def lidar(self, info: dict) -> Path:
        """``samples/LIDAR_TOP/<file>`` (lyft ``lidar/<file>``) of a key frame."""
        if "lidar_path" not in info:
            raise Cam4DOccDataError(self.info_path, f"info {info.get('token')!r} has no 'lidar_path' "
                                                    f"(needed for depth targets; pass depth=False)")
        return trailing_path(self.root, info["lidar_path"], self.layout.lidar_components)

    def labels(self, present: dict) -> dict[str, Path]:
        """The ragged ``segmentation`` / ``flow`` and the ``compact`` label files of a window."""
        key = label_key(present) + ".npz"
        base = self.label_root / self.layout.label_dir
        return {"segmentation": base / "segmentation" / key, "flow": base / "flow" / key,
                "compact": self.label_root / self.layout.compact_dir / key}

    def uses_compact(self, present: dict, label_format: str) -> bool:
        """Whether a window reads the compact label file (``auto``: when it exists)."""
        return label_format == "compact" or (
            label_format == "auto" and self.labels(present)["compact"].is_file())

    def label_files(self, present: dict, label_format: str, need_seg: bool) -> list[Path]:
        """The label files a window reads: the compact one, or the ragged flow (and segmentation)."""
        paths = self.labels(present)
        if self.uses_compact(present, label_format):
            return [paths["compact"]]
        return ([paths["segmentation"]] if need_seg else []) + [paths["flow"]]

    def fine(self, info: dict) -> Path:
        return self.occ_root / f"scene_{info['scene_token']}" / "occupancy" / f"{info['lidar_token']}.npy"

    def prepared_depth(self, info: dict) -> Path:
        """``<root>/depth/<lidar_token>.npz``, written by ``occprophet data prepare --depth``."""
        return self.root / "depth" / f"{info['lidar_token']}.npz"


def info_paths_of(root: Path, layout: Layout, split: str,
                  info_path: str | os.PathLike | list | None = None) -> list[Path]:
    """The info pickle(s) of a split: ``info_path`` (one or a list) or the layout's default."""
    if isinstance(info_path, (list, tuple)):
        return [Path(p) for p in info_path]
    return [Path(info_path) if info_path else root / layout.info_file.format(split=split)]
