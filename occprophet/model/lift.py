"""Lift-splat: per-pixel depth distribution x context, sum-pooled into each frame's voxel grid.

``DepthNet`` is the BEVDepth-style camera-aware depth net of the official code (reference §1.5);
``voxel_pool`` replaces the ``occ_pool`` CUDA kernel with ``index_add_`` on a flat buffer, so
the whole lift runs on CPU, GPU and the ``meta`` device (for FLOP counting).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models.resnet import BasicBlock

from occprophet.config import depth_bin_count
from occprophet.geometry import frustum_points
from occprophet.model.layers import ConvNormAct, DeformableConv2d, recomputed_call, recomputed
from occprophet.model.losses import depth_bin_targets, downsample_min_depth

__all__ = ["CAMERA_PARAM_DIMS", "DepthNet", "LiftSplat", "camera_params", "frustum_points", "voxel_pool"]

CAMERA_PARAM_DIMS = 22


def camera_params(intrinsics: torch.Tensor, img_aug: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
    """The vector that tells the depth net which camera it looks through: (..., 22).

    fx, fy, cx, cy; rows 0 and 1 of the image augmentation (6); the 3x4 [R|t] of cam->ego (12).
    The official 27-d vector also has five constant BDA entries; there is no BDA here.
    """
    focal_and_centre = torch.stack(
        [intrinsics[..., 0, 0], intrinsics[..., 1, 1], intrinsics[..., 0, 2], intrinsics[..., 1, 2]], dim=-1)
    augmentation = img_aug[..., :2, :].flatten(-2)  # (..., 6)
    extrinsics = cam_to_ego[..., :3, :].flatten(-2)  # (..., 12)
    return torch.cat([focal_and_centre, augmentation, extrinsics], dim=-1)


class _CameraMLP(nn.Sequential):
    """camera vector (B', dims) -> (B', channels): Linear -> ReLU -> Linear."""

    def __init__(self, in_dims: int, channels: int) -> None:
        super().__init__(nn.Linear(in_dims, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels))


class _SEGate(nn.Module):
    """Squeeze-excite gate driven by the camera embedding: x * sigmoid(W2 relu(W1 m))."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(channels, channels, kernel_size=1)
        self.expand = nn.Conv2d(channels, channels, kernel_size=1)

    def forward(self, x: torch.Tensor, camera_embedding: torch.Tensor) -> torch.Tensor:
        gate = self.expand(F.relu(self.reduce(camera_embedding[:, :, None, None])))  # (B', C, 1, 1)
        return x * gate.sigmoid()  # (B', C, h, w)


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (DeepLabV3 as in BEVDepth): wide depth context at one scale."""

    def __init__(self, channels: int, mid_channels: int, dilations: Sequence[int] = (1, 6, 12, 18)) -> None:
        super().__init__()
        self.atrous = nn.ModuleList(
            ConvNormAct(channels, mid_channels, kernel_size=1 if d == 1 else 3, dilation=d, dims=2)
            for d in dilations
        )
        self.image_pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), ConvNormAct(channels, mid_channels, 1, dims=2))
        self.fuse = ConvNormAct(mid_channels * (len(dilations) + 1), channels, 1, dims=2)
        self.dropout = nn.Dropout(0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        branches = [branch(x) for branch in self.atrous]  # 4 x (B', mid, h, w)
        pooled = self.image_pool(x)  # (B', mid, 1, 1)
        branches.append(F.interpolate(pooled, size=x.shape[-2:], mode="bilinear", align_corners=True))
        return self.dropout(self.fuse(torch.cat(branches, dim=1)))  # (B', C, h, w)


class DepthNet(nn.Module):
    """Camera-aware depth bins + context features per pixel (BEVDepth DepthNet).

    The camera vector is batch-normalised and drives two SE gates, so one shared network can
    reason about cameras with different intrinsics, extrinsics and image augmentations.
    """

    def __init__(
        self, in_channels: int, mid_channels: int, context_channels: int, depth_bins: int, cam_param_dims: int,
    ) -> None:
        super().__init__()
        self.reduce_conv = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels, kernel_size=3, padding=1),
            nn.BatchNorm2d(mid_channels),
            nn.ReLU(inplace=True),
        )
        self.camera_norm = nn.BatchNorm1d(cam_param_dims)
        self.context_mlp = _CameraMLP(cam_param_dims, mid_channels)
        self.context_gate = _SEGate(mid_channels)
        self.context_conv = nn.Conv2d(mid_channels, context_channels, kernel_size=1)
        self.depth_mlp = _CameraMLP(cam_param_dims, mid_channels)
        self.depth_gate = _SEGate(mid_channels)
        self.depth_conv = nn.Sequential(
            BasicBlock(mid_channels, mid_channels),
            BasicBlock(mid_channels, mid_channels),
            BasicBlock(mid_channels, mid_channels),
            ASPP(mid_channels, mid_channels),
            DeformableConv2d(mid_channels, mid_channels, kernel_size=3, padding=1, groups=4),
            nn.Conv2d(mid_channels, depth_bins, kernel_size=1),
        )

    def forward(self, features: torch.Tensor, camera: torch.Tensor,
                with_depth: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
        """features (B', Cin, h, w), camera (B', dims) -> depth logits (B', D, h, w) (None
        without ``with_depth``), context (B', Cc, h, w)."""
        camera = self.camera_norm(camera)  # (B', dims)
        x = self.reduce_conv(features)  # (B', mid, h, w)
        context = self.context_conv(self.context_gate(x, self.context_mlp(camera)))  # (B', Cc, h, w)
        if not with_depth:
            return None, context
        depth_logits = self.depth_conv(self.depth_gate(x, self.depth_mlp(camera)))  # (B', D, h, w)
        return depth_logits, context

    def depth_branch(self) -> list[nn.Module]:
        """The modules only the depth logits use (frozen when the lift reads target depth)."""
        return [self.depth_mlp, self.depth_gate, self.depth_conv]


def voxel_pool(
    points: torch.Tensor,
    feats: torch.Tensor,
    grid_lower: Sequence[float] | torch.Tensor,
    voxel_size: Sequence[float] | torch.Tensor,
    grid_shape: Sequence[int],
) -> torch.Tensor:
    """Sum point features into voxels: points (M, P, 3), feats (M, P, C) -> (M, C, X, Y, Z).

    Voxel index = floor((p - lower) / voxel_size). The official code truncates with ``.long()``,
    so points up to one voxel *below* the lower bound land in voxel 0 (reference B14); floor
    drops them. Only static-shape ops are used (no boolean indexing, no nonzero), so this runs on
    the ``meta`` device: out-of-grid points are sent to one extra dump row of a flat
    (M*X*Y*Z + 1, C) buffer that is dropped at the end. The int64 index is built one of the M
    grids at a time, so it never exceeds P entries. Gradient: each point gets its voxel's gradient.
    ``grid_lower`` / ``voxel_size`` as tensors on the points' device (a module's buffers) cost
    no host-to-device copy; as Python sequences they are copied on every call.
    """
    num_grids, num_points, channels = feats.shape
    size_x, size_y, size_z = (int(n) for n in grid_shape)
    voxels_per_grid = size_x * size_y * size_z
    dump_row = num_grids * voxels_per_grid
    lower = torch.as_tensor(grid_lower, dtype=points.dtype, device=points.device)
    size = torch.as_tensor(voxel_size, dtype=points.dtype, device=points.device)

    flat = feats.new_zeros(dump_row + 1, channels)  # (M*X*Y*Z + 1, C)
    for grid in range(num_grids):
        index = torch.floor((points[grid] - lower) / size).long()  # (P, 3)
        ix, iy, iz = index.unbind(-1)                               # (P,) each
        inside = ((index >= 0).all(dim=-1) & (ix < size_x) & (iy < size_y) & (iz < size_z))
        flat_index = (ix * (size_y * size_z) + iy * size_z + iz) + grid * voxels_per_grid  # (P,)
        flat_index = torch.where(inside, flat_index, torch.full_like(flat_index, dump_row))
        flat.index_add_(0, flat_index, feats[grid])
    grids = flat[:dump_row].reshape(num_grids, size_x, size_y, size_z, channels)
    return grids.permute(0, 4, 1, 2, 3).contiguous()  # (M, C, X, Y, Z)


class LiftSplat(nn.Module):
    """Image features of every camera -> one voxel volume per frame, in that frame's ego grid."""

    def __init__(
        self,
        in_channels: int,
        mid_channels: int,
        context_channels: int,
        depth_start: float,
        depth_stop: float,
        depth_step: float,
        image_size: Sequence[int],
        out_stride: int,
        grid_lower: Sequence[float],
        voxel_size: Sequence[float],
        grid_shape: Sequence[int],
    ) -> None:
        super().__init__()
        depth_bins = depth_bin_count(depth_start, depth_stop, depth_step)
        if depth_bins < 1:
            raise ValueError(f"no depth bins in [{depth_start}, {depth_stop}) with step {depth_step}")
        self.register_buffer(
            "depth_values", depth_start + depth_step * torch.arange(depth_bins, dtype=torch.float32),
            persistent=False)
        self.depth_start, self.depth_step = float(depth_start), float(depth_step)
        self.depth_net = DepthNet(in_channels, mid_channels, context_channels, depth_bins, CAMERA_PARAM_DIMS)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.feat_size = tuple(-(-n // out_stride) for n in self.image_size)  # ceil, as the encoder
        self.grid_lower = tuple(float(v) for v in grid_lower)
        self.voxel_size = tuple(float(v) for v in voxel_size)
        # the pooling's constants on the model's device (no host copy per forward)
        self.register_buffer("grid_lower_m", torch.tensor(self.grid_lower), persistent=False)
        self.register_buffer("voxel_size_m", torch.tensor(self.voxel_size), persistent=False)
        self.grid_shape = tuple(int(n) for n in grid_shape)
        self.out_stride = out_stride
        self.out_channels = context_channels
        #: recompute the depth net and each frame's splat in the backward pass
        self.recompute = False
        #: place the context at the target depth (``model.lift_depth: target``) instead of the
        #: predicted distribution; the depth branch then gets no gradient, so it is frozen
        #: (DDP runs with find_unused_parameters=False)
        self.depth_from_target = False

    def use_target_depth(self) -> None:
        """Lift at the batch's depth from now on (``model.lift_depth: target``)."""
        self.depth_from_target = True
        for module in self.depth_net.depth_branch():
            module.requires_grad_(False)

    def target_distribution(self, target: torch.Tensor) -> torch.Tensor:
        """Depth (B', H, W) metres, 0 = none -> one-hot over the bins (B', D, h, w): per feature
        pixel the nearest depth of its patch (as the depth loss bins it); no depth, all zero."""
        bins = self.depth_values.numel()
        nearest = downsample_min_depth(target, self.out_stride, self.feat_size)    # (B', h, w)
        index, valid = depth_bin_targets(nearest, self.depth_start, self.depth_step, bins)
        bin_ids = torch.arange(bins, device=target.device)[:, None, None]         # (D, 1, 1)
        return ((index[:, None] == bin_ids) & valid[:, None]).to(target.dtype)    # (B', D, h, w)

    def _splat(self, depth: torch.Tensor, context: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """One frame: depth (N, D, h, w) x context (N, h, w, Cc) summed into (1, Cc, X, Y, Z).

        The (N, D, h, w, Cc) outer product is the largest tensor of the lift; it is built one
        frame at a time and, with checkpointing, not kept for the backward pass
        (``index_add_``'s backward would keep it).  In fp32 under any autocast, as CUDA's
        autocast makes it anyway (its softmax is fp32): the sum pools thousands of points into
        one voxel, which bf16 sums would round."""
        frustum_feats = depth.float()[..., None] * context.float()[:, None]  # (N, D, h, w, Cc)
        return voxel_pool(points, frustum_feats.reshape(1, -1, self.out_channels),
                          self.grid_lower_m, self.voxel_size_m, self.grid_shape)

    def forward(
        self, feats: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, img_aug: torch.Tensor,
        return_depth: bool = False, depth_target: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """feats (B, T, N, Cin, h, w) + camera geometry (B, T, N, ...) -> (B, T, Cc, X, Y, Z).

        ``return_depth``: also return the depth distribution (B, T, N, D, h, w), softmax
        probabilities over the bins ``depth_values`` (a view of what is lifted; for depth
        supervision).  ``depth_target`` (B, T, N, H, W) metres: what :attr:`depth_from_target`
        lifts at.  Nothing is kept on the module.
        """
        batch, frames, cams, _, feat_h, feat_w = feats.shape
        if (feat_h, feat_w) != self.feat_size:
            raise ValueError(f"feature map {feat_h}x{feat_w} does not match image {self.image_size} "
                             f"at stride {self.image_size[0] // self.feat_size[0]} (expected {self.feat_size})")
        camera = camera_params(intrinsics, img_aug, cam_to_ego).reshape(batch * frames * cams, -1)
        depth_logits, context = recomputed(self.depth_net, feats.flatten(0, 2),
                                                 camera.to(feats.dtype), not self.depth_from_target,
                                                 enabled=self.recompute)
        if self.depth_from_target:
            if depth_target is None:
                raise ValueError("model.lift_depth='target' needs the batch's 'depth' targets "
                                 "(the synthetic world renders them; real data: data.depth_targets)")
            depth = self.target_distribution(depth_target.flatten(0, 2).to(context.dtype))
        else:
            depth = depth_logits.softmax(dim=1)  # (B*T*N, D, h, w)
        bins = depth.shape[1]
        depth = depth.reshape(batch * frames, cams, bins, feat_h, feat_w)
        context = context.reshape(batch * frames, cams, -1, feat_h, feat_w).permute(0, 1, 3, 4, 2)  # (BT,N,h,w,Cc)

        points = frustum_points(
            intrinsics, cam_to_ego, img_aug, self.image_size, (feat_h, feat_w), self.depth_values,
        ).reshape(batch * frames, 1, cams * bins * feat_h * feat_w, 3)  # (B*T, 1, N*D*h*w, 3)

        # one frame at a time, so only one frame's outer product is alive at once (``_splat``)
        volumes = [recomputed_call(self._splat, depth[frame], context[frame], points[frame],
                                   enabled=self.recompute)
                   for frame in range(batch * frames)]  # B*T x (1, Cc, X, Y, Z)
        voxels = torch.cat(volumes, dim=0)  # (B*T, Cc, X, Y, Z)
        voxels = voxels.reshape(batch, frames, self.out_channels, *self.grid_shape)
        if return_depth:
            return voxels, depth.reshape(batch, frames, cams, bins, feat_h, feat_w)
        return voxels
