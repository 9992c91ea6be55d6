"""Rigid-body geometry shared by the lift and the temporal alignment.

Conventions (see ``data/batch.py``):

- ``ego_motion[:, k]`` is a 4x4 rigid transform taking points in frame k's ego/LiDAR coordinates to
  frame k+1's (the Cam4DOcc convention).
- Voxel tensors are ``(..., C, X, Y, Z)``; voxel ``(i, j, k)`` covers
  ``[lower + i * size, lower + (i + 1) * size)`` per axis, so its centre is ``lower + (i + 0.5) * size``.
- Everything is in metres and radians, and every function uses only static-shape ops so that
  the profiler can run it on the ``meta`` device.
- Exact by construction on every device and under any precision setting: the functions the
  model calls compute in fp32 with autocast off (:func:`fp32_geometry`), multiply the small
  matrices elementwise (:func:`small_matmul`, :func:`transform_points`: never a TF32 or bf16
  matmul kernel) and invert them in closed form (:func:`inverse_3x3`), and nothing in them
  builds a tensor from Python data or reads a value back, so on a GPU they never wait on the
  host.  (A matmul-based frustum under bf16 autocast put points into the wrong feature voxel:
  docs/gpu.md.)
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence

import torch
import torch.nn.functional as F

_HALF = (torch.float16, torch.bfloat16)
#: the device types torch.autocast knows (``meta`` is not one: nothing to turn off there)
_AUTOCAST_DEVICES = ("cpu", "cuda", "xpu", "hpu", "mps")


def autocast_off(like: torch.Tensor):
    """A context with autocast off on ``like``'s device (nothing to turn off on ``meta``)."""
    if like.device.type in _AUTOCAST_DEVICES:
        return torch.autocast(like.device.type, enabled=False)
    return contextlib.nullcontext()


def fp32_geometry(fn):
    """Run ``fn`` with autocast off on the device of its first tensor argument, its fp16 /
    bf16 tensor arguments in fp32 (fp32 and fp64 ones as they are)."""

    @functools.wraps(fn)
    def exact(*args, **kwargs):
        first = next(a for a in args if isinstance(a, torch.Tensor))
        args = [a.float() if isinstance(a, torch.Tensor) and a.dtype in _HALF else a
                for a in args]
        with autocast_off(first):
            return fn(*args, **kwargs)

    return exact


