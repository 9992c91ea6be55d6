"""Write contract samples (e.g. the synthetic world) in the Cam4DOcc on-disk layout.

The point is to exercise the real-data reader (the ``cam4docc`` package) end to end, and to hand the
synthetic world to tools that read Cam4DOcc.  Each sample (one S-frame window) becomes one scene of
S key frames:

- ``<out>/nuscenes_occ_infos_<split>.pkl`` (lyft: ``lyft_occ_infos_<split>.pkl``): OpenOccupancy
  infos with the keys Cam4DOcc reads.  Tokens are deterministic 32-hex md5 digests of the sample's
  ``sequence_id``; timestamps advance by ``1 / cfg.data.frame_rate_hz`` within a scene, scenes are
  100 s apart, and each split starts at its own offset.  ``lidar2ego`` is the identity (or
  ``lidar2ego=``); ``ego2global`` poses are integrated from the sample's ``ego_motion`` (frame 0 at
  the origin) so that the reader's
  ``inv(L2E_{k+1}) inv(E2G_{k+1}) E2G_k L2E_k`` gives back ``ego_motion[k]`` (to float rounding);
  ``ego_motion[S-1]`` has no successor in the scene and comes back as the identity.
- ``<out>/samples/CAM_*/<token>__<CAM>__<timestamp>.jpg`` (lyft: ``images/*.jpeg``): the observed
  frames' images, de-normalised to uint8 RGB, JPEG quality 98, 4:4:4 chroma (``jpeg_quality``,
  ``jpeg_chroma``: a training cache decodes twice as fast at 95 / 4:2:0).  The infos also list
  the future frames' image paths; those files are not written (the reader never opens them).
  ``cam_intrinsic = img_aug @ K`` (the exported image *is* the network image), ``sensor2lidar`` =
  ``cam_to_ego``.  ``data_path`` is written as ``./data/<dataset>/samples/CAM_*/<file>``, so the
  reader's "root + last path components" rule is exercised.
- ``<out>/cam4docc/GMO/{segmentation,instance,flow}/<scene>_<lidar>.npz``: the ragged
  ``np.savez`` files of Cam4DOcc; segmentation rows (x, y, z, cls) are the voxels labelled GMO (1)
  or ignore (255, an extension; Cam4DOcc never writes it), flow rows (x, y, z, fx, fy, fz) the valid
  flow voxels; instance rows are a placeholder (id 1 on every GMO voxel: the contract has no
  instance ids).  ``<out>/cam4docc/GMO_compact/<key>.npz``: our compact format.
- Fine-grained tasks: ``<out>/nuScenes-Occupancy/scene_<scene>/occupancy/<lidar>.npy`` per key
  frame, rows (z, y, x, cls) in **that** key frame's LiDAR grid (GMO -> nuScenes-Occupancy 4 "car",
  GSO -> 15 "manmade").  Moving present-frame voxels into another frame's grid re-quantises them,
  so only the present frame (and voxel-aligned motions) round-trip exactly; voxels that leave a
  frame's grid are lost, and ignore (255) is not representable there.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import zlib
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import torch

from ..config import Config
from .cam4docc.labels import WindowLabels, fine_to_present, write_compact, write_ragged
from .cam4docc.layout import label_key, layout_of, matrix_to_quaternion
from .transforms import denormalise

#: contract class -> nuScenes-Occupancy raw class written for the fine-grained tasks
FINE_RAW = {1: 4, 2: 15}
JPEG_QUALITY = 98
#: chroma subsampling of the exported JPEGs: 4:4:4 (default, fidelity) or 4:2:0 (nuScenes' own;
#: a training cache that decodes ~2x faster, measured at 448x800: q95 4:2:0 3.6 ms vs q98 4:4:4 8.4 ms)
JPEG_CHROMA = ("444", "420")
START_TIME_US = 1_533_151_603_547_590  # a nuScenes-like epoch
SCENE_GAP_US = 100_000_000
SPLIT_GAP_US = 100_000_000_000  # 1e5 s: room for 1000 scenes per split


def token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def integrate_poses(ego_motion: np.ndarray) -> np.ndarray:
    """(S, 4, 4) motions k -> k+1 -> (S, 4, 4) frame -> world poses, pose 0 = identity (float64).

    ``P_{k+1} = P_k inv(M_k)``, so ``inv(P_{k+1}) P_k = M_k``.
    """
    m = np.asarray(ego_motion, np.float64)
    poses = np.tile(np.eye(4), (len(m), 1, 1))
    for k in range(len(m) - 1):
        poses[k + 1] = poses[k] @ np.linalg.inv(m[k])
    return poses


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int, chroma: str = "444") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, getattr(cv2, f"IMWRITE_JPEG_SAMPLING_FACTOR_{chroma}")]
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise OSError(f"cv2 could not write {path}")


def sparse_labels(sample: dict, task: str) -> tuple[WindowLabels, list[np.ndarray], list[np.ndarray]]:
    """Sparse labels of a contract sample: (WindowLabels, ragged segmentation rows, ragged flow rows)."""
    occ = _np(sample["occupancy"])
    flow, valid = _np(sample["flow"]).astype(np.float32), _np(sample["flow_valid"]).astype(bool)
    seg_values = (1, 255) if task == "inflated-gmo" else (1,)
    seg, flows, seg_rows, flow_rows = [], [], [], []
    for f in range(occ.shape[0]):
        mask = np.isin(occ[f], seg_values)
        coords = np.argwhere(mask).astype(np.int64)
        cls = occ[f][mask].astype(np.uint8)
        seg.append((coords, cls))
        seg_rows.append(np.concatenate([coords, cls[:, None].astype(np.int64)], axis=1))
        fc = np.argwhere(valid[f]).astype(np.int64)
        vec = flow[f][:, valid[f]].T.astype(np.float32)  # (M, 3), same (C-order) voxel order as argwhere
        flows.append((fc, vec))
        flow_rows.append(np.concatenate([fc.astype(np.float32), vec], axis=1))
    return WindowLabels(seg, flows), seg_rows, flow_rows


def export_cam4docc(samples: Iterable[dict], cfg: Config, out_dir: str | os.PathLike, split: str = "train", *,
                    dataset: str = "nuscenes", label_formats: tuple[str, ...] = ("ragged", "compact"),
                    write_instance: bool = True, jpeg_quality: int = JPEG_QUALITY, jpeg_chroma: str = "444",
                    lidar2ego: np.ndarray | None = None, start_time_us: int | None = None) -> dict:
    """Write ``samples`` (contract samples without the batch dim) under ``out_dir``; returns a report.

    ``lidar2ego`` (4x4, default identity) is the LiDAR -> ego mount of every frame; the sample's
    ``cam_to_ego`` is taken as camera -> LiDAR (``sensor2lidar``), as the reader returns it.
    ``start_time_us`` is the first timestamp; the default depends on ``split`` so that the scenes of
    separately exported splits never interleave in time when their infos are merged.
    """
    if jpeg_chroma not in JPEG_CHROMA:
        raise ValueError(f"jpeg_chroma must be one of {', '.join(JPEG_CHROMA)}, got {jpeg_chroma!r}")
    bad = [f for f in label_formats if f not in ("ragged", "compact")]
    if bad or not label_formats:
        raise ValueError(f"label_formats must name 'ragged' and/or 'compact', got {label_formats}")
    layout = layout_of(dataset)
    out = Path(out_dir)
    task = cfg.data.task
    fine = task != "inflated-gmo"
    if fine and not layout.fine_labels:
        raise ValueError(f"task {task!r} needs nuScenes-Occupancy files, which {dataset!r} does not have")
    names = cfg.cameras.names
    g = cfg.grid
    label_shape, feature_shape = tuple(g.label_shape), tuple(g.feature_shape)
    l2e = np.eye(4) if lidar2ego is None else np.asarray(lidar2ego, np.float64)
    step_us = int(round(1e6 / cfg.data.frame_rate_hz))
    if start_time_us is None:
        start_time_us = START_TIME_US + (zlib.crc32(split.encode()) % 1000) * SPLIT_GAP_US
    infos: list[dict] = []
    report = {"scenes": 0, "keyframes": 0, "images": 0, "bytes": {"images": 0, "ragged": 0, "compact": 0,
                                                                     "fine": 0}}
    for n, sample in enumerate(samples):
        seq_id = str(sample.get("sequence_id", f"{split}-{n:06d}"))
        scene = token("scene", dataset, split, seq_id)
        s = int(sample["occupancy"].shape[0])
        t = int(sample["images"].shape[0])
        present = t - 1
        lidar_poses = integrate_poses(_np(sample["ego_motion"]))  # LiDAR_k -> world
        ego_poses = lidar_poses @ np.linalg.inv(l2e)  # ego_k -> world
        images = _np(sample["images"])
        intr, ext, aug = (_np(sample[k]).astype(np.float64) for k in ("intrinsics", "cam_to_ego", "img_aug"))
        samples_tok = [token("sample", scene, k) for k in range(s)]
        t0 = start_time_us + report["scenes"] * SCENE_GAP_US
        scene_infos = []
        for k in range(s):
            ts = t0 + k * step_us
            lidar_tok = token("lidar", scene, k)
            e2g_q = matrix_to_quaternion(ego_poses[k][:3, :3]).tolist()
            e2g_t = ego_poses[k][:3, 3].tolist()
            cams = {}
            kc = min(k, present)  # future frames reuse the present calibration
            for c, name in enumerate(names):
                fname = f"{samples_tok[k]}__{name}__{ts}{layout.image_ext}"
                rel = (f"{layout.image_dir}/{name}/{fname}" if dataset == "nuscenes"
                       else f"{layout.image_dir}/{fname}")
                k_mat = aug[kc, c] @ intr[kc, c]
                s2l = ext[kc, c]
                s2e = l2e @ s2l
                cams[name] = {
                    "data_path": f"./data/{dataset}/{rel}", "type": name,
                    "sample_data_token": token("cam", scene, k, name), "timestamp": ts,
                    "sensor2ego_translation": s2e[:3, 3].tolist(),
                    "sensor2ego_rotation": matrix_to_quaternion(s2e[:3, :3]).tolist(),
                    "ego2global_translation": e2g_t, "ego2global_rotation": e2g_q,
                    "sensor2lidar_rotation": s2l[:3, :3].copy(), "sensor2lidar_translation": s2l[:3, 3].copy(),
                    "cam_intrinsic": k_mat,
                }
                if k < t:
                    path = out / rel
                    _write_jpeg(path, denormalise(images[k, c]), jpeg_quality, jpeg_chroma)
                    report["images"] += 1
                    report["bytes"]["images"] += path.stat().st_size
            scene_infos.append({
                "token": samples_tok[k], "lidar_token": lidar_tok, "scene_token": scene,
                "scene_name": seq_id, "frame_idx": k, "timestamp": ts,
                "lidar_path": f"./data/{dataset}/samples/LIDAR_TOP/{lidar_tok}.pcd.bin", "sweeps": [],
                "lidarseg": f"./data/{dataset}/lidarseg/v1.0-trainval/{lidar_tok}_lidarseg.bin",
                "lidar2ego_translation": l2e[:3, 3].tolist(),
                "lidar2ego_rotation": matrix_to_quaternion(l2e[:3, :3]).tolist(),
                "ego2global_translation": e2g_t, "ego2global_rotation": e2g_q,
                "prev": samples_tok[k - 1] if k else "", "next": samples_tok[k + 1] if k + 1 < s else "",
                "can_bus": np.zeros(18), "cams": cams,
                "gt_boxes": np.zeros((0, 7)), "gt_names": np.array([], dtype="<U1"),
                "gt_velocity": np.zeros((0, 2)), "num_lidar_pts": np.zeros(0, np.int64),
                "num_radar_pts": np.zeros(0, np.int64), "valid_flag": np.zeros(0, bool),
            })
        key = label_key(scene_infos[present]) + ".npz"
        labels, seg_rows, flow_rows = sparse_labels(sample, task)
        base = out / "cam4docc" / layout.label_dir
        if "ragged" in label_formats:
            write_ragged(base / "segmentation" / key, seg_rows)
            write_ragged(base / "flow" / key, flow_rows)
            report["bytes"]["ragged"] += sum((base / d / key).stat().st_size for d in ("segmentation", "flow"))
            if write_instance:
                gmo = [r[r[:, 3] == 1] for r in seg_rows]  # placeholder instance id 1
                write_ragged(base / "instance" / key,
                             [np.concatenate([r[:, :3], np.ones((len(r), 1), np.int64)], 1) for r in gmo])
        if "compact" in label_formats:
            report["bytes"]["compact"] += write_compact(out / "cam4docc" / layout.compact_dir / key, labels,
                                                        label_shape, feature_shape)
        if fine:
            report["bytes"]["fine"] += _write_fine(out, sample, scene_infos, lidar_poses, present, cfg)
        infos.extend(scene_infos)
        report["scenes"] += 1
        report["keyframes"] += s
    info_path = out / layout.info_file.format(split=split)
    out.mkdir(parents=True, exist_ok=True)
    with open(info_path, "wb") as fh:
        pickle.dump({"infos": infos, "metadata": {
            "version": f"occprophet-export-{dataset}", "source": "occprophet.data.export",
            "task": task, "frame_rate_hz": cfg.data.frame_rate_hz, "label_shape": label_shape,
            "grid_lower": tuple(g.lower), "label_voxel": g.label_voxel}}, fh, protocol=4)
    report["info_path"] = str(info_path)
    return report


def _write_fine(out: Path, sample: dict, infos: list[dict], lidar_poses: np.ndarray, present: int,
                cfg: Config) -> int:
    """Per key frame, the sample's GMO/GSO voxels moved from the present grid into that frame's grid."""
    g = cfg.grid
    shape = tuple(g.label_shape)
    occ = _np(sample["occupancy"])
    lut = np.zeros(256, np.int64)
    for cls, raw in FINE_RAW.items():
        lut[cls] = raw
    total = 0
    for k, info in enumerate(infos):
        mask = np.isin(occ[k], tuple(FINE_RAW))
        coords = np.argwhere(mask).astype(np.int64)
        raw = lut[occ[k][mask]]
        present_to_k = np.linalg.inv(lidar_poses[k]) @ lidar_poses[present]
        coords, raw = fine_to_present(coords, raw, present_to_k, g.lower, g.label_voxel, shape)
        rows = np.concatenate([coords[:, ::-1], raw[:, None]], axis=1).astype(np.int64)  # (z, y, x, cls)
        path = out / "nuScenes-Occupancy" / f"scene_{info['scene_token']}" / "occupancy" / f"{info['lidar_token']}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, rows)
        total += path.stat().st_size
    return total


def export_synthetic(cfg: Config, out_dir: str | os.PathLike, sequences: int | Iterable[int] = 4,
                     split: str = "train", **kwargs) -> dict:
    """Export synthetic sequences (``range(sequences)`` or the given indices) of ``split``."""
    from .synthetic import SyntheticDataset

    ds = SyntheticDataset(cfg, split)
    indices = range(sequences) if isinstance(sequences, int) else list(sequences)
    if len(indices):  # items are pure functions of the index: allow more than data.*_sequences
        ds.length = max(ds.length, max(indices) + 1)
    return export_cam4docc((ds[i] for i in indices), cfg, out_dir, split, **kwargs)
