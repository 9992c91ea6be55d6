"""Cam4DOcc labels of one window: inflated-box segmentation, instance and flow (reference §2.3, §2.5).

Upstream: ``LoadInstanceWithFlow`` (``get_poly_region``, ``fill_occupancy``, ``get_label``,
``generate_flow``, ``get_flow_label``).  Rules:

- every box (global pose) goes into the **present** frame's LiDAR coordinates
  (``inv(E2G_present @ L2E_present)``); if **all 8 corners** lie inside the range
  (``lower <= corner <= upper`` per axis) their indices are ``round((p - lower) / voxel)``
  (half to even, as numpy / torch) and the box fills the **inclusive axis-aligned** index box of
  those corners (clipped to the grid, as upstream's mask over the voxel indices); boxes not fully
  inside are dropped for that frame;
- a future frame (index >= past) draws a track only if that track was drawn in an observed frame;
- tracks are drawn in order, so later tracks overwrite earlier ones where boxes overlap;
- flow (backward, centripetal) on the ``stride``-times coarser grid: per stride^3 block the
  instance id by ``torch.mode`` with every empty voxel a distinct negative placeholder (so a
  strict majority id wins, ties go to the smallest value, and a block where nothing repeats is
  background); then for track k at its first recorded frame t0 every voxel gets
  ``round(centroid_k(t0)) - voxel``, and at a later frame t ``round(centroid_k(t-1)) - voxel``,
  skipped when k is absent at t or t-1; centroids are float32 means (as upstream), voxel units of
  the coarse grid, channels (x, y, z); everything else is ignore.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..cam4docc.labels import WindowLabels
from ..cam4docc.layout import quaternion_to_matrix
from .instances import Track

#: nuScenes ``Box.corners``: x along the length, y along the width, z along the height
CORNER_SIGNS = np.array([[1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1],
                         [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1]], np.float64)


@dataclass(frozen=True)
class LabelGrid:
    """The label grid (present LiDAR frame) and the flow grid ``stride`` times coarser."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    voxel: float
    shape: tuple[int, int, int]
    stride: int

    @classmethod
    def from_config(cls, grid) -> LabelGrid:
        """From a ``GridConfig``; the label grid must split into whole flow blocks."""
        shape = tuple(int(n) for n in grid.label_shape)
        if any(n % grid.feature_stride for n in shape):
            raise ValueError(f"grid {shape} is not divisible by feature_stride {grid.feature_stride} "
                             f"(flow blocks must tile the label grid, as upstream's reshape)")
        return cls(tuple(grid.lower), tuple(grid.upper), float(grid.label_voxel), shape,
                   int(grid.feature_stride))

    @property
    def coarse_shape(self) -> tuple[int, int, int]:
        """The flow grid (label grid / stride)."""
        return tuple(n // self.stride for n in self.shape)


@dataclass
class Window:
    """Dense-free result of one window: per frame sparse rows, ready for either writer."""

    seg: list[tuple[np.ndarray, np.ndarray]]  # (coords (N,3) int64, semantic id (N,) uint8)
    instance: list[np.ndarray]  # (N,) int64 instance ids, same rows as seg
    flow: list[tuple[np.ndarray, np.ndarray]]  # (coords (M,3) int64 coarse, vectors (M,3) float32)

    def compact(self) -> WindowLabels:
        """The labels for ``write_compact`` (instance ids included)."""
        return WindowLabels(self.seg, self.flow, [ids.astype(np.uint16) for ids in self.instance])

    def ragged(self) -> dict[str, list[np.ndarray]]:
        """Upstream's per-frame rows: segmentation / instance (x, y, z, id) int64, flow
        (x, y, z, fx, fy, fz) float32."""
        return {
            "segmentation": [np.concatenate([c, s[:, None].astype(np.int64)], 1) for c, s in self.seg],
            "instance": [np.concatenate([c, i[:, None]], 1) for (c, _), i in zip(self.seg, self.instance)],
            "flow": [np.concatenate([c.astype(np.float32), v], 1) for c, v in self.flow],
        }


def box_corners(translation, size, rotation) -> np.ndarray:
    """(8, 3) corners of a nuScenes box (centre, w l h, wxyz quaternion) in its frame."""
    w, length, h = size
    local = CORNER_SIGNS * (np.array([length, w, h], np.float64) / 2.0)
    return local @ quaternion_to_matrix(rotation).T + np.asarray(translation, np.float64)


def box_index_range(corners_global: np.ndarray, to_present: np.ndarray,
                    grid: LabelGrid) -> tuple[np.ndarray, np.ndarray] | None:
    """Inclusive (lo, hi) voxel indices of a box's AABB in the present frame, or None when any
    corner is outside the range."""
    pts = corners_global @ to_present[:3, :3].T + to_present[:3, 3]
    lower, upper = np.asarray(grid.lower), np.asarray(grid.upper)
    if not (np.all(pts.min(0) >= lower) and np.all(pts.max(0) <= upper)):
        return None
    idx = np.rint((pts - lower) / grid.voxel).astype(np.int64)
    return idx.min(0), idx.max(0)


def window_labels(tracks: list[Track], to_present: np.ndarray, frames: int, past: int,
                  grid: LabelGrid) -> Window:
    """Segmentation, instance and flow of one window (module docstring rules)."""
    inst_grid = np.zeros(grid.shape, np.int32)
    sem_grid = np.zeros(grid.shape, np.uint8)
    corners = {t.token: {} for t in tracks}
    drawn: set[str] = set()
    seg, instance, coarse = [], [], []
    for f in range(frames):
        fills = []
        for track in tracks:
            pose = track.pose_at(f)
            if pose is None:
                continue
            key = (tuple(pose[0]), tuple(pose[1]))  # held poses repeat: transform once
            if key not in corners[track.token]:
                corners[track.token][key] = box_corners(pose[0], track.size, pose[1])
            region = box_index_range(corners[track.token][key], to_present, grid)
            if region is None:
                continue
            if f >= past and track.token not in drawn:
                continue  # first drawn in the future: left out (free)
            drawn.add(track.token)
            fills.append((region, track))
        slices = [_clipped(lo, hi, grid.shape) for (lo, hi), _ in fills]
        for sl, (_, track) in zip(slices, fills):  # later tracks overwrite earlier ones
            inst_grid[sl] = track.instance_id
            sem_grid[sl] = track.semantic_id
        # the filled voxels, sorted (= C order): from the boxes, not a scan of the whole grid
        linear = _sorted_unique(np.concatenate([_linear_indices(sl, grid.shape) for sl in slices])) \
            if slices else np.zeros(0, np.int64)
        coords = np.stack(np.unravel_index(linear, grid.shape), 1).astype(np.int64)
        seg.append((coords, sem_grid.reshape(-1)[linear].copy()))
        instance.append(inst_grid.reshape(-1)[linear].astype(np.int64))
        coarse.append(mode_downsample(inst_grid, coords, grid))
        for sl in slices:  # clear only what was filled (cheaper than the whole grid)
            inst_grid[sl] = 0
            sem_grid[sl] = 0
    return Window(seg, instance, flow_rows(tracks, coarse, grid))


def _clipped(lo: np.ndarray, hi: np.ndarray, shape) -> tuple[slice, slice, slice]:
    """The inclusive index box [lo, hi] as slices clipped to the grid (upstream masks the same)."""
    return tuple(slice(max(int(a), 0), min(int(b), n - 1) + 1) for a, b, n in zip(lo, hi, shape))


def _linear_indices(sl: tuple[slice, slice, slice], shape) -> np.ndarray:
    """C-order linear indices of the voxels of a box of slices."""
    x, y, z = (np.arange(s.start, s.stop, dtype=np.int64) for s in sl)
    return ((x[:, None, None] * shape[1] + y[None, :, None]) * shape[2] + z[None, None, :]).reshape(-1)


def _sorted_unique(values: np.ndarray) -> np.ndarray:
    """Sorted distinct values (sort + neighbour test: faster here than numpy 2's hashing unique)."""
    values = np.sort(values)
    keep = np.ones(len(values), bool)
    keep[1:] = values[1:] != values[:-1]
    return values[keep]


def mode_downsample(inst_grid: np.ndarray, coords: np.ndarray, grid: LabelGrid) -> np.ndarray:
    """The coarse instance grid: ``torch.mode`` per block over its ``stride^3`` ids, empty voxels
    as distinct negative placeholders (-> background when they win); only occupied blocks are
    evaluated (all-empty blocks are background anyway)."""
    s = grid.stride
    out = np.zeros(grid.coarse_shape, np.int32)
    if not len(coords):
        return out
    occupied = np.zeros(int(np.prod(grid.coarse_shape)), bool)
    occupied[np.ravel_multi_index(tuple((coords // s).T), grid.coarse_shape)] = True
    blocks = np.stack(np.unravel_index(np.flatnonzero(occupied), grid.coarse_shape), 1)  # (B, 3)
    offsets = np.stack(np.meshgrid(*[np.arange(s)] * 3, indexing="ij"), -1).reshape(-1, 3)  # (s^3, 3)
    cells = blocks[:, None, :] * s + offsets[None]  # (B, s^3, 3)
    values = torch.from_numpy(inst_grid[cells[..., 0], cells[..., 1], cells[..., 2]].astype(np.int64))
    placeholders = -torch.arange(1, s ** 3 + 1, dtype=torch.int64).expand_as(values)
    values = torch.where(values == 0, placeholders, values)
    winner = torch.mode(values, dim=-1).values.clamp_min(0).numpy()
    out[blocks[:, 0], blocks[:, 1], blocks[:, 2]] = winner
    return out


def _voxels_by_id(coarse: np.ndarray) -> dict[int, np.ndarray]:
    """``{instance id: (n, 3) coarse voxel indices}`` of one frame (C order within an id)."""
    linear = np.flatnonzero(coarse)
    ids = coarse.reshape(-1)[linear]
    order = np.argsort(ids, kind="stable")
    linear, ids = linear[order], ids[order]
    cuts = np.flatnonzero(np.diff(ids)) + 1
    coords = np.stack(np.unravel_index(linear, coarse.shape), 1).astype(np.int64)
    return {int(group[0]): c for group, c in zip(np.split(ids, cuts), np.split(coords, cuts))} if len(ids) else {}


def flow_rows(tracks: list[Track], coarse: list[np.ndarray], grid: LabelGrid) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame (coords, vectors) of the valid flow voxels (module docstring rule)."""
    frames = len(coarse)
    flow = np.zeros((frames,) + grid.coarse_shape + (3,), np.float32)
    valid = np.zeros((frames,) + grid.coarse_shape, bool)
    members = [_voxels_by_id(c) for c in coarse]
    nothing = np.zeros((0, 3), np.int64)

    def voxels(f: int, instance_id: int) -> np.ndarray:
        """Coarse voxels of an instance at frame f (empty when absent)."""
        return members[f].get(instance_id, nothing)

    def centre(points: np.ndarray) -> np.ndarray:
        """Rounded centroid of voxel indices."""
        # upstream: float32 mean, then torch.round (half to even) == np.rint
        return np.rint(points.sum(0).astype(np.float32) / np.float32(len(points)))

    for track in tracks:
        t0 = track.timesteps[0]
        first = voxels(t0, track.instance_id)
        if len(first):
            flow[t0][tuple(first.T)] = centre(first) - first
            valid[t0][tuple(first.T)] = True
        for t in track.timesteps[1:]:
            now, before = voxels(t, track.instance_id), voxels(t - 1, track.instance_id)
            if not len(now) or not len(before):
                continue
            flow[t][tuple(now.T)] = centre(before) - now
            valid[t][tuple(now.T)] = True
    out = []
    for f in range(frames):
        where = np.argwhere(valid[f]).astype(np.int64)
        out.append((where, flow[f][tuple(where.T)].astype(np.float32).reshape(-1, 3)))
    return out
