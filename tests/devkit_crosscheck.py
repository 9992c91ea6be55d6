"""Cross-check the JSON table reader and the box rasterisation against the nuScenes devkit.

The devkit (nuscenes-devkit 1.2.0) pins ``numpy<2`` and cannot live in the project's environment,
so this is a two-interpreter script, not a CI test::

    python -m venv /tmp/devkit-venv && /tmp/devkit-venv/bin/pip install nuscenes-devkit==1.2.0
    python tests/raw_nuscenes.py /tmp/raw --scenes 2 --frames 12 --objects 55
    /tmp/devkit-venv/bin/python tests/devkit_crosscheck.py dump /tmp/raw v1.0-mini /tmp/devkit.json
    python tests/devkit_crosscheck.py compare /tmp/raw v1.0-mini /tmp/devkit.json

``dump`` runs upstream's own procedure with the devkit (``NuScenes``, ``Box.translate/rotate`` as in
Cam4DOcc ``get_poly_region``, mmdet3d's ``obtain_sensor2top`` matrix algebra); ``compare`` checks
that ``occprophet.data.prepare`` gives the same annotation order, categories, visibility, info
poses, sensor -> LiDAR transforms and per-box voxel index ranges on the paper grid.
"""

import json
import sys

import numpy as np

LOWER, UPPER, VOXEL = np.array([-51.2, -51.2, -5.0]), np.array([51.2, 51.2, 3.0]), 0.2


def dump(root: str, version: str, out: str) -> None:
    """The devkit's view of every key frame (run in the devkit's interpreter)."""
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    nusc = NuScenes(version=version, dataroot=root, verbose=False)
    result = {}
    for sample in nusc.sample:
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", lidar["ego_pose_token"])
        l2e_r, e2g_r = Quaternion(cs["rotation"]).rotation_matrix, Quaternion(pose["rotation"]).rotation_matrix
        cams = {}
        for channel, token in sample["data"].items():
            sd = nusc.get("sample_data", token)
            if sd["sensor_modality"] != "camera":
                continue
            cs_s = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose_s = nusc.get("ego_pose", sd["ego_pose_token"])
            l2e_r_s, e2g_r_s = Quaternion(cs_s["rotation"]).rotation_matrix, Quaternion(pose_s["rotation"]).rotation_matrix
            # mmdet3d obtain_sensor2top, verbatim algebra
            R = (l2e_r_s.T @ e2g_r_s.T) @ (np.linalg.inv(e2g_r).T @ np.linalg.inv(l2e_r).T)
            T = (np.array(cs_s["translation"]) @ e2g_r_s.T + np.array(pose_s["translation"])) @ (
                np.linalg.inv(e2g_r).T @ np.linalg.inv(l2e_r).T)
            T -= np.array(pose["translation"]) @ (np.linalg.inv(e2g_r).T @ np.linalg.inv(l2e_r).T) + \
                np.array(cs["translation"]) @ np.linalg.inv(l2e_r).T
            cams[channel] = {"rotation": R.T.tolist(), "translation": T.tolist()}
        boxes = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            box = Box(ann["translation"], ann["size"], Quaternion(ann["rotation"]))
            box.translate(-np.array(pose["translation"]))  # Cam4DOcc get_poly_region
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.array(cs["translation"]))
            box.rotate(Quaternion(cs["rotation"]).inverse)
            pts = box.corners().T
            inside = bool((pts.min(0) >= LOWER).all() and (pts.max(0) <= UPPER).all())
            idx = np.round((pts - LOWER) / VOXEL).astype(int)
            boxes.append({"instance": ann["instance_token"], "category": ann["category_name"],
                          "visibility": ann["visibility_token"],
                          "range": [idx.min(0).tolist(), idx.max(0).tolist()] if inside else None})
        result[sample["token"]] = {"lidar_token": lidar["token"], "cams": cams, "boxes": boxes}
    with open(out, "w") as fh:
        json.dump(result, fh)


def compare(root: str, version: str, dumped: str) -> None:
    """Our reader and rasteriser against the dump, sample by sample (present = the sample)."""
    from occprophet.data.cam4docc import lidar_to_global
    from occprophet.data.prepare.labels import LabelGrid, box_corners, box_index_range
    from occprophet.data.prepare.tables import Tables

    devkit = json.load(open(dumped))
    tables = Tables(root, version)
    grid = LabelGrid(tuple(LOWER), tuple(UPPER), VOXEL, (512, 512, 40), 4)
    n_boxes = n_inside = worst = 0
    for sample in tables.rows["sample"]:
        frame, want = tables.frame(sample), devkit[sample["token"]]
        info = frame["info"]
        assert info["lidar_token"] == want["lidar_token"]
        for channel, cam in want["cams"].items():
            worst = max(worst, np.abs(info["cams"][channel]["sensor2lidar_rotation"] - np.array(cam["rotation"])).max(),
                        np.abs(info["cams"][channel]["sensor2lidar_translation"] - np.array(cam["translation"])).max())
        assert [(b["instance_token"], b["category_name"], b["visibility_token"]) for b in frame["boxes"]] == \
            [(b["instance"], b["category"], b["visibility"]) for b in want["boxes"]], sample["token"]
        to_present = np.linalg.inv(lidar_to_global(info))
        for box, ref in zip(frame["boxes"], want["boxes"]):
            region = box_index_range(box_corners(box["translation"], box["size"], box["rotation"]), to_present, grid)
            got = None if region is None else [region[0].tolist(), region[1].tolist()]
            assert got == ref["range"], (sample["token"], box["instance_token"], got, ref["range"])
            n_boxes += 1
            n_inside += region is not None
    print(f"devkit cross-check OK: {len(tables.rows['sample'])} key frames, {n_boxes} boxes ({n_inside} inside the "
          f"grid) with identical voxel ranges, order, categories, visibility; sensor2lidar max |diff| {worst:.2e}")


if __name__ == "__main__":
    {"dump": dump, "compare": compare}[sys.argv[1]](*sys.argv[2:])
