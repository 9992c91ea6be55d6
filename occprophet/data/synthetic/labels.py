"""Cam4DOcc-style labels from box tracks: occupancy, backward-centripetal flow, ego motion.

Every label frame is expressed in the **present** frame's ego coordinates (frame ``T - 1``).

Rules (Cam4DOcc, reference §2.2-2.6), as applied here:

- An agent is *accepted* at the first observed frame where it is alive and more than
  ``min_visibility`` (40 %, nuScenes visibility bucket > 1) of its projected pixels are visible in
  the cameras; agents never accepted during the observed frames are free in **every** frame
  ("objects first seen in the future are free").  From its acceptance frame on, frames where the
  agent is missing (not alive) carry its previous pose.  The 1 m hysteresis of Cam4DOcc's
  ``refine_instance_poly`` is **not** applied: boxes move every frame.
- Inflated GMO: the 8 corners are indexed ``round((p - lower) / voxel)`` and the inclusive index
  AABB is filled; a box whose 8 corners are not all inside ``[lower, upper)`` is dropped for that
  frame, and an agent is drawn at all only if it was drawn (fully inside) in an observed frame.
- Fine-grained GMO / GSO: a voxel is occupied when its centre lies inside the rotated box (parts
  outside the grid are simply cut off); a box thinner than a voxel that contains no centre keeps
  the voxel column under its centre (so pedestrians and poles never vanish on coarse grids).
  GSO = static structure (buildings, walls, poles, barriers, vegetation); the drivable ground is
  free unless ``ground_gso`` is set.
- Task composition as in OccProphet's detector: ``inflated-gmo`` boxes; ``fine-gmo`` fine agents;
  ``inflated-gmo+fine-gso`` the fine 3-class map with the inflated box voxels overwritten to GMO;
  ``fine-gmo+fine-gso`` the fine 3-class map.  Later agents overwrite earlier ones.  No voxel is
  marked 255 (ignore), as in Cam4DOcc after its remaps.
- Flow (feature grid, stride s): each s^3 block takes the instance id that is strictly most
  frequent over its cells, empty cells counting as distinct placeholders (``torch.mode`` on the
  upstream placeholder trick: an id needs >= 2 cells unless the block has no empty cell);
  for a block of instance i at frame k the flow is ``round(c_i(k-1)) - block`` (feature-voxel
  units, channels x, y, z) where ``c_i`` is the mean block coordinate of instance i; at the first
  frame where i appears on the feature grid ``c_i(k)`` is used; if i is absent at k-1 but seen
  earlier, the block has no flow.  ``flow_valid`` marks the blocks with flow; elsewhere 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...config import Config, GridConfig
from .render import box_corners
from .scene import Scene, yaw_of

__all__ = [
    "BoxTracks", "build_tracks", "boxes_to_frame", "ego_motion", "grid_of", "gmo_mode",
    "inflated_cells", "fine_cells", "static_gso", "occupancy_and_flow", "flow_from_instances",
    "constant_velocity_occupancy",
]


@dataclass(frozen=True)
class Grid:
    lower: np.ndarray  # (3,)
    upper: np.ndarray
    voxel: float
    shape: tuple[int, int, int]
    stride: int

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        return tuple(n // self.stride for n in self.shape)


def grid_of(grid: GridConfig) -> Grid:
    return Grid(np.asarray(grid.lower, np.float64), np.asarray(grid.upper, np.float64),
                float(grid.label_voxel), tuple(grid.label_shape), int(grid.feature_stride))


def gmo_mode(task: str) -> str:
    return "inflated" if task.startswith("inflated") else "fine"


# --------------------------------------------------------------------------------- tracks

@dataclass
class BoxTracks:
    """Per-agent box tracks of one sequence in the present frame's ego coordinates.

    ``boxes`` (K, S, 7) float32 (x, y, z, l, w, h, yaw) after hold-filling, NaN where the agent has
    no track; ``valid`` (K, S) where it has one; ``annotated`` (K, S) where the box is its own
    (not held); ``accepted`` (K,) passed the observed-frame visibility rule, at ``first_frame``;
    ``kept_inflated`` / ``kept_fine`` (K,) drawn by the inflated / fine rasteriser;
    ``inside`` (K, S) all 8 corners inside the grid; ``instance_id`` (K,) 1..K; ``cls`` (K,)
    agent class index; ``visibility`` (T, K) visible fraction per observed frame (NaN: not seen).
    """

    boxes: np.ndarray
    valid: np.ndarray
    annotated: np.ndarray
    accepted: np.ndarray
    first_frame: np.ndarray
    kept_inflated: np.ndarray
    kept_fine: np.ndarray
    inside: np.ndarray
    instance_id: np.ndarray
    cls: np.ndarray
    visibility: np.ndarray
    present: int

    def kept(self, task: str) -> np.ndarray:
        return self.kept_inflated if gmo_mode(task) == "inflated" else self.kept_fine

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def boxes_to_frame(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World boxes (..., 7) -> boxes in the ego frame of ``pose`` (4x4 ego -> world, yaw-only)."""
    inv = np.linalg.inv(pose)
    out = np.array(boxes, dtype=np.float64, copy=True)
    c = out[..., :3]
    out[..., :3] = c @ inv[:3, :3].T + inv[:3, 3]
    out[..., 6] = _wrap(out[..., 6] - yaw_of(pose))
    return out


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _inside(corners: np.ndarray, grid: Grid) -> np.ndarray:
    return np.all((corners >= grid.lower) & (corners < grid.upper), axis=(-1, -2))


