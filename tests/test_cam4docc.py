"""Cam4DOcc readers, the exporter and the image transforms.

The synthetic world is exported in the Cam4DOcc layout and read back with the real-data reader;
everything but the JPEG-coded images must come back exactly.
"""

from __future__ import annotations

import math
import pickle
import shutil

import cv2
import numpy as np
import pytest
import torch

from occprophet.config import load_config
from occprophet.data.batch import CAMERA_KEYS, IMAGE_MEAN, IMAGE_STD
from occprophet.data.cam4docc import (FINE_GMO, FINE_GSO, Cam4DOccDataError, Cam4DOccDataset,
                                      build_windows, collate, fine_class_map, fine_to_present,
                                      frame_to_frame, label_key, load_infos, matrix_to_quaternion,
                                      quaternion_to_matrix, read_ragged_labels, write_ragged)
from occprophet.data.export import export_cam4docc, export_synthetic
from occprophet.data.transforms import (ImageAug, augmentation_rng, draw_augmentation, normalise,
                                        normalise_into, resize_crop)

torch.set_num_threads(1)
SMOKE = {"data.train_sequences": 4, "data.val_sequences": 2}
TENSORS = ("images", "intrinsics", "cam_to_ego", "img_aug", "ego_motion", "occupancy", "flow", "flow_valid")


def _cfg(**extra):
    return load_config("cpu-smoke", {**SMOKE, **extra})


def _reader_cfg(root, **extra):
    return _cfg(**{"data.dataset": "nuscenes", "data.root": str(root), **extra})


@pytest.fixture(scope="module")
def synthetic():
    from occprophet.data.synthetic import SyntheticDataset

    cfg = _cfg()
    return {split: [SyntheticDataset(cfg, split)[i] for i in range(n)]
            for split, n in (("train", 4), ("val", 2))}


@pytest.fixture(scope="module")
def export_root(tmp_path_factory, synthetic):
    root = tmp_path_factory.mktemp("cam4docc")
    cfg = _cfg()
    for split, samples in synthetic.items():
        report = export_cam4docc(samples, cfg, root, split)
        assert report["scenes"] == len(samples) and report["keyframes"] == 7 * len(samples)
    return root


@pytest.fixture()
def scratch(export_root, tmp_path):
    """A private copy of the export that a test may damage."""
    root = tmp_path / "data"
    shutil.copytree(export_root, root)
    return root


# ------------------------------------------------------------------------------ (1) round trip

@pytest.mark.parametrize("split", ["train", "val"])
def test_round_trip_matches_synthetic(export_root, synthetic, split):
    ds = Cam4DOccDataset(_reader_cfg(export_root), split, augment=False)
    assert len(ds) == len(synthetic[split])
    assert ds.skipped["short_scenes"] == {} and ds.skipped["bad_windows"] == {}
    for want, got in zip(synthetic[split], (ds[i] for i in range(len(ds)))):
        for key in ("occupancy", "flow_valid"):
            assert got[key].dtype == want[key].dtype and torch.equal(got[key], want[key]), key
        for key in ("flow", "intrinsics", "cam_to_ego", "img_aug"):
            assert got[key].shape == want[key].shape
            torch.testing.assert_close(got[key], want[key], rtol=0, atol=1e-5)
        torch.testing.assert_close(got["ego_motion"], want["ego_motion"], rtol=0, atol=1e-5)
        assert torch.equal(got["ego_motion"][-1], torch.eye(4))
        err = (got["images"] - want["images"]).abs()
        assert got["images"].shape == want["images"].shape
        assert err.mean() < 0.05 and err.max() < 0.5  # normalised units: ~3 / ~30 grey levels
        assert got["dataset"] == "nuscenes" and isinstance(got["sequence_id"], str)
    batch = collate([ds[0], ds[1]])
    assert batch["images"].shape[0] == 2 and batch["present_token"] == [ds[0]["present_token"],
                                                                          ds[1]["present_token"]]


def test_training_cache_compact_labels_and_420_jpegs(tmp_path, synthetic, export_root):
    """The cache flavour (``data synth --jpeg-quality 95 --jpeg-chroma 420 --labels compact``):
    labels exact, images a bit further from the source than the default export's, smaller files."""
    cfg = _cfg()
    report = export_cam4docc(synthetic["val"], cfg, tmp_path, "val", label_formats=("compact",),
                             write_instance=False, jpeg_quality=95, jpeg_chroma="420")
    assert report["bytes"]["ragged"] == 0 and not (tmp_path / "cam4docc" / "GMO").exists()
    fine = Cam4DOccDataset(_reader_cfg(export_root), "val", augment=False)
    ds = Cam4DOccDataset(_reader_cfg(tmp_path), "val", augment=False)
    assert len(ds) == len(synthetic["val"])
    errors = []
    for i, want in enumerate(synthetic["val"]):
        got = ds[i]
        for key in ("occupancy", "flow_valid", "flow"):
            assert torch.equal(got[key], want[key]), key
        errors.append(((got["images"] - want["images"]).abs().mean(),
                       (fine[i]["images"] - want["images"]).abs().mean()))
    # normalised units: 0.12 ~ 7 grey levels (measured 0.07-0.08 on these noisy 32x64 images)
    assert all(e420 < 0.12 and e444 < e420 for e420, e444 in errors)
    with pytest.raises(ValueError, match="jpeg_chroma"):
        export_cam4docc(synthetic["val"], cfg, tmp_path / "x", "val", jpeg_chroma="422")


