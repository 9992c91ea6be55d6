"""One scene's work, run as a Ray task: every window's label files (and depth files), atomically.

A window whose expected files all exist and pass their zip CRC check is **verified** and not
recomputed (the restart path); otherwise it is computed and written (tmp + ``os.replace``, so a
killed run leaves either the old state or a complete file, never a half-written one).  A failure
inside the scene is returned as the scene's error with the windows finished before it; it never
stops the other scenes.
"""

from __future__ import annotations

import resource
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cam4docc.labels import write_compact, write_ragged
from ..cam4docc.layout import label_key, lidar_to_global
from ..npz import verify_npz
from .depth import write_depth
from .instances import record_tracks
from .labels import LabelGrid, window_labels

COMPACT_MEMBERS = ("version", "label_shape", "feature_shape", "seg_counts", "seg_delta", "seg_class",
                   "seg_instance", "flow_counts", "flow_delta", "flow_vector")
RAGGED_KINDS = ("segmentation", "instance", "flow")


@dataclass(frozen=True)
class SceneJob:
    """What every scene task needs to know (the same for all scenes of a run)."""

    grid: LabelGrid
    frames: int
    past: int
    dataset: str
    classes: str
    label_dir: str  # <out>/cam4docc/<GMO|MMO>[_lyft]
    ragged: bool
    depth_dir: str | None  # <out>/depth when --depth
    root: str  # raw dataset root (LiDAR files)
    lidar_components: int
    pace_s: float = 0.0  # sleep after each written window (restart tests only)

    def outputs(self, key: str) -> dict[str, tuple[Path, tuple[str, ...]]]:
        """``{kind: (path, members)}`` of one window's label files."""
        base = Path(self.label_dir)
        out = {"compact": (base.parent / (base.name + "_compact") / f"{key}.npz", COMPACT_MEMBERS)}
        if self.ragged:
            out.update({kind: (base / kind / f"{key}.npz", ("arr_0",)) for kind in RAGGED_KINDS})
        return out


def prepare_scene(scene: dict, job: SceneJob) -> dict:
    """Write the labels of ``scene["windows"]`` (lists of indices into ``scene["frames"]``).

    Returns ``{scene, split, windows: [{key, status, bytes: {kind: n}, seconds}], depth_bytes,
    error, peak_rss_mb}``; ``status`` is "written" or "verified".
    """
    import torch

    torch.set_num_threads(1)  # one core per task: the throughput figure is per core
    result = {"scene": scene["name"], "split": scene["split"], "windows": [], "depth_bytes": 0,
              "depth_files": 0, "error": None}
    doing = "?"
    try:
        for window in scene["windows"]:
            doing = f"window {window[job.past - 1]} (present frame of the scene)"
            result["windows"].append(_window(scene["frames"], window, job))
        if job.depth_dir:
            for f, frame in enumerate(scene["frames"]):
                doing = f"depth of key frame {f}"
                result["depth_bytes"] += _depth(frame["info"], job)
                result["depth_files"] += 1
    except Exception as err:  # noqa: BLE001 - a bad scene is reported, never fatal
        where = traceback.extract_tb(err.__traceback__)[-1]
        result["error"] = (f"{doing}: {type(err).__name__}: {err} "
                           f"(at {Path(where.filename).name}:{where.lineno})")
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


def _window(frames: list[dict], window: list[int], job: SceneJob) -> dict:
    """One window: verify its files or compute and write them."""
    start = time.perf_counter()
    infos = [frames[i]["info"] for i in window]
    present = infos[job.past - 1]
    key = label_key(present)
    outputs = job.outputs(key)
    if all(path.is_file() and verify_npz(path, members) is None for path, members in outputs.values()):
        return {"key": key, "status": "verified", "bytes": {k: p.stat().st_size for k, (p, _) in outputs.items()},
                "seconds": time.perf_counter() - start}
    tracks = record_tracks([frames[i]["boxes"] for i in window], job.dataset, job.classes, job.past)
    to_present = np.linalg.inv(lidar_to_global(present))
    labels = window_labels(tracks, to_present, job.frames, job.past, job.grid)
    sizes = {}
    if job.ragged:
        for kind, rows in labels.ragged().items():
            write_ragged(outputs[kind][0], rows)
            sizes[kind] = outputs[kind][0].stat().st_size
    sizes["compact"] = write_compact(outputs["compact"][0], labels.compact(), job.grid.shape,
                                     job.grid.coarse_shape)
    if job.pace_s:
        time.sleep(job.pace_s)
    return {"key": key, "status": "written", "bytes": sizes, "seconds": time.perf_counter() - start}


def _depth(info: dict, job: SceneJob) -> int:
    """One key frame's depth file: verified when complete, else written; returns its size."""
    path = Path(job.depth_dir) / f"{info['lidar_token']}.npz"
    if path.is_file() and verify_npz(path, tuple(sorted(info["cams"]))) is None:
        return path.stat().st_size
    if path.is_file():
        path.unlink()  # incomplete or foreign: redo
    return write_depth(info, Path(job.root), job.lidar_components, Path(job.depth_dir))