def _overlaps(corners: np.ndarray, grid: Grid) -> np.ndarray:
    return np.all((corners.max(-2) > grid.lower) & (corners.min(-2) < grid.upper), axis=-1)


def build_tracks(scene: Scene, cfg: Config, visibility: np.ndarray | None = None,
                 min_visibility: float = 0.4) -> BoxTracks:
    """Box tracks in the present frame with Cam4DOcc's acceptance and hold-fill rules.

    ``visibility`` (T, K): visible fraction of each agent per observed frame (from
    :func:`~.render.render`; NaN or 0 where it projects to no pixel).  ``None`` disables the
    visibility filter (an agent alive in an observed frame whose box overlaps the grid counts).
    """
    t_obs = cfg.model.past_frames
    present = t_obs - 1
    grid = grid_of(cfg.grid)
    k, s = scene.agent_boxes.shape[:2]
    boxes = boxes_to_frame(scene.agent_boxes, scene.ego_poses[present])  # (K,S,7)
    overlaps = _overlaps(box_corners(boxes), grid)
    alive = scene.agent_alive
    if visibility is None:
        ok = alive[:, :t_obs] & overlaps[:, :t_obs]
        vis = np.full((t_obs, k), np.nan, np.float32)
    else:
        vis = np.asarray(visibility, np.float32)
        ok = alive[:, :t_obs] & (np.nan_to_num(vis.T, nan=0.0) > min_visibility)
    accepted = ok.any(axis=1)
    first = np.where(accepted, np.argmax(ok, axis=1), s)
    frame_idx = np.arange(s)[None]
    annotated = alive & (frame_idx >= first[:, None])
    valid = frame_idx >= first[:, None]
    # hold-fill: missing frames after acceptance carry the previous pose
    filled = boxes.copy()
    filled[~valid] = np.nan
    for f in range(1, s):
        hold = valid[:, f] & ~annotated[:, f]
        filled[hold, f] = filled[hold, f - 1]
    corners = box_corners(np.nan_to_num(filled))
    inside = _inside(corners, grid) & valid
    overlaps = _overlaps(corners, grid) & valid
    kept_inflated = accepted & inside[:, :t_obs].any(axis=1)
    kept_fine = accepted & overlaps[:, :t_obs].any(axis=1)
    return BoxTracks(
        boxes=filled.astype(np.float32), valid=valid, annotated=annotated, accepted=accepted,
        first_frame=first, kept_inflated=kept_inflated, kept_fine=kept_fine, inside=inside,
        instance_id=np.arange(1, k + 1, dtype=np.int64), cls=scene.agent_class.copy(),
        visibility=vis, present=present)


# ----------------------------------------------------------------------------- rasterisers

def inflated_cells(box: np.ndarray, grid: Grid) -> tuple[slice, slice, slice] | None:
    """Cam4DOcc's inflated rasterisation of one box: the index AABB of its rounded corners, or
    ``None`` when not all 8 corners are inside the grid range."""
    corners = box_corners(box)
    if not _inside(corners, grid):
        return None
    idx = np.round((corners - grid.lower) / grid.voxel).astype(np.int64)
    lo = idx.min(0)
    hi = np.minimum(idx.max(0), np.array(grid.shape) - 1)
    return tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi))