def test_round_trip_lyft_layout_and_lidar_mount(tmp_path, synthetic):
    """Lyft layout (images/, GMO_lyft) and a non-identity lidar2ego: the ego-motion formula still
    reproduces the sample's motion and cam_to_ego comes back as camera -> LiDAR."""
    cfg = _cfg(**{"data.frame_rate_hz": 5.0})
    c, s = math.cos(0.3), math.sin(0.3)
    mount = np.array([[c, -s, 0, 0.9], [s, c, 0, -0.2], [0, 0, 1, 1.8], [0, 0, 0, 1.0]])
    export_cam4docc(synthetic["train"][:2], cfg, tmp_path, "train", dataset="lyft", lidar2ego=mount)
    assert (tmp_path / "lyft_occ_infos_train.pkl").is_file()
    assert any((tmp_path / "images").glob("*.jpeg"))
    ds = Cam4DOccDataset(_cfg(**{"data.dataset": "lyft", "data.frame_rate_hz": 5.0}), "train",
                         root=tmp_path, augment=False)
    for want, got in zip(synthetic["train"][:2], (ds[0], ds[1])):
        torch.testing.assert_close(got["ego_motion"], want["ego_motion"], rtol=0, atol=1e-5)
        torch.testing.assert_close(got["cam_to_ego"], want["cam_to_ego"], rtol=0, atol=1e-5)
        assert torch.equal(got["occupancy"], want["occupancy"])


def _hand_sample(cfg, rng, motions):
    """A contract sample with random 3-class labels and the given motions (no images needed)."""
    s, t = 7, cfg.model.past_frames
    n = cfg.cameras.num_cameras
    h, w = cfg.cameras.image_size
    from occprophet.data.rig import surround_rig

    k, e = surround_rig(cfg.cameras.names, (h, w))
    occ = (rng.random((s,) + cfg.grid.label_shape) < 0.05).astype(np.uint8)
    occ[rng.random(occ.shape) < 0.03] = 2
    return {
        "images": torch.zeros(t, n, 3, h, w),
        "intrinsics": torch.as_tensor(k, dtype=torch.float32).expand(t, n, 3, 3).clone(),
        "cam_to_ego": torch.as_tensor(e, dtype=torch.float32).expand(t, n, 4, 4).clone(),
        "img_aug": torch.eye(3).expand(t, n, 3, 3).clone(),
        "ego_motion": torch.as_tensor(np.stack(motions), dtype=torch.float32),
        "occupancy": torch.from_numpy(occ),
        "flow": torch.zeros((s, 3) + cfg.grid.feature_shape),
        "flow_valid": torch.zeros((s,) + cfg.grid.feature_shape, dtype=torch.bool),
        "sequence_id": "hand-0", "present_token": "hand-0-t", "dataset": "hand",
    }


@pytest.mark.parametrize("task", ["fine-gmo+fine-gso", "inflated-gmo+fine-gso", "fine-gmo"])
def test_fine_labels_round_trip(tmp_path, task):
    """nuScenes-Occupancy files are per key frame in its own grid: with 90-degree yaws and any
    translation the voxel lattice maps onto itself, so every present voxel that stays inside the
    other frame's grid must come back exactly; the rest is dropped (not clipped)."""
    classes = 2 if task == "fine-gmo" else 3
    cfg = _cfg(**{"data.task": task, "model.num_classes": classes})
    rng = np.random.default_rng(0)
    motions = []
    for k in range(6):
        yaw = math.pi / 2 * (k % 3 == 1)
        m = np.eye(4)
        m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        m[:3, 3] = rng.uniform(-3, 3, 3) * [1, 1, 0.1]
        motions.append(m)
    motions.append(np.eye(4))
    sample = _hand_sample(cfg, rng, motions)
    if classes == 2:
        sample["occupancy"][sample["occupancy"] == 2] = 0
    export_cam4docc([sample], cfg, tmp_path, "train")
    got = Cam4DOccDataset(_reader_cfg(tmp_path, **{"data.task": task, "model.num_classes": classes}),
                          "train", augment=False)[0]["occupancy"].numpy()
    want = sample["occupancy"].numpy()
    # where does each present voxel centre sit in frame f's grid?
    g = cfg.grid
    shape = np.asarray(g.label_shape)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    centres = np.asarray(g.lower) + (idx + 0.5) * g.label_voxel
    to_present = [np.eye(4)] * 7
    for f in (1, 0):
        to_present[f] = to_present[f + 1] @ motions[f].astype(np.float32).astype(np.float64)
    for f in range(3, 7):
        to_present[f] = to_present[f - 1] @ np.linalg.inv(motions[f - 1].astype(np.float32).astype(np.float64))
    assert np.array_equal(got[2], want[2])
    for f in range(7):
        in_f = np.linalg.inv(to_present[f])
        q = np.floor((centres @ in_f[:3, :3].T + in_f[:3, 3] - np.asarray(g.lower)) / g.label_voxel)
        inside = np.all((q >= 0) & (q < shape), axis=1).reshape(want[f].shape)
        assert inside.mean() > 0.3
        assert np.array_equal(got[f][inside], want[f][inside]), f
        # outside: dropped, not piled on the border (the inflated overlay is present-frame data)
        outside = (want[f] == 1) if task.startswith("inflated") else np.zeros_like(want[f])
        assert np.array_equal(got[f][~inside], outside[~inside]), f


