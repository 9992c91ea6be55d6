"""The batch contract: the one interface between ``data/`` and ``model/``.

A batch is a ``dict[str, Tensor]`` (plus a little metadata).  B = batch, S = 7 sequence frames
(3 observed + 4 future at the dataset's key-frame rate), T = observed frames the network
reads (the first T of S), N = cameras, (H, W) = network image size, (X, Y, Z) = label grid,
(X', Y', Z') = feature grid (label grid / ``grid.feature_stride``).  Frame index T-1 is the
present; every label and flow is expressed in the present frame's ego coordinates.

==============  ==========================  =======  =============================================
key             shape                       dtype    meaning
==============  ==========================  =======  =============================================
images          (B, T, N, 3, H, W)          float32  RGB, ImageNet mean/std normalised
intrinsics      (B, T, N, 3, 3)             float32  pinhole K of the *original* image
cam_to_ego      (B, T, N, 4, 4)             float32  camera -> ego frame of the same timestamp
img_aug         (B, T, N, 3, 3)             float32  original pixel -> network pixel (resize/crop)
ego_motion      (B, S, 4, 4)                float32  ego frame k -> frame k+1 (identity past the end)
occupancy       (B, S, X, Y, Z)             uint8    0 free, 1 GMO, 2 GSO, 255 ignore
flow            (B, S, 3, X', Y', Z')       float32  backward-centripetal flow, feature voxels
flow_valid      (B, S, X', Y', Z')          bool     where ``flow`` is defined (GMO voxels)
depth           (B, T, N, H, W)             float32  *optional*: camera-z metres of the nearest LiDAR
                                                     point (synthetic: rendered depth) at each
                                                     network pixel (after ``img_aug``), 0 = none
observed_occupancy (B, T, X, Y, Z)          uint8    *optional*: what a ``model.input: occupancy``
                                                     model reads (default: the first T frames of
                                                     ``occupancy``; ``evaluate --frozen-past`` sets it)
==============  ==========================  =======  =============================================

A batch for ``model.input: occupancy`` may lack the camera keys (``CAMERA_KEYS``): the Cam4DOcc
readers then read no image.

Optional keys (``depth``, ``observed_occupancy``) are not in ``TENSOR_KEYS``: a consumer checks
``"depth" in batch``.
The Cam4DOcc reader takes ``depth`` from the ``data prepare --depth`` files when a key frame has
one (original-pixel rows mapped through ``img_aug``: equal to projecting the sweep while each
original pixel maps into one network pixel, else different at some pixels), else projects the
LiDAR sweep itself.

Metadata (lists of length B): ``sequence_id`` (str), ``present_token`` (str), ``dataset`` (str).
"""

from __future__ import annotations

import torch

from ..config import Config
from .rig import surround_rig

SEQUENCE_FRAMES = 7
#: the occupancy label of voxels that are scored and supervised by no one (also flow's fill)
IGNORE_LABEL = 255
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
CAMERA_KEYS = ("images", "intrinsics", "cam_to_ego", "img_aug")
LABEL_KEYS = ("ego_motion", "occupancy", "flow", "flow_valid")
TENSOR_KEYS = CAMERA_KEYS + LABEL_KEYS
METADATA_KEYS = ("sequence_id", "present_token", "dataset")
#: the keys with one entry per observed frame, (B, T, ...) (``depth``, ``observed_occupancy``
#: optional)
OBSERVED_FRAME_KEYS = ("images", "intrinsics", "cam_to_ego", "img_aug", "depth", "observed_occupancy")


def sequence_frames(cfg: Config) -> int:
    return cfg.model.past_frames + cfg.model.future_frames


