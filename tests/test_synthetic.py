"""The synthetic 4-D driving world: contract, determinism, geometry and label rules (cpu-smoke)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from occprophet.config import load_config
from occprophet.data.batch import TENSOR_KEYS, random_batch
from occprophet.data.rig import LIDAR_HEIGHT
from occprophet.data.synthetic import (SyntheticDataset, collate, constant_velocity_occupancy,
                                       generate_sequence, make_scene, scene_rng)
from occprophet.data.synthetic.labels import (back_project, box_corners, boxes_to_frame, fine_cells,
                                              grid_of, inflated_cells)
from occprophet.data.synthetic.render import GROUND, SKY
from occprophet.data.synthetic.scene import pose_matrix

torch.set_num_threads(1)
S = 7


@pytest.fixture(scope="module")
def cfg():
    return load_config("cpu-smoke")


def _cfg(task="inflated-gmo", voxel=None):
    over = {"data.task": task, "model.num_classes": 3 if task.endswith("gso") else 2}
    if voxel is not None:
        over["grid.label_voxel"] = voxel
    return load_config("cpu-smoke", over)


def _ego_poses(speed=4.0, yaw_rate=0.0, dt=0.5, present=2):
    """Ego on a circular arc (straight when yaw_rate = 0), present pose at the origin."""
    poses = []
    for k in range(S):
        t = (k - present) * dt
        yaw = yaw_rate * t
        if abs(yaw_rate) < 1e-9:
            x, y = speed * t, 0.0
        else:
            r = speed / yaw_rate
            x, y = r * math.sin(yaw), r * (1 - math.cos(yaw))
        poses.append(pose_matrix(x, y, LIDAR_HEIGHT, yaw))
    return np.stack(poses)


def _linear_agent(x0, y0, vx, vy, yaw, size=(4.4, 1.9, 1.6), dt=0.5):
    l, w, h = size
    t = np.arange(S) * dt
    return np.stack([x0 + vx * t, y0 + vy * t, np.full(S, h / 2), np.full(S, l), np.full(S, w),
                     np.full(S, h), np.full(S, yaw)], axis=1)


# ------------------------------------------------------------------------------ contract

def test_contract_keys_shapes_dtypes(cfg):
    ds = SyntheticDataset(cfg, "train")
    assert len(ds) == cfg.data.train_sequences
    assert len(SyntheticDataset(cfg, "val")) == cfg.data.val_sequences
    ref = random_batch(cfg, batch_size=2)
    samples = [ds[0], ds[1]]
    for key in TENSOR_KEYS:
        assert samples[0][key].shape == ref[key].shape[1:], key
        assert samples[0][key].dtype == ref[key].dtype, key
    assert samples[0]["dataset"] == "synthetic"
    assert samples[0]["present_token"].startswith(samples[0]["sequence_id"])
    batch = collate(samples)
    for key in TENSOR_KEYS:
        assert batch[key].shape == ref[key].shape and batch[key].dtype == ref[key].dtype, key
    assert batch["dataset"] == ["synthetic", "synthetic"]
    assert len(set(batch["sequence_id"])) == 2
    occ = batch["occupancy"]
    assert set(torch.unique(occ).tolist()) <= {0, 1}  # 2-class task
    assert (batch["flow"][~batch["flow_valid"].unsqueeze(2).expand_as(batch["flow"])] == 0).all()
    assert torch.equal(batch["img_aug"], torch.eye(3).expand_as(batch["img_aug"]))
    # images are normalised RGB: roughly zero-mean, unit-ish spread
    assert -2.5 < batch["images"].mean() < 2.5 and batch["images"].std() > 0.2
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    first = next(iter(loader))
    assert torch.equal(first["images"], batch["images"])


def test_three_class_task_has_gso():
    ds = SyntheticDataset(_cfg("fine-gmo+fine-gso"))
    occ = torch.stack([ds[i]["occupancy"] for i in range(3)])
    assert (occ == 2).any() and (occ == 1).any()
    assert set(torch.unique(occ).tolist()) <= {0, 1, 2}
    # default (as Cam4DOcc): the ground voxel layer (z = -LIDAR_HEIGHT in the ego frame) is GSO
    cfg = _cfg("fine-gmo+fine-gso")
    iz = int((-LIDAR_HEIGHT - cfg.grid.lower[2]) // cfg.grid.label_voxel)
    assert ((occ[0, :, :, :, iz] == 2) | (occ[0, :, :, :, iz] == 1)).all()
    free_ground = SyntheticDataset(cfg, ground_gso=False)[0]["occupancy"]
    assert (free_ground[:, :, :, iz] == 0).any()


def test_deterministic(cfg):
    a = SyntheticDataset(cfg, "train")[3]
    b = SyntheticDataset(cfg, "train")[3]
    for key in TENSOR_KEYS:
        assert torch.equal(a[key], b[key]), key
    assert a["sequence_id"] == b["sequence_id"]
    c = SyntheticDataset(cfg, "train")[4]
    assert not torch.equal(a["images"], c["images"])
    assert a["sequence_id"] != c["sequence_id"]


def test_train_val_disjoint(cfg):
    train, val = SyntheticDataset(cfg, "train"), SyntheticDataset(cfg, "val")
    ids_t = {train.sequence(i).sequence_id for i in range(3)}
    ids_v = {val.sequence(i).sequence_id for i in range(3)}
    assert not ids_t & ids_v
    for i in range(3):
        assert not torch.equal(train[i]["images"], val[i]["images"])
    # the streams themselves differ
    assert scene_rng(0, "train", 5).random() != scene_rng(0, "val", 5).random()
    assert scene_rng(0, "train", 5).random() == scene_rng(0, "train", 5).random()


# ------------------------------------------------------------------------------ geometry

def _agent_pixels(seq, cfg, frame):
    """Back-projected agent pixels of observed ``frame`` in the present frame: (points, agent)."""
    m = seq.scene.static_boxes.shape[0]
    t = cfg.model.past_frames
    to_present = np.linalg.inv(seq.scene.ego_poses[t - 1]) @ seq.scene.ego_poses[frame]
    # via the sample's own ego_motion chain (must agree with the poses)
    chain = np.eye(4)
    for k in range(frame, t - 1):
        chain = seq.ego_motion[k].astype(np.float64) @ chain
    assert np.allclose(chain, to_present, atol=1e-4)
    pts, agents = [], []
    for n in range(seq.intrinsics.shape[0]):
        hit = seq.hit[frame, n]
        sel = hit >= m
        if not sel.any():
            continue
        p = back_project(seq.depth[frame, n].astype(np.float64), seq.intrinsics[n].astype(np.float64),
                         seq.cam_to_ego[n].astype(np.float64))[sel]
        pts.append(p @ chain[:3, :3].T + chain[:3, 3])
        agents.append(hit[sel] - m)
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, int)
    return np.concatenate(pts), np.concatenate(agents)


def _near_label(points, occ, cfg, cls=1):
    """Is each point within one voxel (Chebyshev, index space) of a voxel labelled ``cls``?"""
    g = cfg.grid
    idx = np.floor((points - np.asarray(g.lower)) / g.label_voxel).astype(int)
    mask = occ == cls
    pad = np.pad(mask, 1)
    dil = np.zeros_like(pad)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                dil |= np.roll(pad, (dx, dy, dz), axis=(0, 1, 2))
    idx = np.clip(idx + 1, 0, np.array(pad.shape) - 1)
    return dil[idx[:, 0], idx[:, 1], idx[:, 2]]


@pytest.mark.parametrize("task,voxel", [("fine-gmo", 0.2), ("inflated-gmo", 0.2), ("fine-gmo", None)])
def test_depth_back_projects_into_gmo_labels(task, voxel):
    cfg = _cfg(task, voxel=voxel)  # 0.2 m: 128 x 128 x 32 labels make the check sharp
    t = cfg.model.past_frames
    checked = 0
    for index in range(6):
        seq = generate_sequence(cfg, "train", index)
        tr = seq.tracks
        kept = tr.kept(task)
        for frame in (t - 1, 0):
            pts, agents = _agent_pixels(seq, cfg, frame)
            if task == "fine-gmo":
                # exact: each back-projected pixel lies on the surface of its agent's box
                b = boxes_to_frame(seq.scene.agent_boxes[agents, frame], seq.scene.ego_poses[t - 1])
                d = pts - b[:, :3]
                c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
                local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
                rel = np.abs(local) / (b[:, 3:6] / 2)
                assert np.all(rel.max(1) < 1 + 1e-3) and np.all(rel.max(1) > 1 - 1e-3)
            # agents labelled in this frame, boxes fully inside the grid (no cut-off at the border)
            lab = kept[agents] & tr.valid[agents, frame] & tr.inside[agents, frame]
            sel = lab & np.all((pts > np.asarray(cfg.grid.lower)) & (pts < np.asarray(cfg.grid.upper)), 1)
            if not sel.any():
                continue
            near = _near_label(pts[sel], seq.occupancy[frame], cfg)
            assert near.mean() > 0.99, (index, frame, near.mean())
            checked += int(sel.sum())
    assert checked > 50


def test_ground_and_sky_pixels(cfg):
    seq = generate_sequence(cfg, "train", 2)
    hit, depth = seq.hit, seq.depth
    assert (depth[hit == SKY] == 0).all() and (depth[hit != SKY] > 0).all()
    n = seq.intrinsics.shape[0]
    for cam in range(n):
        g = hit[-1, cam] == GROUND
        p = back_project(depth[-1, cam].astype(np.float64), seq.intrinsics[cam].astype(np.float64),
                         seq.cam_to_ego[cam].astype(np.float64))[g]
        assert np.allclose(p[:, 2], -LIDAR_HEIGHT, atol=1e-3)  # ground plane in the ego frame


# --------------------------------------------------------------------------- label rules

def test_inflated_contains_fine():
    rng = np.random.default_rng(0)
    boxes = [_linear_agent(rng.uniform(-8, 8), rng.uniform(-8, 8), 1.0, 0.5, rng.uniform(-3, 3))
             for _ in range(4)]
    scene = make_scene(np.stack(boxes), _ego_poses(speed=0.0))
    occ = {}
    for task in ("inflated-gmo", "fine-gmo"):
        seq = generate_sequence(_cfg(task), scene=scene, visibility_filter=False)
        occ[task] = seq.occupancy == 1
    assert occ["fine-gmo"].sum() > 0
    assert np.all(occ["inflated-gmo"][occ["fine-gmo"]])  # fine subset of inflated
    assert occ["inflated-gmo"].sum() > occ["fine-gmo"].sum()
    # on generated sequences, box by box (the inflated rule drops boxes cut by the grid border,
    # the fine one keeps their inside part, so whole-grid counts are compared on inside boxes)
    cfg = _cfg("inflated-gmo")
    grid = grid_of(cfg.grid)
    n_boxes = 0
    for index in range(4):
        tr = generate_sequence(cfg, "train", index).tracks
        for a, f in zip(*np.nonzero(tr.inside & tr.kept_inflated[:, None])):
            box = tr.boxes[a, f].astype(np.float64)
            infl = np.zeros(grid.shape, bool)
            infl[inflated_cells(box, grid)] = True
            fine = np.zeros(grid.shape, bool)
            cells = fine_cells(box, grid, min_one=False)
            if cells is not None:
                fine[cells[0]] = cells[1]
            assert infl.sum() >= fine.sum() and np.all(infl[fine])
            n_boxes += 1
    assert n_boxes > 5


def test_flow_single_agent():
    cfg = _cfg("inflated-gmo")
    boxes = _linear_agent(-6.0, 3.1, 2.6, -0.4, 0.3)[None]
    scene = make_scene(boxes, _ego_poses(speed=0.0))
    seq = generate_sequence(cfg, scene=scene, visibility_filter=False)
    occ, flow, valid = seq.occupancy, seq.flow, seq.flow_valid
    st = cfg.grid.feature_stride
    fx, fy, fz = cfg.grid.feature_shape
    blocks = (occ == 1).reshape(S, fx, st, fy, st, fz, st).sum(axis=(2, 4, 6))
    assert valid.any(axis=(1, 2, 3)).all()
    assert np.all(blocks[valid] >= 2)  # valid only on (majority) GMO feature voxels
    assert np.all(flow[np.broadcast_to(~valid[:, None], flow.shape)] == 0)
    centroids = [np.argwhere(valid[f]).mean(0) for f in range(S)]
    for f in range(S):
        coords = np.argwhere(valid[f])
        target = np.round(centroids[f - 1] if f > 0 else centroids[0])
        got = flow[f][:, valid[f]].T + coords
        assert np.allclose(got, target[None]), f
    # the flow points backwards along the motion (agent drives +x in a static ego frame)
    assert flow[3, 0][valid[3]].mean() < 0


def test_objects_first_seen_in_future_are_free():
    cfg = _cfg("inflated-gmo")
    seen = _linear_agent(7.0, -0.5, 0.0, 0.0, 0.0)  # 7 m ahead of a parked ego, visible
    late = _linear_agent(-6.0, 5.0, 0.0, 0.0, 0.0)  # appears only in the future
    hidden = _linear_agent(11.0, -0.5, 0.0, 0.0, 0.0, size=(1.0, 0.7, 1.2))  # behind `seen`
    gone = _linear_agent(0.0, -6.0, 0.0, 0.0, 0.0)  # vanishes after frame 4: held at its last pose
    gone[5:, 0] += 3.0  # (moved while unannotated: must not show)
    alive = np.ones((4, S), bool)
    alive[1, :4] = False
    alive[3, 5:] = False
    scene = make_scene(np.stack([seen, late, hidden, gone]), _ego_poses(speed=0.0), alive=alive)
    seq = generate_sequence(cfg, scene=scene)
    tr = seq.tracks
    assert tr.accepted.tolist() == [True, False, False, True]
    occ = seq.occupancy == 1
    # only `seen` and `gone` are ever labelled: the GMO cells equal those two boxes in every frame
    only = generate_sequence(cfg, scene=make_scene(np.stack([seen, gone[np.r_[0:5, 4, 4]]]),
                                                  _ego_poses(speed=0.0)), visibility_filter=False)
    assert np.array_equal(occ, only.occupancy == 1)
    assert np.array_equal(occ[4], occ[6])


def test_ego_motion_composes():
    cfg = _cfg("inflated-gmo")
    seq = generate_sequence(cfg, "train", 1)
    poses = seq.scene.ego_poses
    em = seq.ego_motion.astype(np.float64)
    for k in range(S - 1):
        assert np.allclose(em[k], np.linalg.inv(poses[k + 1]) @ poses[k], atol=1e-5)
        # a world point seen from frame k lands on itself seen from frame k+1
        p = np.array([3.0, -2.0, 0.5, 1.0])
        assert np.allclose(em[k] @ np.linalg.inv(poses[k]) @ p, np.linalg.inv(poses[k + 1]) @ p, atol=1e-4)
    assert np.allclose(em[-1], np.eye(4))
    from occprophet.geometry import past_to_present
    chain = past_to_present(torch.from_numpy(seq.ego_motion)[None], cfg.model.past_frames)[0].numpy()
    for k in range(cfg.model.past_frames):
        assert np.allclose(chain[k], np.linalg.inv(poses[2]) @ poses[k], atol=1e-4)
    # labels are in the present frame: a static box keeps its voxels over time
    static = np.array([[6.0, 6.0, 1.0, 2.0, 2.0, 2.0, 0.4]])
    scene = make_scene(_linear_agent(0, -30, 0, 0, 0)[None], _ego_poses(speed=5.0, yaw_rate=0.2),
                       static_boxes=static)
    seq = generate_sequence(_cfg("fine-gmo+fine-gso"), scene=scene, visibility_filter=False)
    assert (seq.occupancy == 2).any()
    assert all(np.array_equal(seq.occupancy[0] == 2, seq.occupancy[f] == 2) for f in range(S))


@pytest.mark.parametrize("task", ["inflated-gmo", "fine-gmo", "inflated-gmo+fine-gso"])
def test_constant_velocity_baseline_exact_for_constant_velocity(task):
    cfg = _cfg(task)
    agents = np.stack([_linear_agent(-4.3, 2.2, 2.1, 0.7, 0.33),
                       _linear_agent(5.1, -3.7, -1.3, 0.2, 2.9, size=(0.6, 0.6, 1.7)),
                       _linear_agent(-9.0, -6.0, 0.0, 0.0, 1.0)])
    static = np.array([[8.0, 8.0, 2.0, 3.0, 2.0, 4.0, 0.1]])
    scene = make_scene(agents, _ego_poses(speed=3.0, yaw_rate=0.15), static_boxes=static)
    # ground kept free: GSO hidden under an agent at present cannot be copied forward exactly
    seq = generate_sequence(cfg, scene=scene, visibility_filter=False, ground_gso=False)
    n_out = cfg.model.future_frames + 2
    cv = constant_velocity_occupancy(seq.tracks, cfg, present_occupancy=seq.occupancy[2])
    assert cv.shape == (n_out,) + tuple(cfg.grid.label_shape) and cv.dtype == np.uint8
    assert (seq.occupancy == 1).any()
    assert np.array_equal(cv, seq.occupancy[S - n_out:])
    # a braking agent is not extrapolated exactly
    braking = _linear_agent(-4.3, 2.2, 2.1, 0.0, 0.0)
    braking[3:, 0] = braking[3, 0]
    seq2 = generate_sequence(cfg, scene=make_scene(braking[None], _ego_poses(speed=0.0)),
                             visibility_filter=False)
    assert not np.array_equal(constant_velocity_occupancy(seq2.tracks, cfg), seq2.occupancy[S - n_out:])


def test_boxes_to_frame_roundtrip():
    pose = pose_matrix(3.0, -2.0, LIDAR_HEIGHT, 0.7)
    box = np.array([[10.0, 4.0, 0.8, 4.0, 2.0, 1.6, 0.2]])
    local = boxes_to_frame(box, pose)
    corners_w = box_corners(box)[0]
    corners_l = box_corners(local)[0]
    back = corners_l @ pose[:3, :3].T + pose[:3, 3]
    assert np.allclose(back, corners_w)