def test_fine_vote_and_class_maps():
    lut2, lut3 = fine_class_map(2), fine_class_map(3)
    assert sorted(np.nonzero(lut2)[0]) == [2, 3, 4, 5, 6, 7, 9, 10]
    assert sorted(np.nonzero(lut3 == 1)[0]) == list(FINE_GMO)
    assert sorted(np.nonzero(lut3 == 2)[0]) == list(FINE_GSO)
    assert lut3[0] == lut3[12] == lut3[17] == lut3[18] == lut3[255] == 0
    # translation by 2 voxels (+ a bit) in x; voxel (5,5,2) votes 4,4,15 -> 4; (6,5,2) a tie 15/4 -> 4
    # (smallest id); (7,5,2) noise vs 15 -> 15 (noise counts as 255 and loses the tie)
    coords = np.array([[3, 5, 2]] * 3 + [[4, 5, 2]] * 2 + [[5, 5, 2]] * 2 + [[31, 0, 0]])
    cls = np.array([4, 4, 15, 15, 4, 0, 15, 4])
    m = np.eye(4)
    m[0, 3] = 2 * 0.8 + 0.1
    out, raw = fine_to_present(coords, cls, m, (-12.8, -12.8, -2.0), 0.8, (32, 32, 8))
    assert out.tolist() == [[5, 5, 2], [6, 5, 2], [7, 5, 2]]  # (33, 0, 0) left the grid: dropped
    assert raw.tolist() == [4, 4, 15]


# ------------------------------------------------------------------------------ (2) formats

def test_ragged_and_compact_give_identical_samples(export_root):
    cfg = _reader_cfg(export_root)
    ragged = Cam4DOccDataset(cfg, "train", label_format="ragged", augment=False)
    compact = Cam4DOccDataset(cfg, "train", label_format="compact", augment=False)
    for i in range(len(ragged)):
        a, b = ragged[i], compact[i]
        for key in TENSORS:
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
    seg = export_root / "cam4docc" / "GMO" / "segmentation"
    comp = export_root / "cam4docc" / "GMO_compact"
    assert sum(p.stat().st_size for p in comp.glob("*.npz")) * 4 < sum(
        p.stat().st_size for p in seg.glob("*.npz"))
    # compact files load without pickle
    for p in comp.glob("*.npz"):
        with np.load(p, allow_pickle=False) as z:
            assert all(z[k].dtype != object for k in z.files)


def test_ragged_reader_accepts_regular_arrays(tmp_path):
    """np.savez of equal-length frames makes one (S, N, 4) array instead of an object array."""
    rows = np.array([[1, 2, 3, 1], [4, 5, 6, 1]])
    np.savez(tmp_path / "seg.npz", np.stack([rows] * 7))
    write_ragged(tmp_path / "flow.npz", [np.zeros((0, 6), np.float32)] * 7)
    labels = read_ragged_labels(tmp_path / "seg.npz", tmp_path / "flow.npz", 7, (32, 32, 8), (16, 16, 4))
    assert all(c.tolist() == [[1, 2, 3], [4, 5, 6]] and cl.tolist() == [1, 1] for c, cl in labels.seg)


# ------------------------------------------------------------------------------ (3) windows

def _infos(lengths: dict[str, int], start: int = 0) -> list[dict]:
    infos, t = [], start
    for scene, n in lengths.items():
        for k in range(n):
            infos.append({"scene_token": scene, "timestamp": t, "token": f"{scene}-{k}"})
            t += 500_000
        t += 10_000_000
    return infos


def test_window_count_formula():
    lengths = {"a": 10, "b": 7, "short": 3, "d": 8}
    infos = _infos(lengths)
    shuffled = sorted(infos, key=lambda i: hash(i["token"]))
    windows, report = build_windows(sorted(shuffled, key=lambda i: i["timestamp"]), 7)
    assert len(windows) == 4 + 1 + 0 + 2 == 25 - 6 * 3  # keyframes of long scenes - 6 * long scenes
    assert report["short_scenes"] == {"short": 3} and report["scenes"] == 4 and report["keyframes"] == 28
    assert all(len({infos[i]["scene_token"] for i in w}) == 1 and w == list(range(w[0], w[0] + 7))
               for w in windows)
    # full nuScenes sizes: 700 train scenes / 28130 key frames, 150 val scenes / 6019 key frames
    for scenes, keyframes, want in ((700, 28130, 23930), (150, 6019, 5119)):
        extra = keyframes - 40 * scenes
        lengths = {f"s{i}": 40 + (i < extra) for i in range(scenes)}
        assert len(build_windows(_infos(lengths), 7)[0]) == want == keyframes - 6 * scenes