def fine_cells(box: np.ndarray, grid: Grid, min_one: bool = True
               ) -> tuple[tuple[slice, slice, slice], np.ndarray] | None:
    """Exact rasterisation: the voxels whose centre lies in the rotated box, as (block, mask).

    With ``min_one`` a box that contains no voxel centre (thinner than a voxel) still occupies the
    column of voxels under its centre over its height (at least the voxel holding its centre), so
    that small agents do not vanish on coarse grids - as a LiDAR-voxelised label would keep them.
    """
    box = np.asarray(box, np.float64)
    corners = box_corners(box)
    shape = np.array(grid.shape)
    lo = np.ceil((corners.min(0) - grid.lower) / grid.voxel - 0.5 - 1e-9).astype(np.int64)
    hi = np.floor((corners.max(0) - grid.lower) / grid.voxel - 0.5 + 1e-9).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, shape - 1)
    if np.all(hi >= lo):
        cx = grid.lower[0] + (np.arange(lo[0], hi[0] + 1) + 0.5) * grid.voxel - box[0]
        cy = grid.lower[1] + (np.arange(lo[1], hi[1] + 1) + 0.5) * grid.voxel - box[1]
        cz = grid.lower[2] + (np.arange(lo[2], hi[2] + 1) + 0.5) * grid.voxel - box[2]
        c, s = math.cos(box[6]), math.sin(box[6])
        eps = 1e-6
        lx = c * cx[:, None] + s * cy[None, :]
        ly = -s * cx[:, None] + c * cy[None, :]
        inxy = (np.abs(lx) <= box[3] / 2 + eps) & (np.abs(ly) <= box[4] / 2 + eps)
        inz = np.abs(cz) <= box[5] / 2 + eps
        mask = inxy[:, :, None] & inz[None, None, :]
        if mask.any():
            return tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi)), mask
    if not min_one:
        return None
    centre = np.floor((box[:3] - grid.lower) / grid.voxel).astype(np.int64)
    if np.any(centre < 0) or np.any(centre >= shape):
        return None
    z0, z1 = lo[2], hi[2]
    if z1 < z0:
        z0 = z1 = centre[2]
    sl = (slice(int(centre[0]), int(centre[0]) + 1), slice(int(centre[1]), int(centre[1]) + 1),
          slice(int(z0), int(z1) + 1))
    return sl, np.ones((1, 1, int(z1 - z0 + 1)), bool)


def static_gso(scene: Scene, cfg: Config, ground_gso: bool = False) -> np.ndarray:
    """(X, Y, Z) bool: fine-grained static structure in the present frame."""
    grid = grid_of(cfg.grid)
    present = cfg.model.past_frames - 1
    out = np.zeros(grid.shape, bool)
    if len(scene.static_boxes):
        boxes = boxes_to_frame(scene.static_boxes, scene.ego_poses[present])
        corners = box_corners(boxes)
        for b in np.nonzero(_overlaps(corners, grid))[0]:
            cells = fine_cells(boxes[b], grid)
            if cells is not None:
                out[cells[0]] |= cells[1]
    if ground_gso:
        # the flat world's ground plane z = 0 lies in one voxel layer of the present frame
        z_ground = -float(scene.ego_poses[present, 2, 3])
        iz = int(math.floor((z_ground - grid.lower[2]) / grid.voxel))
        if 0 <= iz < grid.shape[2]:
            out[:, :, iz] = True
    return out


def _draw_agents(occ: np.ndarray, inst: np.ndarray | None, boxes: np.ndarray, ids: np.ndarray,
                 draw_fine: np.ndarray, draw_inflated: np.ndarray, grid: Grid, task: str,
                 drawn: list | None = None) -> None:
    """Draw one frame's agents into ``occ`` (uint8 classes) and ``inst`` (instance ids); the
    blocks written in ``inst`` are appended to ``drawn`` (a list) when given."""
    fine_instances = gmo_mode(task) == "fine"
    for b in np.nonzero(draw_fine)[0]:
        cells = fine_cells(boxes[b], grid)
        if cells is None:
            continue
        sl, mask = cells
        occ[sl][mask] = 1
        if inst is not None and fine_instances:
            inst[sl][mask] = ids[b]
            if drawn is not None:
                drawn.append(sl)
    for b in np.nonzero(draw_inflated)[0]:
        sl = inflated_cells(boxes[b], grid)
        if sl is None:
            continue
        occ[sl] = 1
        if inst is not None:
            inst[sl] = ids[b]
            if drawn is not None:
                drawn.append(sl)


