"""``occprophet data prepare``: raw nuScenes / Lyft -> Cam4DOcc info pickles, labels, depth, on Ray.

Output under ``--out`` (default: the dataset root itself, upstream's layout)::

    <out>/nuscenes_occ_infos_{train,val}.pkl      (lyft: lyft_occ_infos_*.pkl) infos, timestamp order
    <out>/cam4docc/GMO_compact/<scene>_<lidar>.npz our compact labels (MMO_compact with --classes mmo;
                                                   _lyft suffixes for Lyft), with instance ids
    <out>/cam4docc/GMO/{segmentation,instance,flow}/<key>.npz   upstream's ragged files (--ragged)
    <out>/depth/<lidar_token>.npz                  sparse depth targets (--depth, see depth.py)
    <out>/prepare_args.json                        the label-defining arguments (a rerun must match)
    <out>/prepare_manifest.json                    counts per split, skipped scenes and why, bytes,
                                                   tool version and arguments, timings
    <out>/samples -> <root>/samples                (lyft: images, lidar) when out != root, so that
                                                   ``data.root=<out>`` finds the images

The driver reads the tables, writes the infos itself (small, deterministic), and runs one Ray
task per scene (``scene.py``) with at most ``workers`` in flight.  Windows are the reader's own
(``cam4docc.build_windows`` over the split's timestamp-sorted infos), so every window the reader
builds has its label file.  Pickles use protocol 4 with keys in sorted order and the npz files a
fixed zip timestamp (``npz.py``): 1 worker and N workers write byte-identical files (the manifest,
which holds times, excepted).
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

from ... import __version__
from ..cam4docc.layout import layout_of
from ..cam4docc.windows import build_windows
from .labels import LabelGrid
from .scene import SceneJob, prepare_scene
from .splits import SPLITS, scene_splits
from .tables import PrepareDataError, Tables

PICKLE_PROTOCOL = 4
DEFAULT_VERSION = {"nuscenes": "v1.0-trainval", "lyft": "train_data"}
LINKED_DIRS = {"nuscenes": ("samples", "sweeps"), "lyft": ("images", "lidar")}
PROGRESS_EVERY_S = 2.0


@dataclass
class PrepareOptions:
    """The command's arguments (recorded in the manifest)."""

    root: str
    out: str | None = None
    version: str | None = None  # default per dataset (DEFAULT_VERSION)
    dataset: str = "nuscenes"
    classes: str = "gmo"
    depth: bool = False
    ragged: bool = False
    address: str | None = None
    workers: int | None = None  # tasks in flight (default: the cluster's CPUs)
    splits_file: str | None = None
    pace_s: float = 0.0  # sleep after each window (for restart tests)