def test_dataset_reports_short_scene(scratch):
    path = scratch / "nuscenes_occ_infos_train.pkl"
    data = pickle.loads(path.read_bytes())
    scenes = list(dict.fromkeys(i["scene_token"] for i in data["infos"]))
    data["infos"] = [i for i in data["infos"] if not (i["scene_token"] == scenes[1] and i["frame_idx"] >= 5)]
    path.write_bytes(pickle.dumps(data))
    ds = Cam4DOccDataset(_reader_cfg(scratch), "train", augment=False)
    assert len(ds) == 3 and ds.skipped["short_scenes"] == {scenes[1]: 5}
    assert "1 short scenes" in ds.summary()
    assert Cam4DOccDataset(_reader_cfg(scratch), "train", limit=2).__len__() == 2


def test_motion_beyond_window(tmp_path):
    """Upstream: the last window frame gets the motion to the next key frame of the scene."""
    rng = np.random.default_rng(1)
    infos = []
    for k in range(8):
        q = matrix_to_quaternion(quaternion_to_matrix(rng.normal(size=4)))
        infos.append({"token": f"t{k}", "lidar_token": f"l{k}", "scene_token": "s", "timestamp": k,
                      "lidar2ego_translation": [0.9, 0.0, 1.8], "lidar2ego_rotation": [1.0, 0, 0, 0],
                      "ego2global_translation": rng.normal(size=3) * 10, "ego2global_rotation": q,
                      "cams": {}})
    (tmp_path / "nuscenes_occ_infos_train.pkl").write_bytes(pickle.dumps({"infos": infos, "metadata": {}}))
    cfg = _reader_cfg(tmp_path)
    plain = Cam4DOccDataset(cfg, "train", limit=0)
    upstream = Cam4DOccDataset(cfg, "train", limit=0, motion_beyond_window=True)
    assert len(plain) == 2
    np.testing.assert_allclose(plain._ego_motion(0)[:6], upstream._ego_motion(0)[:6])
    assert np.array_equal(plain._ego_motion(0)[6], np.eye(4))
    np.testing.assert_allclose(upstream._ego_motion(0)[6], frame_to_frame(infos[6], infos[7]), atol=1e-5)
    assert np.array_equal(upstream._ego_motion(1)[6], np.eye(4))  # end of the scene
    for k in range(6):  # k -> k+1 composed with its inverse
        back = frame_to_frame(infos[k + 1], infos[k]) @ plain._ego_motion(0)[k]
        np.testing.assert_allclose(back, np.eye(4), atol=1e-5)


# ------------------------------------------------------------------------------ (4) errors

def _present(ds, i=0):
    return ds.window_infos(i)[ds.past - 1]


def test_missing_info_pickle(tmp_path):
    with pytest.raises(FileNotFoundError, match="nuscenes_occ_infos_val.pkl"):
        Cam4DOccDataset(_reader_cfg(tmp_path), "val")


def test_missing_image(scratch):
    ds = Cam4DOccDataset(_reader_cfg(scratch), "train", augment=False)
    image = ds.image_path(ds.window_infos(1)[0]["cams"]["CAM_BACK"])
    image.unlink()
    with pytest.raises(FileNotFoundError, match=image.name) as err:
        ds[1]
    assert err.value.filename == str(image)
    skip = Cam4DOccDataset(_reader_cfg(scratch), "train", augment=False, on_error="skip")
    assert len(skip) == 3 and len(skip.skipped["missing_files"]) == 1
    assert str(image) in next(iter(skip.skipped["missing_files"].values()))[0]


def test_occupancy_input_reads_no_image(scratch, export_root):
    """``model.input: occupancy`` (the world-model setting) reads labels and ego motion only: it
    trains on a root without a single image, with the same labels as the camera reader."""
    camera = Cam4DOccDataset(_reader_cfg(export_root), "train", augment=False)[1]
    images = list(scratch.rglob("*.jpg"))
    assert len(images) == (4 + 2) * 3 * 6    # (train + val) sequences x observed frames x cameras
    for image in images:
        image.unlink()
    cfg = _reader_cfg(scratch, **{"model.input": "occupancy"})
    ds = Cam4DOccDataset(cfg, "train", on_error="skip")
    assert len(ds) == 4 and not ds.skipped["missing_files"]
    sample = ds[1]
    assert not {*CAMERA_KEYS, "depth"} & sample.keys()
    for key in ("ego_motion", "occupancy", "flow", "flow_valid"):
        assert torch.equal(sample[key], camera[key]), key
    from occprophet.model import build_model

    batch = collate([sample, ds[2]])
    assert build_model(cfg.model, cfg.grid, cfg.cameras)(batch)["occupancy"].shape[:2] == (2, cfg.model.output_frames)


def test_missing_label_file(scratch):
    ds = Cam4DOccDataset(_reader_cfg(scratch), "train", label_format="ragged")
    seg = ds.label_paths(_present(ds, 2))["segmentation"]
    seg.unlink()
    with pytest.raises(FileNotFoundError, match=seg.name):
        ds[2]
    compact = Cam4DOccDataset(_reader_cfg(scratch), "train", label_format="compact")
    path = compact.label_paths(_present(compact, 0))["compact"]
    path.unlink()
    with pytest.raises(FileNotFoundError, match=path.name):
        compact[0]
    # auto falls back to the ragged file when the compact one is absent
    auto = Cam4DOccDataset(_reader_cfg(scratch), "train")
    assert torch.equal(auto[0]["occupancy"], ds[0]["occupancy"])