def _draw_flags(task: str, kept_inflated: np.ndarray, kept_fine: np.ndarray, valid: np.ndarray):
    uses_fine = task.startswith("fine") or task.endswith("fine-gso")
    uses_inflated = task.startswith("inflated")
    draw_fine = kept_fine & valid if uses_fine else np.zeros_like(valid)
    draw_inflated = kept_inflated & valid if uses_inflated else np.zeros_like(valid)
    return draw_fine, draw_inflated


# ------------------------------------------------------------------------------------ flow

def _block_instances(inst: np.ndarray, stride: int, cells: np.ndarray | None = None):
    """Majority-vote instance per feature block: (block coords (n,3), ids (n,)).

    ``cells``: sorted flat indices that hold every non-zero of ``inst`` (:func:`_cells_of`), so
    that the 10 M-voxel volume of the paper grid is not scanned.
    """
    flat = np.flatnonzero(inst) if cells is None else cells[inst.ravel()[cells] != 0]
    if len(flat) == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    ids = inst.ravel()[flat].astype(np.int64)
    ix, iy, iz = np.unravel_index(flat, inst.shape)
    fx, fy, fz = (n // stride for n in inst.shape)
    bx, by, bz = ix // stride, iy // stride, iz // stride
    keep = (bx < fx) & (by < fy) & (bz < fz)
    block = ((bx * fy + by) * fz + bz)[keep]
    ids = ids[keep]
    span = int(ids.max()) + 1
    key, count = np.unique(block * span + ids, return_counts=True)
    ublock, uid = key // span, key % span
    cells = np.bincount(np.searchsorted(np.unique(ublock), ublock), weights=count)
    order = np.lexsort((uid, -count, ublock))
    ublock, uid, count = ublock[order], uid[order], count[order]
    first = np.ones(len(ublock), bool)
    first[1:] = ublock[1:] != ublock[:-1]
    wb, wid, wc = ublock[first], uid[first], count[first]
    full = cells == stride ** 3  # block without empty cells: a single-cell id still wins
    win = (wc >= 2) | full
    wb, wid = wb[win], wid[win]
    coords = np.stack(np.unravel_index(wb, (fx, fy, fz)), axis=1)
    return coords, wid


#: above this many label voxels (the paper grid has 10.5 M) instances are read from the drawn blocks
SPARSE_SCAN_VOXELS = 1 << 20


def _cells_of(blocks: list, shape: tuple[int, int, int]) -> np.ndarray:
    """Sorted unique flat indices of the voxels of index blocks (tuples of 3 slices)."""
    if not blocks:
        return np.zeros(0, np.int64)
    _, ny, nz = shape
    parts = [((np.arange(a.start, a.stop)[:, None, None] * ny + np.arange(b.start, b.stop)[None, :, None]) * nz
              + np.arange(c.start, c.stop)[None, None, :]).ravel() for a, b, c in blocks]
    return np.unique(np.concatenate(parts))


def flow_from_instances(instances, stride: int, feature_shape) -> tuple[np.ndarray, np.ndarray]:
    """Backward-centripetal flow from per-frame instance volumes (iterable of (X, Y, Z) ids).

    Returns flow (S, 3, X', Y', Z') float32 and flow_valid (S, X', Y', Z') bool.
    """
    vols = list(instances)
    s = len(vols)
    flow = np.zeros((s, 3) + tuple(feature_shape), np.float32)
    valid = np.zeros((s,) + tuple(feature_shape), bool)
    prev: dict[int, np.ndarray] = {}
    seen: set[int] = set()
    for f, vol in enumerate(vols):
        coords, ids = vol if isinstance(vol, tuple) else _block_instances(vol, stride)
        cur: dict[int, np.ndarray] = {}
        for i in np.unique(ids):
            cur[int(i)] = coords[ids == i].mean(axis=0)
        for i, c in cur.items():
            if i in prev:
                target = np.round(prev[i])
            elif i not in seen:
                target = np.round(c)
            else:
                continue  # absent at k-1 after having been seen: no flow
            sel = coords[ids == i]
            flow[f, :, sel[:, 0], sel[:, 1], sel[:, 2]] = (target[None] - sel).astype(np.float32)  # (n, 3)
            valid[f, sel[:, 0], sel[:, 1], sel[:, 2]] = True
        seen.update(cur)
        prev = cur
    return flow, valid


# ----------------------------------------------------------------------------- labels

def occupancy_and_flow(scene: Scene, tracks: BoxTracks, cfg: Config, ground_gso: bool = False):
    """occupancy (S, X, Y, Z) uint8, flow (S, 3, X', Y', Z') float32, flow_valid (S, X', Y', Z')."""
    grid = grid_of(cfg.grid)
    task = cfg.data.task
    s = tracks.boxes.shape[1]
    occ = np.zeros((s,) + grid.shape, np.uint8)
    gso = static_gso(scene, cfg, ground_gso) if task.endswith("fine-gso") else None
    draw_fine, draw_inflated = _draw_flags(task, tracks.kept_inflated[:, None],
                                           tracks.kept_fine[:, None], tracks.valid)
    inst = np.zeros(grid.shape, np.uint16)
    per_frame = []
    boxes = np.nan_to_num(tracks.boxes.astype(np.float64))
    for f in range(s):
        if gso is not None:
            occ[f][gso] = 2
        drawn: list = []
        _draw_agents(occ[f], inst, boxes[:, f], tracks.instance_id, draw_fine[:, f],
                     draw_inflated[:, f], grid, task, drawn)
        if inst.size > SPARSE_SCAN_VOXELS:  # visit only the drawn blocks, then clear just them
            cells = _cells_of(drawn, grid.shape)
            per_frame.append(_block_instances(inst, grid.stride, cells))
            inst.ravel()[cells] = 0
        else:  # small grids: one scan of the volume is cheaper than a Python pass over the blocks
            per_frame.append(_block_instances(inst, grid.stride))
            inst[:] = 0
    flow, flow_valid = flow_from_instances(per_frame, grid.stride, grid.feature_shape)
    return occ, flow, flow_valid


def ego_motion(ego_poses: np.ndarray) -> np.ndarray:
    """(S, 4, 4) float32: ego frame k -> ego frame k+1 = inv(P_{k+1}) @ P_k; identity for the last."""
    s = ego_poses.shape[0]
    out = np.tile(np.eye(4), (s, 1, 1))
    for k in range(s - 1):
        out[k] = np.linalg.inv(ego_poses[k + 1]) @ ego_poses[k]
    return out.astype(np.float32)


def constant_velocity_occupancy(tracks: BoxTracks, cfg: Config,
                                present_occupancy: np.ndarray | None = None) -> np.ndarray:
    """Constant-velocity baseline: (T', X, Y, Z) uint8 for the last T' = future_frames + 2 frames.

    Each labelled agent's box moves on with its (present-1 -> present) displacement and yaw change
    per frame (zero when it has no box at present-1); boxes are drawn with the same rasterisers and
    task rules as the ground truth.  For 3-class tasks the present frame's GSO voxels
    (``present_occupancy == 2``) are copied into every slot when ``present_occupancy`` is given.
    """
    grid = grid_of(cfg.grid)
    task = cfg.data.task
    p = tracks.present
    s = tracks.boxes.shape[1]
    n_out = cfg.model.future_frames + 2
    frames = list(range(s - n_out, s))
    boxes = np.nan_to_num(tracks.boxes.astype(np.float64))
    cur = boxes[:, p]
    has_prev = tracks.valid[:, p - 1] if p >= 1 else np.zeros(len(cur), bool)
    delta = np.where(has_prev[:, None], cur - boxes[:, max(p - 1, 0)], 0.0)
    delta[:, 6] = _wrap(delta[:, 6])
    delta[:, 3:6] = 0.0
    draw_fine, draw_inflated = _draw_flags(task, tracks.kept_inflated, tracks.kept_fine,
                                           tracks.valid[:, p])
    out = np.zeros((n_out,) + grid.shape, np.uint8)
    for j, f in enumerate(frames):
        if present_occupancy is not None and task.endswith("fine-gso"):
            out[j][np.asarray(present_occupancy) == 2] = 2
        moved = cur + (f - p) * delta
        _draw_agents(out[j], None, moved, tracks.instance_id, draw_fine, draw_inflated, grid, task)
    return out


def back_project(depth: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray) -> np.ndarray:
    """Depth (H, W) along camera z -> (H, W, 3) points in the camera's ego frame (pixel centres)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - intrinsics[0, 2]) / intrinsics[0, 0] * depth
    y = (v - intrinsics[1, 2]) / intrinsics[1, 1] * depth
    pts = np.stack([x, y, depth], axis=-1)
    return pts @ cam_to_ego[:3, :3].T + cam_to_ego[:3, 3]


