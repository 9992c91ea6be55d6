"""Train / val scene splits: nuScenes' official ones, Lyft's PowerBEV split, or a user file.

- nuScenes ``v1.0-trainval``: the devkit's ``splits.val`` (150 scene names, below as numbers);
  every other scene of the version is train (700).  ``v1.0-mini``: the devkit's ``mini_train`` /
  ``mini_val``.  Other versions (``v1.0-test``, own nuScenes-format data) need ``--splits FILE``.
- Lyft (Cam4DOcc ``cam4docc_lyft_dataset.py``, "following PowerBEV"): indices into the scene table
  in file order, 131 train / 49 val (reference §1.3; the paper says 130 / 50).
- ``--splits FILE``: JSON ``{"train": [scene names], "val": [scene names]}``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def _numbers(spec: str) -> list[int]:
    """``"3,12-18"`` -> [3, 12, ..., 18]."""
    out: list[int] = []
    for part in spec.split(","):
        lo, _, hi = part.strip().partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


NUSCENES_VAL = tuple(f"scene-{n:04d}" for n in _numbers(
    "3,12-18,35,36,38,39,92-110,221,268-278,329-332,344-346,519-524,552-565,625-627,629,630,"
    "632-638,770,771,775,777,778,780-784,794-800,802,904-917,919-931,962,963,966-969,971,972,"
    "1059-1073"))
NUSCENES_MINI = {
    "train": tuple(f"scene-{n:04d}" for n in (61, 553, 655, 757, 796, 1077, 1094, 1100)),
    "val": ("scene-0103", "scene-0916"),
}
LYFT_TRAIN_INDICES = tuple(_numbers(
    "1,3,5-12,14-21,23,24,27-33,35-37,39,41,43-53,55,56,59,60,62,63,65,68-76,78,79,81-84,86-89,93,"
    "95,97-99,103,104,107-111,113-119,121,122,124,127,128,130-132,134-139,143,144,146-154,156-159,"
    "161,162,165-167,171-179"))
LYFT_VAL_INDICES = tuple(_numbers(
    "0,2,4,13,22,25,26,34,38,40,42,54,57,58,61,64,66,67,77,80,85,90-92,94,96,100-102,105,106,112,"
    "120,123,125,126,129,133,140-142,145,155,160,163,164,168-170"))
SPLITS = ("train", "val")


def scene_splits(dataset: str, version: str, scene_names: list[str],
                 splits_file: str | os.PathLike | None = None) -> dict[str, str]:
    """``{scene name: "train" | "val"}`` for the scenes of the table (in table order); scenes of no
    split (e.g. a Lyft scene beyond the index lists) are left out."""
    if splits_file is not None:
        return _from_file(Path(splits_file), scene_names)
    if dataset == "lyft":
        out = {}
        for split, indices in (("train", LYFT_TRAIN_INDICES), ("val", LYFT_VAL_INDICES)):
            out.update({scene_names[i]: split for i in indices if i < len(scene_names)})
        return {name: out[name] for name in scene_names if name in out}
    if version == "v1.0-trainval":
        val = set(NUSCENES_VAL)
        return {name: "val" if name in val else "train" for name in scene_names}
    if version == "v1.0-mini":
        lookup = {name: split for split in SPLITS for name in NUSCENES_MINI[split]}
        return {name: lookup[name] for name in scene_names if name in lookup}
    raise ValueError(f"no built-in train/val split for nuScenes version {version!r} (built in: "
                     f"v1.0-trainval, v1.0-mini, lyft); pass --splits FILE with "
                     f'{{"train": [scene names], "val": [scene names]}}')


def _from_file(path: Path, scene_names: list[str]) -> dict[str, str]:
    """A user split file, checked: known split keys, names that exist, no scene in both."""
    if not path.is_file():
        raise FileNotFoundError(2, "split file not found", str(path))
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a JSON split file ({err})") from err
    if not isinstance(spec, dict) or set(spec) - set(SPLITS) or not spec:
        raise ValueError(f"{path}: expected an object with keys among {SPLITS}, got "
                         f"{sorted(spec) if isinstance(spec, dict) else type(spec).__name__}")
    known, out = set(scene_names), {}
    for split, names in spec.items():
        for name in names:
            if name not in known:
                raise ValueError(f"{path}: {split} scene {name!r} is not in the scene table")
            if out.setdefault(name, split) != split:
                raise ValueError(f"{path}: scene {name!r} is in both train and val")
    return {name: out[name] for name in scene_names if name in out}