def test_corrupt_image(scratch):
    ds = Cam4DOccDataset(_reader_cfg(scratch), "train", augment=False, on_error="skip")
    image = ds.image_path(ds.window_infos(0)[2]["cams"]["CAM_FRONT"])
    image.write_bytes(b"\xff\xd8 this is not a jpeg")
    strict = Cam4DOccDataset(_reader_cfg(scratch), "train")
    with pytest.raises(Cam4DOccDataError, match=image.name) as err:
        strict[0]
    assert isinstance(err.value, ValueError) and "decode" in str(err.value)
    sample = ds[0]  # skip mode: replaced by the next good window, and reported
    assert sample["sequence_id"] == label_key(_present(ds, 1))
    assert image.name in next(iter(ds.skipped["bad_windows"].values()))


def test_wrong_label_shape_and_extent(scratch):
    ds = Cam4DOccDataset(_reader_cfg(scratch), "train", label_format="ragged")
    seg = ds.label_paths(_present(ds, 3))["segmentation"]
    write_ragged(seg, [np.zeros((5, 3), np.int64)] * 7)
    with pytest.raises(ValueError, match=rf"{seg.name}.*shape \(5, 3\)"):
        ds[3]
    rows = np.array([[0, 0, 0, 1], [40, 3, 2, 1]])
    write_ragged(seg, [rows] * 7)
    with pytest.raises(ValueError, match=rf"{seg.name}.*x index extent \[0, 40\] outside the grid \[0, 32\)"):
        ds[3]
    write_ragged(seg, [rows[:1]] * 5)
    with pytest.raises(ValueError, match=rf"{seg.name}.*5 frames, expected 7"):
        ds[3]
    flow = ds.label_paths(_present(ds, 3))["flow"]
    write_ragged(flow, [np.array([[0, 0, 9, 1, 0, 0]], np.float32)] * 7)  # z beyond 4 feature voxels
    write_ragged(seg, [rows[:1]] * 7)
    with pytest.raises(ValueError, match=rf"{flow.name}.*z index extent \[9, 9\]"):
        ds[3]
    # truncated files
    comp = ds.label_paths(_present(ds, 1))["compact"]
    comp.write_bytes(comp.read_bytes()[:100])
    with pytest.raises(Cam4DOccDataError, match=comp.name):
        Cam4DOccDataset(_reader_cfg(scratch), "train", label_format="compact")[1]
    flow.write_bytes(b"garbage")
    with pytest.raises(Cam4DOccDataError, match=flow.name):
        ds[3]
    # a config whose grid does not match the data is caught the same way
    big = Cam4DOccDataset(_reader_cfg(scratch, **{"grid.label_voxel": 1.6}), "train", label_format="compact")
    with pytest.raises(ValueError, match="label_shape"):
        big[0]


# ------------------------------------------------------------------------------ (5) augmentation

def test_augmentation_draws_are_deterministic_and_in_range():
    draws = [draw_augmentation(True, augmentation_rng(0, i, 0)) for i in range(200)]
    assert draws[7] == draw_augmentation(True, augmentation_rng(0, 7, 0))
    assert draws[7] != draw_augmentation(True, augmentation_rng(0, 7, 1))
    offsets = np.array([d.scale_offset for d in draws])
    assert offsets.min() >= -0.06 and offsets.max() <= 0.11 and offsets.std() > 0.03
    # nuScenes test transform: scale 0.5, rows 2..449 of the 450x800 image
    op = resize_crop((900, 1600), (448, 800), ImageAug.test())
    np.testing.assert_allclose(op.matrix, [[0.5, 0, 0], [0, 0.5, -2], [0, 0, 1]])
    # train: scale in [0.44, 0.61], bottom crop, left edge inside the free width
    for d in draws[:50]:
        op = resize_crop((900, 1600), (448, 800), d)
        assert 0.44 - 1e-3 <= op.matrix[0, 0] <= 0.61 + 1e-3
        assert op.crop[1] == op.resized[0] - 448
        assert 0 <= op.crop[0] <= max(0, op.resized[1] - 800)


def _blob(shape, u, v, sigma):
    h, w = shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * sigma ** 2))