def prepare(cfg, options: PrepareOptions, log=None) -> dict:
    """Run the whole preparation; returns the manifest (also written to ``<out>``)."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    started, t0 = datetime.now(timezone.utc), time.perf_counter()
    if options.dataset not in DEFAULT_VERSION:
        raise ValueError(f"--dataset must be one of {sorted(DEFAULT_VERSION)}, got {options.dataset!r}")
    if options.classes not in ("gmo", "mmo"):
        raise ValueError(f"--classes must be 'gmo' or 'mmo', got {options.classes!r}")
    version = options.version or DEFAULT_VERSION[options.dataset]
    root = Path(options.root)
    out = Path(options.out) if options.out else root
    layout = layout_of(options.dataset)
    grid = LabelGrid.from_config(cfg.grid)
    frames, past = cfg.model.past_frames + cfg.model.future_frames, cfg.model.past_frames

    log(f"prepare: reading the {version} tables under {root}")
    tables = Tables(root, version)
    plan = _plan(tables, options.dataset, version, options.splits_file, frames)
    out.mkdir(parents=True, exist_ok=True)
    _check_args(out, options, version, grid, frames, past)
    info_bytes = _write_infos(out, layout, plan["infos"], version)
    _link_raw_dirs(root, out, options.dataset)
    label_dir = out / "cam4docc" / layout.label_dir.replace("GMO", options.classes.upper())
    _remove_stale_tmp(out)
    job = SceneJob(grid, frames, past, options.dataset, options.classes, str(label_dir), options.ragged,
                   str(out / "depth") if options.depth else None, str(root), layout.lidar_components,
                   options.pace_s)
    results = _run_tasks(plan["scenes"], job, options, log)
    manifest = _manifest(options, version, cfg, plan, results, info_bytes, started, time.perf_counter() - t0)
    _atomic_write(out / "prepare_manifest.json", (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    log(f"prepare: done in {manifest['elapsed_s']:.1f} s: "
        + ", ".join(f"{s} {c['windows']} windows ({c['written']} written, {c['verified']} verified, "
                    f"{c['failed_scenes']} failed scenes)" for s, c in manifest["splits"].items())
        + f"; manifest {out / 'prepare_manifest.json'}")
    return manifest


# ----------------------------------------------------------------------------------- planning

def _plan(tables: Tables, dataset: str, version: str, splits_file, frames: int) -> dict:
    """Scenes per split with their frames and windows; bad scenes are skipped with the reason."""
    split_of = scene_splits(dataset, version, tables.scene_names(), splits_file)
    skipped, per_split = {}, {s: [] for s in SPLITS}
    for scene in tables.rows["scene"]:
        name = scene.get("name")
        if name not in split_of:
            continue
        try:
            scene_frames = [tables.frame(sample) for sample in tables.scene_samples(scene)]
        except PrepareDataError as err:
            skipped[name] = f"bad tables: {err}"
            continue
        if len(scene_frames) < frames:
            skipped[name] = f"short: {len(scene_frames)} key frames < {frames} (no window; infos kept)"
        per_split[split_of[name]].append((name, scene_frames))
    infos, scenes = {}, []
    for split, entries in per_split.items():
        all_frames = sorted((f for _, fs in entries for f in fs), key=lambda f: f["info"]["timestamp"])
        infos[split] = [f["info"] for f in all_frames]
        windows, _ = build_windows(infos[split], frames)  # the reader's windows, exactly
        by_scene: dict[str, list[list[int]]] = {}
        for w in windows:
            by_scene.setdefault(all_frames[w[0]]["info"]["scene_token"], []).append(w)
        for name, scene_frames in entries:
            token = scene_frames[0]["info"]["scene_token"] if scene_frames else None
            own = by_scene.get(token, [])
            index = {id(f): i for i, f in enumerate(scene_frames)}
            local = [[index[id(all_frames[i])] for i in w] for w in own]
            scenes.append({"name": name, "split": split, "frames": scene_frames, "windows": local})
    return {"infos": infos, "scenes": scenes, "skipped": skipped}


def _check_args(out: Path, options: PrepareOptions, version: str, grid: LabelGrid, frames: int, past: int) -> None:
    """A rerun into the same ``out`` must define labels the same way (else the files would mix)."""
    defining = {"dataset": options.dataset, "version": version, "classes": options.classes,
                "grid": asdict(grid), "frames": frames, "past": past}
    path = out / "prepare_args.json"
    if path.is_file():
        before = json.loads(path.read_text())
        changed = sorted(k for k in defining
                         if json.dumps(before.get(k), sort_keys=True) != json.dumps(defining[k], sort_keys=True))
        if changed:
            raise ValueError(f"{path}: this output was prepared with other {', '.join(changed)} "
                             f"({', '.join(f'{k}={before.get(k)!r}' for k in changed)}); use another --out")
        return
    _atomic_write(path, (json.dumps(defining, indent=2, sort_keys=True) + "\n").encode())


def _write_infos(out: Path, layout, infos: dict[str, list[dict]], version: str) -> int:
    """The info pickles (OpenOccupancy layout), deterministic bytes; returns bytes written."""
    total = 0
    for split, split_infos in infos.items():
        data = {"infos": split_infos, "metadata": {"version": version}}
        total += _atomic_write(out / layout.info_file.format(split=split),
                               pickle.dumps(data, protocol=PICKLE_PROTOCOL))
    return total


def _link_raw_dirs(root: Path, out: Path, dataset: str) -> None:
    """Make ``<out>`` a usable ``data.root``: link the raw image / LiDAR folders into it."""
    if out.resolve() == root.resolve():
        return
    for name in LINKED_DIRS[dataset]:
        if (root / name).is_dir() and not (out / name).exists():
            os.symlink((root / name).resolve(), out / name, target_is_directory=True)


def _remove_stale_tmp(out: Path) -> None:
    """Temporary files of a killed run (never read, never complete) are removed."""
    for base in (out / "cam4docc", out / "depth"):
        if base.is_dir():
            for tmp in base.rglob(".*.tmp-*"):
                tmp.unlink(missing_ok=True)


def _atomic_write(path: Path, data: bytes) -> int:
    """Write ``data`` to ``path`` via a temporary sibling and ``os.replace``; returns its size."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return len(data)


# ----------------------------------------------------------------------------------- Ray

