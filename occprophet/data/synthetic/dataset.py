"""``SyntheticDataset``: procedural sequences generated on the fly, in the batch contract.

One item = one 7-frame sequence (T = ``model.past_frames`` observed + ``model.future_frames``),
a pure function of (``data.seed``, split, index): scene (``scene.py``) -> camera images of the
observed frames (``render.py``) -> box tracks, occupancy and flow labels in the present frame
(``labels.py``).  Nothing is written to disk; items are cheap enough to be made inside DataLoader
workers (see :func:`bench`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from ...config import Config
from ..batch import IMAGE_MEAN, IMAGE_STD, collate, sequence_frames
from ..rig import surround_rig
from .labels import BoxTracks, build_tracks, ego_motion, occupancy_and_flow
from .render import render
from .scene import Scene, generate_scene, scene_rng

SPLITS = ("train", "val")


def scene_extent(cfg: Config) -> float:
    """Half-size (m) of the furnished world around the ego path: the grid plus 20 m of view."""
    g = cfg.grid
    return max(abs(v) for v in (*g.lower[:2], *g.upper[:2])) + 20.0


@dataclass
class SyntheticSequence:
    """Everything generated for one sequence (the sample plus what made it)."""

    scene: Scene
    tracks: BoxTracks
    images: np.ndarray  # (T, N, H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (T, N, H, W) float32, 0 = sky
    hit: np.ndarray  # (T, N, H, W) int32 hit codes (render.SKY / GROUND / box)
    intrinsics: np.ndarray  # (N, 3, 3)
    cam_to_ego: np.ndarray  # (N, 4, 4)
    occupancy: np.ndarray  # (S, X, Y, Z) uint8
    flow: np.ndarray  # (S, 3, X', Y', Z') float32
    flow_valid: np.ndarray  # (S, X', Y', Z') bool
    ego_motion: np.ndarray  # (S, 4, 4) float32
    sequence_id: str
    present_token: str
    timings: dict


def generate_sequence(cfg: Config, split: str = "train", index: int = 0, *, ground_gso: bool = True,
                      visibility_filter: bool = True, density: float = 1.0,
                      scene: Scene | None = None) -> SyntheticSequence:
    """Generate sequence ``index`` of ``split`` (or label a given ``scene``)."""
    t0 = time.perf_counter()
    t_obs = cfg.model.past_frames
    s = sequence_frames(cfg)
    sequence_id = f"synthetic-{split}-{cfg.data.seed}-{index:06d}"
    if scene is None:
        rng = scene_rng(cfg.data.seed, split, index)
        scene = generate_scene(rng, s, 1.0 / cfg.data.frame_rate_hz, scene_extent(cfg),
                               name=sequence_id, present=t_obs - 1, density=density,
                               focus=scene_extent(cfg) - 20.0)
    if scene.num_frames != s:
        raise ValueError(f"scene has {scene.num_frames} frames, the config wants {s}")
    t1 = time.perf_counter()
    k, e = surround_rig(cfg.cameras.names, tuple(cfg.cameras.image_size))
    out = render(scene, k, e, tuple(cfg.cameras.image_size), range(t_obs))
    t2 = time.perf_counter()
    vis = None
    if visibility_filter:
        proj = out["agent_projected"]
        with np.errstate(invalid="ignore", divide="ignore"):
            vis = np.where(proj > 0, out["agent_visible"] / np.maximum(proj, 1), np.nan)
    tracks = build_tracks(scene, cfg, vis)
    occ, flow, flow_valid = occupancy_and_flow(scene, tracks, cfg, ground_gso=ground_gso)
    t3 = time.perf_counter()
    return SyntheticSequence(
        scene=scene, tracks=tracks, images=out["images"], depth=out["depth"], hit=out["hit"],
        intrinsics=k.astype(np.float32), cam_to_ego=e.astype(np.float32), occupancy=occ,
        flow=flow, flow_valid=flow_valid, ego_motion=ego_motion(scene.ego_poses),
        sequence_id=sequence_id, present_token=f"{sequence_id}-f{t_obs - 1}",
        timings={"scene_s": t1 - t0, "render_s": t2 - t1, "labels_s": t3 - t2})


_MEAN = np.asarray(IMAGE_MEAN, np.float32)
_STD = np.asarray(IMAGE_STD, np.float32)
_MEAN_T, _STD_T = torch.from_numpy(_MEAN).view(3, 1, 1), torch.from_numpy(_STD).view(3, 1, 1)


def to_sample(seq: SyntheticSequence, debug: bool = False, depth: bool = False,
              cameras: bool = True) -> dict:
    """The batch contract without the batch dimension (+ metadata strings).

    ``depth`` adds the optional ``depth`` targets (T, N, H, W): the rendered camera-z depth in
    metres, 0 for sky (dense, unlike LiDAR).  ``debug`` adds ``depth`` and ``hit`` (T, N, H, W).
    ``cameras=False`` (a ``model.input: occupancy`` model) leaves out the camera keys: labels,
    ego motion and metadata only (the images are still rendered: the labels' visibility filter
    is computed from them).
    """
    sample = {
        "ego_motion": torch.from_numpy(seq.ego_motion),
        "occupancy": torch.from_numpy(seq.occupancy),
        "flow": torch.from_numpy(seq.flow),
        "flow_valid": torch.from_numpy(seq.flow_valid),
        "sequence_id": seq.sequence_id,
        "present_token": seq.present_token,
        "dataset": "synthetic",
    }
    if not cameras and not debug:
        return sample
    t, n, h, w = seq.images.shape[:4]
    # (T,N,H,W,3) -> (T,N,3,H,W), (x - mean) / std: numpy's float32 arithmetic, in place in the
    # output tensor (a third of the time of numpy's temporaries at paper size)
    images = torch.empty((t, n, 3, h, w), dtype=torch.float32)
    images.copy_(torch.from_numpy(seq.images).permute(0, 1, 4, 2, 3))
    images.sub_(_MEAN_T).div_(_STD_T)
    sample.update({
        "images": images,
        "intrinsics": torch.from_numpy(np.broadcast_to(seq.intrinsics, (t, n, 3, 3)).copy()),
        "cam_to_ego": torch.from_numpy(np.broadcast_to(seq.cam_to_ego, (t, n, 4, 4)).copy()),
        "img_aug": torch.eye(3).expand(t, n, 3, 3).clone(),
    })
    if depth or debug:
        sample["depth"] = torch.from_numpy(seq.depth)
    if debug:
        sample["hit"] = torch.from_numpy(seq.hit)
    return sample


class SyntheticDataset(Dataset):
    """Procedural multi-camera 4-D driving sequences, generated on the fly.

    ``len`` is ``cfg.data.train_sequences`` / ``val_sequences``; item ``i`` of a split is a pure
    function of (``cfg.data.seed``, split, i) (numpy ``SeedSequence`` of the three, so the splits
    are disjoint streams), identical in every process and worker.
    ``depth`` (default: ``data.depth_targets`` "on", or "auto" when ``cfg.reads_depth_targets``) adds
    the ``depth`` targets (T, N, H, W); ``debug=True`` adds ``depth`` and ``hit`` (T, N, H, W).
    ``ground_gso`` (default on, as Cam4DOcc's 3-class mapping counts driveable surface, sidewalk and
    terrain as GSO) labels the ground voxel layer as GSO in the 3-class tasks; off keeps it free.
    """

    def __init__(self, cfg: Config, split: str = "train", *, debug: bool = False,
                 depth: bool | None = None, ground_gso: bool = True, visibility_filter: bool = True,
                 density: float | None = None):
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; allowed: {', '.join(SPLITS)}")
        self.cfg = cfg
        self.split = split
        self.debug = debug
        # "auto": only when training reads it (it is 4 bytes per pixel: 26 MB a sample at paper size)
        wanted = cfg.data.depth_targets == "on" or (
            cfg.data.depth_targets == "auto" and cfg.reads_depth_targets)
        self.depth = wanted if depth is None else bool(depth)
        self.cameras = cfg.model.uses_cameras  # else labels and ego motion only
        self.options = {"ground_gso": ground_gso, "visibility_filter": visibility_filter,
                        "density": cfg.data.synthetic_density if density is None else density}
        self.length = cfg.data.train_sequences if split == "train" else cfg.data.val_sequences
        self._last_tracks: tuple[int, BoxTracks] | None = None  # tracks of the last item made

    def __len__(self) -> int:
        return self.length

    def _check(self, index: int) -> int:
        if index < 0:
            index += self.length
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.split} split of {self.length}")
        return index

    def sequence(self, index: int) -> SyntheticSequence:
        index = self._check(index)
        seq = generate_sequence(self.cfg, self.split, index, **self.options)
        self._last_tracks = (index, seq.tracks)
        return seq

    def tracks(self, index: int) -> BoxTracks:
        """Box tracks (present-frame coordinates) of sequence ``index`` (free right after
        ``self[index]``: the last item's tracks are kept)."""
        index = self._check(index)
        if self._last_tracks is not None and self._last_tracks[0] == index:
            return self._last_tracks[1]
        return self.sequence(index).tracks

    def __getitem__(self, index: int) -> dict:
        return to_sample(self.sequence(index), debug=self.debug, depth=self.depth,
                         cameras=self.cameras)


def bench(cfg: Config, n: int = 20, split: str = "train", start: int = 0) -> dict:
    """Sequences/second of one single-threaded worker making ``n`` samples (tensors included);
    the ``ms_*`` stages are wall time."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        totals = {"scene_s": 0.0, "render_s": 0.0, "labels_s": 0.0, "tensor_s": 0.0}
        ds = SyntheticDataset(cfg, split)
        ds.length = max(ds.length, start + n)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(start, start + n):
            seq = ds.sequence(i)
            t1 = time.perf_counter()
            to_sample(seq, depth=ds.depth)
            totals["tensor_s"] += time.perf_counter() - t1
            for k, v in seq.timings.items():
                totals[k] += v
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        torch.set_num_threads(threads)
    h, w = cfg.cameras.image_size
    return {
        "preset": cfg.preset, "sequences": n, "seconds": wall, "sequences_per_s": n / wall,
        "ms_per_sequence": 1e3 * wall / n,
        # CPU time of this process: the figure to compare on a shared machine, where wall time
        # also counts the waits for a core
        "cpu_ms_per_sequence": 1e3 * cpu / n, "sequences_per_cpu_s": n / cpu,
        **{f"ms_{k[:-2]}": 1e3 * v / n for k, v in totals.items()},
        "image_size": (h, w), "cameras": cfg.cameras.num_cameras,
        "observed_frames": cfg.model.past_frames, "label_shape": tuple(cfg.grid.label_shape),
    }