@pytest.mark.parametrize("src,net", [((180, 320), (96, 160)), ((90, 160), (128, 224))])
def test_img_aug_matches_the_transformed_image(src, net):
    """Project a 3-D point with K, map it with img_aug; the transformed image's blob is there."""
    rng = np.random.default_rng(3)
    h, w = src
    k = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]])
    for trial in range(6):
        point = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-0.4, 0.6), rng.uniform(4, 8)])
        u, v, _ = k @ point / point[2]
        image = np.repeat((_blob(src, u, v, 3.0) * 250).astype(np.uint8)[..., None], 3, axis=2)
        aug = draw_augmentation(trial > 0, augmentation_rng(1, trial))
        op = resize_crop(src, net, aug)
        out = op.apply(image)[..., 0].astype(np.float64)
        assert out.shape == net
        want = op.matrix.astype(np.float64) @ np.array([u, v, 1.0])
        if not (4 < want[0] < net[1] - 4 and 4 < want[1] < net[0] - 4):
            continue  # blob cut by the crop: nothing to compare
        jj, ii = np.meshgrid(np.arange(net[1]) + 0.5, np.arange(net[0]) + 0.5)
        got = np.array([(out * jj).sum(), (out * ii).sum()]) / out.sum()
        np.testing.assert_allclose(got, want[:2], atol=0.05)  # BEVDet rounding would be 0.25 px off


def test_reader_train_augmentation(export_root):
    cfg = _reader_cfg(export_root)
    ds = Cam4DOccDataset(cfg, "train", augment=True)
    a, b = ds[1], ds[1]
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["img_aug"], b["img_aug"])
    assert torch.equal(a["img_aug"], a["img_aug"][0, 0].expand_as(a["img_aug"]))  # one draw per sample
    others = []
    for epoch in range(1, 6):
        ds.set_epoch(epoch)
        others.append(ds[1]["img_aug"])
    assert any(not torch.equal(a["img_aug"], m) for m in others)
    ds.set_epoch(0)
    # the augmented image is the resize/crop of the exported one
    plain = Cam4DOccDataset(cfg, "train", augment=False)
    path = plain.image_path(plain.window_infos(1)[0]["cams"]["CAM_FRONT"])
    rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    op = resize_crop(rgb.shape[:2], tuple(cfg.cameras.image_size),
                     draw_augmentation(True, augmentation_rng(cfg.data.seed, 1, 0)))
    np.testing.assert_allclose(a["img_aug"][0, 1].numpy(), op.matrix)
    front = cfg.cameras.names.index("CAM_FRONT")
    torch.testing.assert_close(a["images"][0, front], torch.from_numpy(normalise(op.apply(rgb))))


def test_normalise_is_the_imagenet_formula():
    """The in-place torch normalisation is numpy's float32 (x - 255 mean) / (255 std), bit for bit,
    also from a non-contiguous image into a slice of a batch tensor."""
    rgb = np.random.default_rng(3).integers(0, 256, (9, 14, 3), dtype=np.uint8)
    mean = np.float32(255) * np.asarray(IMAGE_MEAN, np.float32)
    inv_std = np.float32(1) / (np.float32(255) * np.asarray(IMAGE_STD, np.float32))
    want = ((rgb.astype(np.float32) - mean) * inv_std).transpose(2, 0, 1)
    np.testing.assert_array_equal(normalise(rgb), want)
    batch = torch.full((2, 3, 9, 14), 7.0)
    normalise_into(batch[1], rgb[:, ::-1])
    np.testing.assert_array_equal(batch[1].numpy(), want[:, :, ::-1])
    assert (batch[0] == 7.0).all()
    np.testing.assert_allclose(want[:, 4, 5], (rgb[4, 5] / 255.0 - IMAGE_MEAN) / IMAGE_STD, rtol=1e-5)


def test_reader_bench_reads_the_cache(export_root):
    from occprophet.data.bench import bench

    report = bench(_reader_cfg(export_root), n=3, split="val")
    assert report["source"].startswith("nuscenes reader") and report["windows"] == 2
    assert report["sequences"] == 3 and report["sequences_per_s"] > 0
    assert report["ms_images"] > 0 and report["ms_labels"] > 0
    assert report["ms_images"] + report["ms_labels"] <= report["ms_per_sequence"] + 1e-6
    assert bench(_cfg(), n=1)["source"].startswith("synthetic")  # no data.root: the generator


# ------------------------------------------------------------------------------ (6) dtypes

def test_dtypes_and_no_float64(export_root):
    sample = Cam4DOccDataset(_reader_cfg(export_root), "val")[0]
    assert sample["occupancy"].dtype == torch.uint8 and sample["flow_valid"].dtype == torch.bool
    for key in TENSORS:
        assert sample[key].dtype != torch.float64, key
    floats = [k for k in TENSORS if sample[k].is_floating_point()]
    assert all(sample[k].dtype == torch.float32 for k in floats)
    cfg = _cfg()
    h, w = cfg.cameras.image_size
    assert sample["images"].shape == (3, 6, 3, h, w)
    assert sample["occupancy"].shape == (7, *cfg.grid.label_shape)
    assert sample["flow"].shape == (7, 3, *cfg.grid.feature_shape)