def _run_tasks(scenes: list[dict], job: SceneJob, options: PrepareOptions, log) -> list[dict]:
    """One Ray task per scene with windows (or depth work), at most ``workers`` in flight."""
    import ray

    if not ray.is_initialized():
        if options.address or os.environ.get("RAY_ADDRESS"):  # a cluster (ray job submit sets RAY_ADDRESS)
            ray.init(address=options.address, log_to_driver=False)
        else:
            ray.init(address="local", num_cpus=options.workers or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False)
    cap = options.workers or max(int(ray.cluster_resources().get("CPU", 1)), 1)
    task = ray.remote(num_cpus=1, max_retries=2)(prepare_scene)
    todo = [s for s in scenes if s["windows"] or job.depth_dir]
    total = sum(len(s["windows"]) for s in todo)
    log(f"prepare: {total} windows in {len(todo)} scenes, {cap} task(s) at a time")
    job_ref = ray.put(job)
    pending, results, done, start, last = {}, [], 0, time.perf_counter(), 0.0
    queue = list(todo)
    while queue or pending:
        while queue and len(pending) < cap:
            scene = queue.pop(0)
            pending[task.remote(scene, job_ref)] = scene["name"]
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_EVERY_S)
        for ref in ready:
            pending.pop(ref)
            result = ray.get(ref)
            results.append(result)
            done += len(result["windows"])
            if result["error"]:
                log(f"prepare: scene {result['scene']} failed after {len(result['windows'])} windows, "
                    f"skipped: {result['error']}")
        now = time.perf_counter()
        if now - last >= PROGRESS_EVERY_S or not (queue or pending):
            last = now
            rate = done / max(now - start, 1e-9)
            eta = (total - done) / rate if rate > 0 else float("nan")
            log(f"prepare: {done}/{total} windows ({100.0 * done / max(total, 1):.0f}%) | "
                f"{rate:.2f} windows/s | ETA {_hms(eta)} | scenes {len(results)}/{len(todo)}")
    return sorted(results, key=lambda r: r["scene"])


def _hms(seconds: float) -> str:
    """``H:MM:SS`` (or ``?``)."""
    if seconds != seconds:
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


# ----------------------------------------------------------------------------------- manifest

def _manifest(options, version, cfg, plan, results, info_bytes, started, elapsed) -> dict:
    """Counts per split, skipped scenes and why, bytes, timings, tool version and arguments."""
    splits = {s: {"scenes": 0, "keyframes": len(plan["infos"][s]), "windows": 0, "written": 0,
                  "verified": 0, "failed_scenes": 0} for s in SPLITS}
    for scene in plan["scenes"]:
        splits[scene["split"]]["scenes"] += 1
        splits[scene["split"]]["windows"] += len(scene["windows"])
    bytes_written, bytes_total, seconds, skipped = {"infos": info_bytes}, {}, [], dict(plan["skipped"])
    for result in results:
        counts = splits[result["split"]]
        for w in result["windows"]:
            counts[w["status"]] += 1
            for kind, n in w["bytes"].items():
                bytes_total[kind] = bytes_total.get(kind, 0) + n
                if w["status"] == "written":
                    bytes_written[kind] = bytes_written.get(kind, 0) + n
                    seconds.append(w["seconds"])
        bytes_total["depth"] = bytes_total.get("depth", 0) + result["depth_bytes"]
        if result["error"]:
            counts["failed_scenes"] += 1
            skipped[result["scene"]] = f"failed: {result['error']}"
    written = sum(c["written"] for c in splits.values())
    return {
        "tool": {"name": "occprophet data prepare", "version": __version__, "python": sys.version.split()[0]},
        "arguments": {**asdict(options), "version": version},
        "grid": {"lower": list(cfg.grid.lower), "upper": list(cfg.grid.upper), "voxel": cfg.grid.label_voxel,
                 "feature_stride": cfg.grid.feature_stride, "past_frames": cfg.model.past_frames,
                 "future_frames": cfg.model.future_frames},
        "splits": splits,
        "skipped_scenes": dict(sorted(skipped.items())),
        "bytes_written": bytes_written,
        "bytes_on_disk": bytes_total,
        "window_seconds_per_core": (sum(seconds) / len(seconds)) if seconds else None,
        "peak_worker_rss_mb": max((r["peak_rss_mb"] for r in results), default=None),
        "started_utc": started.isoformat(timespec="seconds"),
        "elapsed_s": round(elapsed, 3),
        "windows_per_s": round(written / elapsed, 4) if elapsed > 0 else None,
    }