def random_batch(cfg: Config, batch_size: int = 1, device: str | torch.device = "cpu",
                 seed: int = 0, depth: bool | None = None) -> dict:
    """A contract-shaped batch with a real rig geometry and random content.

    For profiling, latency measurement and unit tests: the geometry is the nuScenes-like rig
    (so lifted points land in the grid), the ego drives forward at ~5 m/s, images and labels
    are noise.  Works on the ``meta`` device (values are then undefined, shapes exact).
    ``depth`` (default: when ``cfg.reads_depth_targets``) adds the optional ``depth`` key:
    30 % of the pixels hold a uniform depth in [0, depth_stop + depth_start) m, the rest 0.
    """
    m, g = cfg.model, cfg.grid
    b, t, s, n = batch_size, m.past_frames, sequence_frames(cfg), cfg.cameras.num_cameras
    h, w = cfg.cameras.image_size
    x, y, z = g.label_shape
    fx, fy, fz = g.feature_shape
    shapes = {
        "images": ((b, t, n, 3, h, w), torch.float32),
        "intrinsics": ((b, t, n, 3, 3), torch.float32),
        "cam_to_ego": ((b, t, n, 4, 4), torch.float32),
        "img_aug": ((b, t, n, 3, 3), torch.float32),
        "ego_motion": ((b, s, 4, 4), torch.float32),
        "occupancy": ((b, s, x, y, z), torch.uint8),
        "flow": ((b, s, 3, fx, fy, fz), torch.float32),
        "flow_valid": ((b, s, fx, fy, fz), torch.bool),
    }
    if depth is None:
        depth = cfg.reads_depth_targets
    if depth:
        shapes["depth"] = ((b, t, n, h, w), torch.float32)
    if torch.device(device).type == "meta":
        batch = {key: torch.empty(shape, dtype=dt, device="meta") for key, (shape, dt) in shapes.items()}
    else:
        gen = torch.Generator().manual_seed(seed)
        k, ext = surround_rig(cfg.cameras.names, (h, w))
        step = torch.eye(4)
        step[0, 3] = -5.0 / cfg.data.frame_rate_hz  # the world moves backwards as the ego drives on
        cpu = {
            "images": torch.randn(shapes["images"][0], generator=gen),
            "intrinsics": torch.as_tensor(k, dtype=torch.float32).expand(b, t, n, 3, 3).clone(),
            "cam_to_ego": torch.as_tensor(ext, dtype=torch.float32).expand(b, t, n, 4, 4).clone(),
            "img_aug": torch.eye(3).expand(b, t, n, 3, 3).clone(),
            "ego_motion": step.expand(b, s, 4, 4).clone(),
            "occupancy": torch.randint(0, m.num_classes, shapes["occupancy"][0], generator=gen,
                                       dtype=torch.uint8),
            "flow": torch.randn(shapes["flow"][0], generator=gen),
            "flow_valid": torch.rand(shapes["flow_valid"][0], generator=gen) < 0.1,
        }
        if depth:
            measured = torch.rand(shapes["depth"][0], generator=gen) < 0.3
            metres = torch.rand(shapes["depth"][0], generator=gen) * (m.depth_stop + m.depth_start)
            cpu["depth"] = torch.where(measured, metres, torch.zeros(()))
        batch = {key: v.to(device) for key, v in cpu.items()}
    batch.update(sequence_id=[f"random-{seed}-{i}" for i in range(b)],
                 present_token=[f"random-{seed}-{i}-t" for i in range(b)],
                 dataset=["random"] * b)
    return batch


def observed_occupancy(batch: dict, past_frames: int) -> torch.Tensor:
    """The labels a ``model.input: occupancy`` model sees: (B, T, X, Y, Z) uint8."""
    if "observed_occupancy" in batch:
        return batch["observed_occupancy"]
    return batch["occupancy"][:, :past_frames]


def collate(samples: list[dict]) -> dict:
    """Stack contract samples into a batch; metadata (and any non-tensor) become lists of length B."""
    batch: dict = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        batch[key] = torch.stack(values) if torch.is_tensor(values[0]) else list(values)
    cameras = CAMERA_KEYS if any(k in batch for k in CAMERA_KEYS) else ()  # all or none
    missing = [k for k in cameras + LABEL_KEYS + METADATA_KEYS if k not in batch]
    if missing:
        raise KeyError(f"collate: samples lack {missing}")
    return batch


def to_device(batch: dict, device: str | torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v)
            for k, v in batch.items()}