def test_export_synthetic_and_info_keys(tmp_path):
    report = export_synthetic(_cfg(), tmp_path, 1, "val")
    infos, meta = load_infos(report["info_path"])
    assert len(infos) == 7 and meta["source"] == "occprophet.data.export"
    info = infos[0]
    for key in ("token", "lidar_token", "scene_token", "timestamp", "lidar2ego_translation",
                "lidar2ego_rotation", "ego2global_translation", "ego2global_rotation", "cams",
                "prev", "next", "sweeps", "lidar_path", "can_bus"):
        assert key in info, key
    cam = info["cams"]["CAM_FRONT"]
    for key in ("data_path", "cam_intrinsic", "sensor2lidar_rotation", "sensor2lidar_translation",
                "sensor2ego_rotation", "sensor2ego_translation"):
        assert key in cam, key
    assert cam["data_path"].startswith("./data/nuscenes/samples/CAM_FRONT/")
    # observed frames' images exist, future ones do not
    ds = Cam4DOccDataset(_reader_cfg(tmp_path), "val")
    assert all(ds.image_path(infos[k]["cams"]["CAM_FRONT"]).is_file() == (k < 3) for k in range(7))
    with np.load(ds.label_paths(infos[2])["segmentation"], allow_pickle=True) as z:
        assert z["arr_0"].dtype == object and len(z["arr_0"]) == 7


def test_merged_info_pickles_and_dataset_check(export_root):
    cfg = _reader_cfg(export_root)
    both = Cam4DOccDataset(cfg, "val", info_path=[export_root / "nuscenes_occ_infos_train.pkl",
                                                   export_root / "nuscenes_occ_infos_val.pkl"], limit=0)
    assert len(both) == 6 and both.scene_count == 6
    with pytest.raises(ValueError, match="data.dataset='synthetic'"):
        Cam4DOccDataset(_cfg(), "train", root=export_root)


# ------------------------------------------------------------------------------ (7) depth targets

def _write_lidar(path, xyz):
    """A nuScenes-style ``.pcd.bin``: float32 rows (x, y, z, intensity, ring)."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    rows = np.concatenate([xyz, np.full((len(xyz), 1), 7.0), np.arange(len(xyz))[:, None] % 32], 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows.astype("<f4").tofile(path)


def _front(ds, window=0, frame=0):
    """CAM_FRONT's (index, K, cam -> LiDAR) of one observed frame, straight from the info pickle."""
    info = ds.window_infos(window)[frame]
    cam = info["cams"]["CAM_FRONT"]
    to_lidar = np.eye(4)
    to_lidar[:3, :3] = np.asarray(cam["sensor2lidar_rotation"], np.float64)
    to_lidar[:3, 3] = np.asarray(cam["sensor2lidar_translation"], np.float64)
    return ds.cfg.cameras.names.index("CAM_FRONT"), np.asarray(cam["cam_intrinsic"], np.float64), to_lidar


def _ray_point(k, to_lidar, u, v, z, aug=np.eye(3)):
    """The LiDAR-frame point at camera depth z whose *network* pixel coordinates are (u, v)."""
    orig = np.linalg.inv(aug) @ np.array([u, v, 1.0])  # network pixel -> original pixel
    cam = np.array([(orig[0] - k[0, 2]) * z / k[0, 0], (orig[1] - k[1, 2]) * z / k[1, 1], z, 1.0])
    return (to_lidar @ cam)[:3]


def test_depth_targets_from_lidar(scratch, monkeypatch):
    from occprophet.data.cam4docc import cameras as cam4docc  # the module that reads the sweeps

    cfg = _reader_cfg(scratch)
    h, w = cfg.cameras.image_size  # 32 x 64; exported images are network-sized, test aug = identity
    ds = Cam4DOccDataset(cfg, "train", augment=False)
    assert "depth" not in ds[0]  # auto mode: no LiDAR files in the export
    per_frame = {}
    for f, info in enumerate(ds.window_infos(0)[:ds.past]):
        ci, k, to_lidar = _front(ds, 0, f)
        assert k[0, 1] == 0 and k[2].tolist() == [0, 0, 1]
        pts = [
            _ray_point(k, to_lidar, 20.5, 10.5, 7.5 + f),  # far point of pixel (10, 20) ...
            _ray_point(k, to_lidar, 20.9, 10.1, 4.25),  # ... loses to a nearer one in the same pixel
            _ray_point(k, to_lidar, 40.2, 25.7, 3.0),  # nearer first in the file: order must not matter
            _ray_point(k, to_lidar, 40.6, 25.3, 9.0),
            -_ray_point(k, to_lidar, 5.5, 5.5, 6.0) + 2 * to_lidar[:3, 3],  # behind the camera (z = -6)
            _ray_point(k, to_lidar, 50.5, 3.5, 0.05),  # in front, but nearer than min_depth 0.1 m
            _ray_point(k, to_lidar, w + 3.0, 16.0, 5.0),  # right of the image
            _ray_point(k, to_lidar, 30.0, -0.5, 5.0),  # above the image
            _ray_point(k, to_lidar, 63.99, 31.99, 2.0),  # the last pixel still counts
        ]
        _write_lidar(ds.lidar_path(info), pts)
        per_frame[f] = (ci, 7.5 + f)
    path0 = ds.lidar_path(ds.window_infos(0)[0])
    assert path0 == scratch / "samples" / "LIDAR_TOP" / f"{ds.window_infos(0)[0]['lidar_token']}.pcd.bin"

    reads = []
    real = cam4docc.read_lidar_points
    monkeypatch.setattr(cam4docc, "read_lidar_points", lambda *a: reads.append(a[0]) or real(*a))
    sample = Cam4DOccDataset(cfg, "train", augment=False)[0]
    assert len(reads) == ds.past  # one read per observed frame, shared by the 6 cameras
    depth = sample["depth"]
    assert depth.dtype == torch.float32 and depth.shape == (ds.past, 6, h, w)
    for f, (ci, _) in per_frame.items():
        d = depth[f, ci].numpy()
        want = np.zeros((h, w), np.float32)
        want[10, 20], want[25, 40], want[31, 63] = 4.25, 3.0, 2.0
        np.testing.assert_allclose(d, want, atol=1e-4)  # behind / too near / outside: all 0
    # the far point of frame 0 wins when it is alone in its pixel (and frames are independent)
    info = ds.window_infos(0)[1]
    ci, k, to_lidar = _front(ds, 0, 1)
    _write_lidar(ds.lidar_path(info), [_ray_point(k, to_lidar, 20.5, 10.5, 8.5)])
    depth = Cam4DOccDataset(cfg, "train", augment=False, depth=True)[0]["depth"]
    assert abs(float(depth[1, ci, 10, 20]) - 8.5) < 1e-4 and int((depth[1] > 0).sum()) == 1
    assert float(depth[0, ci, 10, 20]) == pytest.approx(4.25, abs=1e-4)
    # windows without LiDAR files have no depth; a batch of depth samples stacks to (B, T, N, H, W)
    assert "depth" not in Cam4DOccDataset(cfg, "train", augment=False)[1]
    assert collate([sample, sample])["depth"].shape == (2, ds.past, 6, h, w)
    # off: never read
    reads.clear()
    off = Cam4DOccDataset(_reader_cfg(scratch, **{"data.depth_targets": "off"}), "train", augment=False)[0]
    assert "depth" not in off and reads == []
    assert "depth" not in Cam4DOccDataset(cfg, "train", augment=False, depth=False)[0]