def small_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for small matrices (..., n, k) x (..., k, m) as elementwise products and one
    sum: plain fp32 arithmetic on every device (a matmul kernel may run TF32 or reduced
    precision under the process's settings)."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def transform_points(matrix: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``matrix @ p`` for every point: matrix (..., 3, 3) broadcast against points (..., 3),
    as three multiply-adds (no matmul kernel, no 3x3-per-point intermediate)."""
    return (matrix[..., 0] * points[..., 0:1] + matrix[..., 1] * points[..., 1:2]
            + matrix[..., 2] * points[..., 2:3])


def inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) matrices from the adjugate: exact to fp32 rounding for the
    well-conditioned camera matrices it serves, with no LU and no error check (``linalg.inv``
    reads its error flag back to the host: a GPU sync)."""
    (a, b, c), (d, e, f), (g, h, i) = (m[..., r, :].unbind(-1) for r in range(3))
    cofactors = torch.stack([e * i - f * h, c * h - b * i, b * f - c * e,
                             f * g - d * i, a * i - c * g, c * d - a * f,
                             d * h - e * g, b * g - a * h, a * e - b * d], dim=-1)
    det = a * cofactors[..., 0] + b * cofactors[..., 3] + c * cofactors[..., 6]
    return (cofactors / det[..., None]).unflatten(-1, (3, 3))


def pose_vector(matrix: torch.Tensor) -> torch.Tensor:
    """4x4 rigid transforms (..., 4, 4) -> (tx, ty, tz, rx, ry, rz) (..., 6).

    The Euler-angle read-out follows the official ``mat2pose_vec`` so that the six ego-motion
    channels mean the same thing; unlike the official code (B2) the translation stays in metres.
    """
    rot = matrix[..., :3, :3]
    translation = matrix[..., :3, 3]  # (..., 3)
    rx = torch.atan2(-rot[..., 1, 2], rot[..., 2, 2])
    ry = torch.atan2(rot[..., 0, 2], torch.sqrt(rot[..., 1, 2] ** 2 + rot[..., 2, 2] ** 2))
    rz = torch.atan2(-rot[..., 0, 1], rot[..., 0, 0])
    return torch.cat([translation, torch.stack([rx, ry, rz], dim=-1)], dim=-1)


def pose_channels(ego_motion: torch.Tensor, n_past: int) -> torch.Tensor:
    """Per observed frame, the motion that led into it: (B, S, 4, 4) -> (B, n_past, 6).

    Frame 0 has no predecessor and gets zeros; frame k >= 1 gets ``pose_vector(ego_motion[:, k-1])``.
    """
    motions_into_frames = pose_vector(ego_motion[:, : n_past - 1])  # (B, n_past-1, 6)
    first = motions_into_frames.new_zeros(ego_motion.shape[0], 1, 6)  # (B, 1, 6)
    return torch.cat([first, motions_into_frames], dim=1)  # (B, n_past, 6)


@fp32_geometry
def past_to_present(ego_motion: torch.Tensor, n_past: int) -> torch.Tensor:
    """Chain the frame-to-frame motions: (B, S, 4, 4) -> (B, n_past, 4, 4), frame k -> present.

    The present frame is index ``n_past - 1`` and gets the identity; frame k gets
    ``E[n_past-2] @ ... @ E[k]`` (e.g. frame 0 -> 2 is ``E[1] @ E[0]``).
    """
    identity = torch.eye(4, dtype=ego_motion.dtype, device=ego_motion.device)
    accumulated = identity.expand(ego_motion.shape[0], 4, 4)  # (B, 4, 4)
    to_present = [accumulated]
    for k in range(n_past - 2, -1, -1):
        accumulated = small_matmul(accumulated, ego_motion[:, k])
        to_present.append(accumulated)
    return torch.stack(to_present[::-1], dim=1)  # (B, n_past, 4, 4)


def rigid_inverse(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid 4x4 transforms (..., 4, 4): [R^T | -R^T t] (exact, and meta-friendly)."""
    rot_t = matrix[..., :3, :3].transpose(-1, -2)
    translation = -small_matmul(rot_t, matrix[..., :3, 3:])  # (..., 3, 1)
    bottom = torch.cat([torch.zeros_like(matrix[..., 3:, :3]),
                        torch.ones_like(matrix[..., 3:, 3:])], dim=-1)  # (..., 1, 4)
    return torch.cat([torch.cat([rot_t, translation], dim=-1), bottom], dim=-2)


@fp32_geometry
def frustum_points(
    intrinsics: torch.Tensor,
    cam_to_ego: torch.Tensor,
    img_aug: torch.Tensor,
    image_size: Sequence[int],
    feat_size: Sequence[int],
    depth_values: torch.Tensor,
) -> torch.Tensor:
    """Ego-frame position of every (depth bin, feature pixel) of every camera.

    intrinsics (B, T, N, 3, 3), cam_to_ego (B, T, N, 4, 4), img_aug (B, T, N, 3, 3),
    image_size (H, W) of the network input, feat_size (h, w) of the feature map, depth_values (D,)
    -> (B, T, N, D, h, w, 3) in each frame's own ego/LiDAR coordinates (metres).

    Feature pixel (i, j) sits at augmented-image pixel (u, v) = (linspace(0, W-1, w)[j],
    linspace(0, H-1, h)[i]), as in the official frustum. ``img_aug`` maps original pixels to
    augmented ones and is affine (last row [0, 0, 1]), so ``inv(img_aug)`` brings (u, v, 1) back
    to the original image, where the camera ray is ``inv(K) [u, v, 1]``. The three 3x3 steps are
    folded into one matrix per camera, which keeps the (..., D, h, w, 3) tensor the only big one.
    fp32 under any autocast (:func:`fp32_geometry`).
    """
    height, width = image_size
    feat_h, feat_w = feat_size
    dtype, device = cam_to_ego.dtype, cam_to_ego.device
    u = torch.linspace(0, width - 1, feat_w, dtype=dtype, device=device)
    v = torch.linspace(0, height - 1, feat_h, dtype=dtype, device=device)
    grid_v, grid_u = torch.meshgrid(v, u, indexing="ij")  # (h, w) each
    pixels = torch.stack([grid_u, grid_v, torch.ones_like(grid_u)], dim=-1)  # (h, w, 3)

    rotation, translation = cam_to_ego[..., :3, :3], cam_to_ego[..., :3, 3]
    pixel_to_ray = small_matmul(small_matmul(rotation, inverse_3x3(intrinsics.to(dtype))),
                                inverse_3x3(img_aug.to(dtype)))  # (B, T, N, 3, 3)
    rays = transform_points(pixel_to_ray[:, :, :, None, None], pixels)  # (B, T, N, h, w, 3), ego axes, depth 1
    depths = depth_values.to(dtype).reshape(-1, 1, 1, 1)  # (D, 1, 1, 1)
    points = rays[:, :, :, None] * depths  # (B, T, N, D, h, w, 3)
    return points + translation[:, :, :, None, None, None, :]


def voxel_centres(
    grid_lower: Sequence[float], voxel_size: Sequence[float], grid_shape: Sequence[int],
    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Metric centres of every voxel, (X, Y, Z, 3)."""
    axes = [
        lower + (torch.arange(n, device=device, dtype=dtype) + 0.5) * size
        for lower, size, n in zip(grid_lower, voxel_size, grid_shape)
    ]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


@fp32_geometry
def warp_to_present(
    voxels: torch.Tensor,
    transforms: torch.Tensor,
    grid_lower: Sequence[float],
    voxel_size: Sequence[float],
    mode: str = "bilinear",
) -> torch.Tensor:
    """Resample every frame's voxel features onto the present frame's grid.

    voxels (B, T, C, X, Y, Z) in each frame's own ego grid, transforms (B, T, 4, 4) frame k ->
    present (``past_to_present``) -> (B, T, C, X, Y, Z), all in the present grid.

    This is a backward warp: each present voxel centre p is mapped into frame k with
    ``inv(transforms[k])`` and frame k is sampled there with ``grid_sample`` (``"bilinear"`` is
    trilinear on 5-D input; ``"nearest"`` is exact for voxel-aligned motions); points that fall
    outside frame k's grid read zeros. Every present voxel gets a value, so there are no holes.

    Why not the official method: the released ``warp_features`` forward-splats with a loop over
    ``transformed_grid.shape[1]`` (= 4), so only 4 voxels are ever copied and the past frames
    reach the Observer as zeros (reference B1). It also rotates integer indices instead of
    voxel centres (pivot off by half a voxel); both are fixed here.
    """
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"warp mode must be 'bilinear' or 'nearest', got {mode!r}")
    batch, frames, channels, size_x, size_y, size_z = voxels.shape
    grid_shape = (size_x, size_y, size_z)
    centres = voxel_centres(grid_lower, voxel_size, grid_shape, voxels.device, voxels.dtype)  # (X,Y,Z,3)

    present_to_frame = rigid_inverse(transforms)  # (B, T, 4, 4)
    rot, translation = present_to_frame[..., :3, :3], present_to_frame[..., :3, 3]
    in_frame = transform_points(rot[:, :, None, None, None], centres)
    in_frame = in_frame + translation[:, :, None, None, None, :]  # (B, T, X, Y, Z, 3) metres

    # metres -> grid_sample's [-1, 1] with align_corners=False (voxel edges at -1 and 1), per
    # axis with Python scalars; grid_sample reads the last grid coordinate as the first
    # spatial dim, so the axes go in as (z, y, x)
    sample_grid = torch.stack(
        [2.0 * (in_frame[..., axis] - grid_lower[axis]) / (voxel_size[axis] * grid_shape[axis]) - 1.0
         for axis in (2, 1, 0)], dim=-1).reshape(batch * frames, size_x, size_y, size_z, 3)

    warped = F.grid_sample(
        voxels.reshape(batch * frames, channels, size_x, size_y, size_z),  # (B*T, C, X, Y, Z)
        sample_grid, mode=mode, padding_mode="zeros", align_corners=False,
    )  # (B*T, C, X, Y, Z)
    return warped.reshape(batch, frames, channels, size_x, size_y, size_z)
