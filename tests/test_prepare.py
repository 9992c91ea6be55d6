"""``occprophet data prepare`` on a raw nuScenes-format dataset built here (tests/raw_nuscenes.py).

Scene ``scene-0061`` (train, 10 key frames) holds the hand cases; its ego stands still at world
(100, 200, 0) facing +y (yaw 90 deg) and its LiDAR sits at ego (1, 0, 0.5), so a point at LiDAR
(x, y, z) is at world (100 - y, 201 + x, z + 0.5).  The boxes are written in world coordinates
from their LiDAR-frame placement with that formula; the expected voxels below are derived by hand
from the rules (reference §2.2-2.5) on the test grid [-8, 8] x [-8, 8] x [-2, 2] m, 0.5 m voxels
(32 x 32 x 8), flow blocks of 4 (8 x 8 x 2): index = round((p - lower) / 0.5).
``scene-0103`` (val, 8 frames): the ego drives +2 m per frame along world x.  ``scene-0553``
(train) references a missing ego pose: reported and skipped.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from itertools import product
from pathlib import Path

import numpy as np
import pytest
import ray

import occprophet
from occprophet.config import load_config
from occprophet.data.cam4docc import Cam4DOccDataset, collate, read_compact_labels
from occprophet.data.prepare import PrepareOptions, Tables, prepare, record_tracks, semantic_id, window_labels
from occprophet.data.prepare.labels import LabelGrid
from occprophet.data.prepare.splits import scene_splits
from occprophet.data.prepare.tables import PrepareDataError

sys.path.insert(0, str(Path(__file__).parent))
from raw_nuscenes import RawWriter, tok, yaw_quat  # noqa: E402
from waiting import exited, wait_for

# one xdist group per Ray module: its tests share one cluster, on one worker (README)
pytestmark = pytest.mark.xdist_group("ray-prepare")

GRID = {"grid.lower": [-8.0, -8.0, -2.0], "grid.upper": [8.0, 8.0, 2.0], "grid.label_voxel": 0.5,
        "grid.feature_stride": 4}
SHAPE, COARSE = (32, 32, 8), (8, 8, 2)
GRID_ARGS = ["--set=grid.lower=[-8.0,-8.0,-2.0]", "--set=grid.upper=[8.0,8.0,2.0]", "--set=grid.label_voxel=0.5",
             "--set=grid.feature_stride=4"]
N_WINDOWS = 6  # scene-0061: 10 - 6, scene-0103: 8 - 6


def _cfg(root=None):
    extra = {"data.dataset": "nuscenes", "data.root": str(root)} if root else {}
    return load_config("cpu-smoke", {**GRID, **extra})


# ------------------------------------------------------------------------------------ dataset

def _world(x, y, z, yaw=0.0):
    """LiDAR-frame placement in scene-0061 -> world translation and rotation (by hand)."""
    return [100.0 - y, 201.0 + x, z + 0.5], yaw_quat(90.0 + yaw)


def _box(name, cat, x, y, z, size, vis="4"):
    translation, rotation = _world(x, y, z)
    return {"id": name, "category": cat, "visibility": vis, "translation": translation, "size": size,
            "rotation": rotation}


def _hand_boxes(f: int) -> list[dict]:
    """Frame f of scene-0061, in table order (= instance id order).  Sizes are (w, l, h)."""
    car = "vehicle.car"
    out = [_box("A", car, -6 + 1.5 * f, -4, 0, [1, 2, 1]),  # fast: 1.5 m per frame
           _box("B", car, -6 + 0.4 * f, 4, 0, [1, 2, 1]),  # slow: held by the 1 m rule
           _box("C", car, 2, -6, 0, [2, 4, 1.6]),  # parked
           _box("D", "human.pedestrian.adult", -2, 2, 0, [0.6, 0.6, 1.8])]
    if f >= 3:
        out.append(_box("E", car, 5, 5, 0, [1, 2, 1]))  # first seen in the future
    out.append(_box("F", "vehicle.truck", 5, -1, 0, [1, 2, 1], vis="1" if f <= 2 else "4"))  # low-vis newcomer
    out.append(_box("G", car, -5, -1, 0, [1, 2, 1], vis="4" if f == 0 else "1"))  # low-vis, seen before
    out.append(_box("H", car, 3 + 1.5 * f, -3, 0, [1, 2, 1]))  # leaves the range at frame 3
    out.append(_box("I1", "vehicle.truck", -5, -6.5, 0, [1, 2, 1]))  # overlapping pair: I2 drawn later
    out.append(_box("I2", "vehicle.bus.rigid", -4.5, -6.5, 0, [1, 2, 1]))
    out.append(_box("J1", car, -2.75, 6.75, 0.75, [1.5, 4.5, 1.5]))  # flow tie: 32 vs 32 voxels in a block
    out.append(_box("J2", car, -5.75, 6.75, 0.75, [1.5, 0.5, 1.5]))
    out.append(_box("cone", "movable_object.trafficcone", 0, 0, 0, [0.4, 0.4, 1]))  # not a GMO
    return out


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    w = RawWriter(root, "v1.0-mini")
    points = np.array([[10, 0.1, 0, 1, 0], [-10, 0.1, 0, 1, 0]], np.float32)
    w.add_scene("scene-0061", [([100.0, 200.0, 0.0], yaw_quat(90.0))] * 10, [_hand_boxes(f) for f in range(10)],
                images=True, lidar=[points] * 10)
    val_car = {"id": "V", "category": "vehicle.car", "translation": [10.0, 3.0, 0.5], "size": [2, 4, 1.5],
               "rotation": yaw_quat(0)}
    w.add_scene("scene-0103", [([2.0 * f, 0.0, 0.0], yaw_quat(0.0)) for f in range(8)], [[val_car]] * 8,
                images=True, lidar=[points] * 8)
    w.add_scene("scene-0553", [([0.0, 0.0, 0.0], yaw_quat(0.0))] * 8, [[]] * 8)
    w.t["ego_pose"] = [p for p in w.t["ego_pose"] if p["token"] != tok("scene-0553", "LIDAR_TOP", 4)]
    return w.write()


@pytest.fixture(scope="module")
def cluster():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             object_store_memory=80 * 2**20)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _options(raw, out, **extra):
    return PrepareOptions(root=str(raw), out=str(out), version="v1.0-mini", **extra)


@pytest.fixture(scope="module")
def prepared(cluster, raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("prepared")
    manifest = prepare(_cfg(), _options(raw, out, ragged=True, depth=True, workers=2), log=lambda m: None)
    return out, manifest


def _key(scene: str, frame: int) -> str:
    return f"{tok('scene', scene)}_{tok(scene, 'LIDAR_TOP', frame)}"


# ------------------------------------------------------------------------------------ hand cases

def _fill(grid, x, y, z, value):
    grid[x[0]:x[1] + 1, y[0]:y[1] + 1, z[0]:z[1] + 1] = value


B_HELD = {-6.0: (2, 6), -4.8: (4, 8), -3.6: (7, 11)}  # centre x -> x index range (by hand)
B_CENTRE = [-6.0, -6.0, -6.0, -4.8, -4.8, -4.8, -3.6]  # 0.4 m steps, held until > 1 m


def _expected_window0(f: int) -> np.ndarray:
    """Instance ids of window 0 (frames 0-6, present = 2), frame f, derived by hand."""
    g = np.zeros(SHAPE, np.int64)
    _fill(g, (2 + 3 * f, 6 + 3 * f), (7, 9), (3, 5), 1)  # A: x [-7+1.5f, -5+1.5f] m
    _fill(g, B_HELD[B_CENTRE[f]], (23, 25), (3, 5), 2)  # B
    _fill(g, (16, 24), (2, 6), (2, 6), 3)  # C: z [-0.8, 0.8] -> 2.4, 5.6 -> 2, 6
    _fill(g, (11, 13), (19, 21), (2, 6), 4)  # D
    # E (future newcomer) and F (low-visibility newcomer) take no id: G is 5
    _fill(g, (4, 8), (13, 15), (3, 5), 5)  # G
    if f <= 2:  # H: x max 4 + 1.5f > 8 from frame 3 on
        _fill(g, (20 + 3 * f, 24 + 3 * f), (9, 11), (3, 5), 6)
    _fill(g, (4, 8), (2, 4), (3, 5), 7)  # I1
    _fill(g, (5, 9), (2, 4), (3, 5), 8)  # I2 overwrites x 5-8
    _fill(g, (6, 15), (28, 31), (4, 7), 9)  # J1
    _fill(g, (4, 5), (28, 31), (4, 7), 10)  # J2
    return g


def _dense(coords, values, shape=SHAPE):
    g = np.zeros(shape, np.int64)
    g[tuple(coords.T)] = values
    return g


def _compact(out, key):
    return read_compact_labels(out / "cam4docc" / "GMO_compact" / f"{key}.npz", 7, SHAPE, COARSE)


def test_hand_cases_segmentation_and_instances(prepared):
    out, _ = prepared
    labels = _compact(out, _key("scene-0061", 2))
    ragged = {k: np.load(out / "cam4docc" / "GMO" / k / f"{_key('scene-0061', 2)}.npz", allow_pickle=True)["arr_0"]
              for k in ("segmentation", "instance")}
    for f in range(7):
        want = _expected_window0(f)
        coords, cls = labels.seg[f]
        assert np.array_equal(_dense(coords, labels.instance[f]), want), f"frame {f}"
        assert np.array_equal(_dense(coords, cls), (want > 0).astype(np.int64)), f"frame {f}"
        seg_rows, inst_rows = ragged["segmentation"][f], ragged["instance"][f]
        assert np.array_equal(_dense(inst_rows[:, :3], inst_rows[:, 3]), want), f"ragged frame {f}"
        assert np.array_equal(_dense(seg_rows[:, :3], seg_rows[:, 3]), (want > 0).astype(np.int64))


def test_newcomers_enter_when_seen_in_the_observed_frames(prepared):
    """Window 1 (frames 1-7, present = frame 3): E and F are first accepted at its present frame;
    G was only low-visibility there and stays free."""
    out, _ = prepared
    labels = _compact(out, _key("scene-0061", 3))
    region = {"E": (slice(24, 29), slice(25, 28), slice(3, 6)), "F": (slice(24, 29), slice(13, 16), slice(3, 6)),
              "G": (slice(4, 9), slice(13, 16), slice(3, 6))}
    for f in range(7):
        inst = _dense(labels.seg[f][0], labels.instance[f])
        assert (inst[region["G"]] == 0).all()
        for name in ("E", "F"):
            block = inst[region[name]]
            assert (block > 0).all() if f >= 2 else (block == 0).all(), (name, f)


def _reference_flow(inst: list[np.ndarray]) -> dict:
    """The flow rule re-derived independently: per 4^3 block the id with the most voxels wins,
    ties to the smallest value, empty voxels count once each as values below every id; then
    round(centroid at t-1 (t0: at t)) - voxel."""
    coarse = []
    for g in inst:
        c = np.zeros(COARSE, np.int64)
        for bx, by, bz in product(range(8), range(8), range(2)):
            block = g[4 * bx:4 * bx + 4, 4 * by:4 * by + 4, 4 * bz:4 * bz + 4].ravel()
            counts = Counter(int(v) for v in block if v)
            if counts:
                best = max(counts.values())
                c[bx, by, bz] = 0 if best == 1 and (block == 0).any() else min(k for k, n in counts.items() if n == best)
        coarse.append(c)
    flow = {}
    for k in range(1, 11):  # every track of window 0 is recorded from frame 0
        for t in range(7):
            now = np.argwhere(coarse[t] == k)
            ref = now if t == 0 else np.argwhere(coarse[t - 1] == k)
            if len(now) and len(ref):
                for v in now:
                    flow[(t, *map(int, v))] = tuple(np.rint(ref.mean(0)) - v)
    return flow


def test_flow_backward_centripetal_and_mode_tie(prepared):
    out, _ = prepared
    labels = _compact(out, _key("scene-0061", 2))
    got = {(t, *map(int, c)): tuple(v) for t, (coords, vecs) in enumerate(labels.flow) for c, v in zip(coords, vecs)}
    assert got == _reference_flow([_expected_window0(f) for f in range(7)])
    # the J blocks by hand: block x=1 holds 32 voxels of J1 (id 9) and 32 of J2 (id 10): the tie
    # goes to id 9, so J1 owns blocks x 1, 2, 3 (centre 2) and J2 has no flow voxel at all
    for t in range(7):
        assert [got[(t, x, 7, 1)] for x in (1, 2, 3)] == [(1, 0, 0), (0, 0, 0), (-1, 0, 0)]
    ragged = np.load(out / "cam4docc" / "GMO" / "flow" / f"{_key('scene-0061', 2)}.npz", allow_pickle=True)["arr_0"]
    assert {(t, *map(int, r[:3])): tuple(r[3:]) for t in range(7) for r in ragged[t]} == got


def test_mmo_semantic_ids_and_class_rules(raw):
    tables = Tables(raw, "v1.0-mini")
    frames = [tables.frame(s) for s in tables.scene_samples(tables.rows["scene"][0])][:7]
    tracks = record_tracks([f["boxes"] for f in frames], "nuscenes", "mmo", 3)
    assert {t.instance_id: t.semantic_id for t in tracks} == {1: 3, 2: 3, 3: 3, 4: 8, 5: 3, 6: 3, 7: 7, 8: 2,
                                                               9: 3, 10: 3}
    assert semantic_id("human.pedestrian.construction_worker", "nuscenes", "mmo") == 4
    assert semantic_id("vehicle.emergency.police", "nuscenes", "mmo") is None
    assert semantic_id("vehicle.emergency.police", "nuscenes", "gmo") == 1
    for category in ("animal", "movable_object.barrier", "static_object.bicycle_rack"):
        assert semantic_id(category, "nuscenes", "gmo") is None
    assert semantic_id("animal", "lyft", "gmo") == 1 and semantic_id("other_vehicle", "lyft", "mmo") is None


def test_lyft_rules_split_and_no_visibility_filter():
    names = [f"host-a{i:03d}" for i in range(180)]
    split = scene_splits("lyft", "train_data", names)
    assert Counter(split.values()) == {"train": 131, "val": 49}
    assert split["host-a000"] == "val" and split["host-a001"] == "train" and split["host-a179"] == "train"
    box = {"instance_token": "x", "category_name": "car", "visibility_token": "1", "translation": [0.0, 0.0, 0.0],
           "size": [1.0, 2.0, 1.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    late = {**box, "instance_token": "late", "translation": [3.0, 3.0, 0.0]}
    tracks = record_tracks([[box], [box], [box], [box, late]], "lyft", "gmo", 3)
    assert [(t.token, t.timesteps) for t in tracks] == [("x", [0, 1, 2, 3]), ("late", [3])]
    grid = LabelGrid((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), 0.5, SHAPE, 4)
    window = window_labels(tracks, np.eye(4), 4, 3, grid)
    assert set(window.instance[3].tolist()) == {1}  # the future newcomer is recorded but not drawn


# ------------------------------------------------------------------------------------ outputs

INFO_KEYS = {"token", "lidar_path", "lidar_token", "sweeps", "lidar2ego_translation", "lidar2ego_rotation",
             "ego2global_translation", "ego2global_rotation", "prev", "next", "scene_token", "can_bus",
             "timestamp", "lidarseg", "cams"}
CAM_KEYS = {"data_path", "cam_intrinsic", "sensor2lidar_rotation", "sensor2lidar_translation",
            "sensor2ego_rotation", "sensor2ego_translation", "ego2global_rotation", "ego2global_translation"}


def test_info_pickles(prepared):
    out, _ = prepared
    for split, scene, n in (("train", "scene-0061", 10), ("val", "scene-0103", 8)):
        data = pickle.loads((out / f"nuscenes_occ_infos_{split}.pkl").read_bytes())
        infos = data["infos"]
        assert data["metadata"] == {"version": "v1.0-mini"} and len(infos) == n
        assert [i["timestamp"] for i in infos] == sorted(i["timestamp"] for i in infos)
        assert {i["scene_token"] for i in infos} == {tok("scene", scene)}
        for info in infos:
            assert INFO_KEYS <= set(info) and len(info["cams"]) == 6
            assert all(CAM_KEYS <= set(cam) for cam in info["cams"].values())
        front = infos[0]["cams"]["CAM_FRONT"]  # camera at ego (1.5, 0, 1.5), LiDAR at (1, 0, 0.5)
        assert np.allclose(front["sensor2lidar_translation"], [0.5, 0.0, 1.0])
        assert np.allclose(front["sensor2lidar_rotation"], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
        assert infos[1]["prev"] == infos[0]["token"] and infos[-1]["next"] == ""
        assert len(infos[3]["sweeps"]) == 3  # earlier LIDAR_TOP sample_data, mmdet3d-style


def test_manifest_counts_skips_bytes(prepared):
    out, manifest = prepared
    assert json.loads((out / "prepare_manifest.json").read_text()) == json.loads(json.dumps(manifest))
    assert manifest["splits"]["train"] == {"scenes": 1, "keyframes": 10, "windows": 4, "written": 4,
                                           "verified": 0, "failed_scenes": 0}
    assert manifest["splits"]["val"]["windows"] == 2 and manifest["splits"]["val"]["keyframes"] == 8
    reason = manifest["skipped_scenes"]["scene-0553"]
    assert "ego_pose.json" in reason and tok("scene-0553", "LIDAR_TOP", 4) in reason
    compact = sum(p.stat().st_size for p in (out / "cam4docc" / "GMO_compact").glob("*.npz"))
    assert manifest["bytes_written"]["compact"] == compact and len(list((out / "depth").glob("*.npz"))) == 18
    assert manifest["tool"]["version"] == occprophet.__version__
    assert manifest["arguments"]["ragged"] is True and manifest["arguments"]["workers"] == 2


def test_depth_targets_by_hand(prepared):
    """LiDAR (10, 0.1, 0) = ego (11, 0.1, 0.5) -> CAM_FRONT (at ego (1.5, 0, 1.5), looking +x) camera
    coordinates (-0.1, 1.0, 9.5) -> pixel (u, v) = (16 - 2/9.5, 8 + 20/9.5) = (15.8, 10.1): row 10,
    col 15, depth 9.5; LiDAR (-10, 0.1, 0) -> CAM_BACK (0.1, 1.0, 10.5) -> (16.2, 9.9): row 9, col 16."""
    out, _ = prepared
    with np.load(out / "depth" / f"{tok('scene-0061', 'LIDAR_TOP', 0)}.npz") as z:
        assert z["CAM_FRONT"].tolist() == [[10.0, 15.0, 9.5]]
        assert z["CAM_BACK"].tolist() == [[9.0, 16.0, 10.5]]
        assert z["CAM_FRONT_LEFT"].shape == (0, 3)


def test_reader_round_trip(prepared):
    out, _ = prepared
    cfg = _cfg(out)
    train = Cam4DOccDataset(cfg, "train", limit=0)
    assert len(train) == 4 and train.label_root == out / "cam4docc"
    batch = collate([train[0], train[1]])
    assert batch["occupancy"].shape == (2, 7) + SHAPE and batch["images"].shape[:3] == (2, 3, 6)
    assert np.array_equal(batch["occupancy"][0].numpy(), np.stack([_expected_window0(f) > 0 for f in range(7)]))
    assert batch["flow_valid"][0].sum() > 0 and "depth" in batch
    ragged = Cam4DOccDataset(cfg, "train", limit=0, label_format="ragged")[0]  # upstream's files, same labels
    for key in ("occupancy", "flow", "flow_valid"):
        assert np.array_equal(ragged[key].numpy(), batch[key][0].numpy()), key
    val = Cam4DOccDataset(cfg, "val", limit=0)
    motion = val[0]["ego_motion"].numpy()  # the ego drives +2 m per frame: points move -2 m in x
    assert np.allclose(motion[0], [[1, 0, 0, -2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-5)
    assert np.allclose(motion[6], np.eye(4))



def _depth_targets(root: Path, image_size: list[int]) -> list[np.ndarray]:
    cfg = load_config("cpu-smoke", {**GRID, "data.dataset": "nuscenes", "data.root": str(root),
                                    "cameras.image_size": image_size})
    ds = Cam4DOccDataset(cfg, "train", limit=0, augment=False, depth=True)
    return [ds[i]["depth"].numpy() for i in range(len(ds))]


def test_reader_uses_prepared_depth_targets(prepared, tmp_path):
    """The reader maps ``depth/<lidar_token>.npz`` through img_aug instead of projecting the sweep:
    read once from a copy without the LiDAR sweeps (prepared files only) and once from a copy
    without the depth files (LiDAR only).  At 32x32 the 16x32 images keep their scale (img_aug
    shifts by whole pixels), so the two paths give identical targets; the 32x64 default enlarges
    2x, where a prepared point, known to its original pixel only, may land one network pixel off."""
    out, _ = prepared
    prepared_only, lidar_only = tmp_path / "prepared_only", tmp_path / "lidar_only"
    shutil.copytree(out, prepared_only)  # follows the samples/ link: a private copy to prune
    shutil.rmtree(prepared_only / "samples" / "LIDAR_TOP")
    shutil.copytree(out, lidar_only, symlinks=True)
    shutil.rmtree(lidar_only / "depth")
    for image_size in ([32, 32], [32, 64]):
        from_files, from_lidar = _depth_targets(prepared_only, image_size), _depth_targets(lidar_only, image_size)
        assert len(from_files) == 4 and all((d > 0).sum() == 2 * 3 for d in from_lidar)  # 2 points, 3 frames
        for a, b in zip(from_files, from_lidar):
            if image_size == [32, 32]:
                assert np.array_equal(a, b)
            else:
                assert sorted(a[a > 0]) == sorted(b[b > 0])  # the same depths (float32 both ways) ...
                for index in zip(*np.nonzero(a)):  # ... each within one pixel of the projected one
                    t, c, row, col = index
                    assert b[t, c, max(row - 1, 0):row + 2, max(col - 1, 0):col + 2].max() == a[index]

def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.is_symlink() and p.name != "prepare_manifest.json"
            and not any(part == "samples" for part in p.relative_to(root).parts)}


def test_one_worker_and_two_workers_write_identical_bytes(prepared, raw, tmp_path):
    out, _ = prepared
    prepare(_cfg(), _options(raw, tmp_path, ragged=True, depth=True, workers=1), log=lambda m: None)
    one, two = _files(tmp_path), _files(out)
    assert one.keys() == two.keys() and len(one) > 40
    assert [k for k in one if one[k] != two[k]] == []


def test_rerun_verifies_and_rejects_other_label_args(prepared, raw):
    out, _ = prepared
    before = {p: p.stat().st_mtime_ns for p in (out / "cam4docc").rglob("*.npz")}
    manifest = prepare(_cfg(), _options(raw, out, ragged=True, depth=True, workers=2), log=lambda m: None)
    assert sum(s["verified"] for s in manifest["splits"].values()) == N_WINDOWS
    assert sum(s["written"] for s in manifest["splits"].values()) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "cam4docc").rglob("*.npz")} == before
    with pytest.raises(ValueError, match="classes"):
        prepare(_cfg(), _options(raw, out, classes="mmo"), log=lambda m: None)


def test_kill_and_rerun(cluster, prepared, raw, tmp_path):
    """A real ``occprophet data prepare`` process, killed mid-way, then rerun: finished windows
    are verified, not redone; nothing half-written is left.  The killed process runs its own
    embedded Ray in its process group, so the kill takes its scene task with it (on a shared
    cluster the task of a dead driver runs on until Ray reaps the job, racing the rerun)."""
    out = tmp_path / "killed"
    compact = out / "cam4docc" / "GMO_compact"
    cmd = [sys.executable, "-m", "occprophet.cli", "data", "prepare", "--root", str(raw), "--out", str(out),
           "--version", "v1.0-mini", "--preset", "cpu-smoke", *GRID_ARGS, "--workers", "1",
           "--pace-s", "0.5"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
                            env=env)
    wait_for("the first run to have written 2 label windows",
             lambda: len(list(compact.glob("*.npz"))) >= 2, died=exited(proc, "`data prepare`"),
             log=lambda: proc.stderr.read().decode(errors="replace")[-2000:]
             if proc.poll() is not None else "", poll_s=0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    stable, last = 0, None
    while stable < 10:  # until the killed run's task has stopped writing
        now = sorted(p.name for p in compact.glob("*"))
        stable, last = (stable + 1 if now == last else 0), now
        time.sleep(0.1)
    done = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in compact.glob("*.npz")}
    assert 2 <= len(done) < N_WINDOWS, proc.stderr.read().decode()[-2000:]
    manifest = prepare(_cfg(), _options(raw, out, workers=2), log=lambda m: None)
    assert sum(s["verified"] for s in manifest["splits"].values()) == len(done)
    assert sum(s["written"] for s in manifest["splits"].values()) == N_WINDOWS - len(done)
    assert {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in done} == done
    assert [p.name for p in out.rglob(".*tmp*")] == []
    mine = {p.name: p.read_bytes() for p in compact.glob("*.npz")}
    theirs = {p.name: p.read_bytes() for p in (prepared[0] / "cam4docc" / "GMO_compact").glob("*.npz")}
    assert len(mine) == N_WINDOWS and mine == theirs  # the same labels as the uninterrupted run


def test_bad_input_errors(raw, tmp_path):
    (tmp_path / "v1.0-mini").mkdir()
    (tmp_path / "v1.0-mini" / "scene.json").write_text("[]")
    with pytest.raises(FileNotFoundError) as err:
        Tables(tmp_path, "v1.0-mini")
    assert err.value.filename.endswith("sample.json")
    (tmp_path / "v1.0-mini" / "sample.json").write_text("{not json")
    with pytest.raises(PrepareDataError, match="sample.json"):
        Tables(tmp_path, "v1.0-mini")
    with pytest.raises(ValueError, match="--splits"):
        scene_splits("nuscenes", "v1.0-custom", ["scene-0001"])
    bad = tmp_path / "splits.json"
    bad.write_text('{"train": ["scene-9999"]}')
    with pytest.raises(ValueError, match="scene-9999"):
        scene_splits("nuscenes", "v1.0-custom", ["scene-0001"], bad)
    with pytest.raises(FileNotFoundError):
        Tables(raw, "v1.0-trainval")


def test_scene_task_reports_a_failure_and_keeps_finished_windows(raw, tmp_path):
    """The Ray task body, called directly: window 2 (present = frame 4) has a broken info, so
    windows 0 and 1 are written, the error is returned (naming the window), and nothing raises."""
    from occprophet.data.prepare.scene import SceneJob, prepare_scene

    tables = Tables(raw, "v1.0-mini")
    frames = [tables.frame(s) for s in tables.scene_samples(tables.rows["scene"][0])]
    del frames[4]["info"]["ego2global_rotation"]
    grid = LabelGrid((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), 0.5, SHAPE, 4)
    job = SceneJob(grid, 7, 3, "nuscenes", "gmo", str(tmp_path / "cam4docc" / "GMO"), False, None, str(raw), 3)
    windows = [list(range(s, s + 7)) for s in range(4)]
    result = prepare_scene({"name": "scene-0061", "split": "train", "frames": frames, "windows": windows}, job)
    assert [w["status"] for w in result["windows"]] == ["written", "written"]
    assert result["error"].startswith("window 4 ") and "KeyError" in result["error"]
    assert "ego2global_rotation" in result["error"]
    assert sorted(p.name for p in (tmp_path / "cam4docc" / "GMO_compact").iterdir()) == \
        sorted(f"{_key('scene-0061', f)}.npz" for f in (2, 3))


def test_lyft_layout_end_to_end(cluster, tmp_path):
    """Lyft's nuScenes-shaped release (tables in train_data/, images/*.jpeg, lidar/*.bin, flat
    category names, no visibility): infos, labels and the Lyft reader; split from a file."""
    root, out = tmp_path / "lyft", tmp_path / "out"
    w = RawWriter(root, "train_data", lyft=True)
    car = [{"id": "c", "category": "car", "translation": [4.0, 1.0, 0.5], "size": [2, 4, 1.5],
            "rotation": yaw_quat(0)}]
    w.add_scene("host-a101-lidar0", [([0.0, 0.0, 0.0], yaw_quat(0.0))] * 8, [car] * 8, images=True)
    w.write()
    (tmp_path / "splits.json").write_text('{"train": ["host-a101-lidar0"]}')
    cfg = load_config("cpu-smoke", {**GRID, "data.dataset": "lyft", "data.root": str(out)})
    manifest = prepare(cfg, PrepareOptions(root=str(root), out=str(out), dataset="lyft", workers=1,
                                           splits_file=str(tmp_path / "splits.json")), log=lambda m: None)
    assert manifest["arguments"]["version"] == "train_data" and manifest["splits"]["train"]["written"] == 2
    ds = Cam4DOccDataset(cfg, "train", limit=0)
    sample = ds[0]
    # the car at world (4, 1, 0.5), ego at the origin, LiDAR at ego (1, 0, 0.5): LiDAR centre (3, 1, 0);
    # x [1, 5] -> 18..26, y [0, 2] -> 16..20, z [-0.75, 0.75] -> 2.5, 5.5 -> 2, 6 (round half to even)
    occupied = np.argwhere(sample["occupancy"][2].numpy() == 1)
    assert occupied.min(0).tolist() == [18, 16, 2] and occupied.max(0).tolist() == [26, 20, 6]
    assert len(ds) == 2 and (out / "lyft_occ_infos_train.pkl").is_file()