def test_depth_targets_follow_img_aug(scratch):
    """Train augmentation resizes and crops: the targets are at the *network* pixel (img_aug)."""
    cfg = _reader_cfg(scratch)
    ds = Cam4DOccDataset(cfg, "train", augment=True, depth=False)
    aug = ds[0]["img_aug"][0, 0].numpy().astype(np.float64)
    assert not np.allclose(aug, np.eye(3))
    for f, info in enumerate(ds.window_infos(0)[:ds.past]):
        ci, k, to_lidar = _front(ds, 0, f)
        _write_lidar(ds.lidar_path(info), [_ray_point(k, to_lidar, 12.5, 20.5, 6.0, aug)])
    sample = Cam4DOccDataset(cfg, "train", augment=True)[0]
    torch.testing.assert_close(sample["img_aug"][0, 0], torch.from_numpy(aug).float())
    d = sample["depth"][:, ci].numpy()
    assert np.allclose(d[:, 20, 12], 6.0, atol=1e-4) and int((d > 0).sum()) == ds.past


def test_depth_targets_missing_and_truncated_lidar(scratch):
    cfg = _reader_cfg(scratch, **{"data.depth_targets": "on"})
    ds = Cam4DOccDataset(cfg, "train", augment=False)
    infos = ds.window_infos(0)[:ds.past]
    for info in infos[:-1]:
        _write_lidar(ds.lidar_path(info), [[10.0, 0.0, 0.0]])
    absent = ds.lidar_path(infos[-1])
    # auto: one observed frame lacks its sweep -> no depth for the window, no error
    assert "depth" not in Cam4DOccDataset(_reader_cfg(scratch), "train", augment=False)[0]
    with pytest.raises(FileNotFoundError, match=absent.name) as err:
        ds[0]
    assert err.value.filename == str(absent)
    with pytest.raises(FileNotFoundError, match=absent.name):
        Cam4DOccDataset(_reader_cfg(scratch), "train", augment=False, depth=True)[0]
    skip = Cam4DOccDataset(cfg, "train", augment=False, on_error="skip")
    assert len(skip) == 0 and str(absent) in next(iter(skip.skipped["missing_files"].values()))
    # truncated: 2 points and 7 bytes of a third
    _write_lidar(absent, [[10.0, 0.0, 0.0], [12.0, 1.0, 0.0], [9.0, 0.0, 0.0]])
    absent.write_bytes(absent.read_bytes()[:2 * 20 + 7])
    with pytest.raises(Cam4DOccDataError, match=rf"{absent.name}.*47 bytes.*5 float32") as err:
        ds[0]
    assert err.value.path == str(absent)
    # the column count is a parameter: x, y, z-only files read with lidar_columns=3
    for f, info in enumerate(infos):
        ci, k, to_lidar = _front(ds, 0, f)
        _ray_point(k, to_lidar, 3.5, 30.5, 11.0).astype("<f4").tofile(ds.lidar_path(info))
    d = Cam4DOccDataset(cfg, "train", augment=False, lidar_columns=3)[0]["depth"][:, ci].numpy()
    assert np.allclose(d[:, 30, 3], 11.0, atol=1e-4) and int((d > 0).sum()) == ds.past
    first = ds.lidar_path(infos[0])
    with pytest.raises(Cam4DOccDataError, match=rf"{first.name}.*12 bytes"):
        ds[0]  # 12 bytes are not whole 5-column points
