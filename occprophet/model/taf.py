"""Tripling-Attention Fusion (paper Sec. 3.2.2, Eq. 1-4).

A 4-D feature is squeezed into three cheap views -- one scene vector, a BEV map and a height
profile per frame -- each view is mixed over time by its own causal temporal attention, and the
three are broadcast-summed back to a full (X, Y, Z) volume.  The output is therefore
rank-structured (BEV[x, y] + height[z] + scene); with ``residual=False`` (all official configs)
it *replaces* the input at that decoder level.
"""

from __future__ import annotations

import torch
from torch import nn

from .attention import SwinBlock, TemporalAttention
from .layers import ConvNormAct


def view_means(frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, E, X, Y, Z) -> its means over X, Y, Z (N, E), over Z (N, E, X, Y), over X, Y (N, E, Z).

    Why not three ``mean`` calls: autograd would write one full-volume gradient per mean and
    then add them up; here the backward writes the volume once (one broadcast sum).
    """
    return _ViewMeans.apply(frames)


class _ViewMeans(torch.autograd.Function):
    @staticmethod
    def forward(ctx, frames):
        ctx.shape = frames.shape
        return frames.mean(dim=(2, 3, 4)), frames.mean(dim=4), frames.mean(dim=(2, 3))

    @staticmethod
    def backward(ctx, grad_scene, grad_plane, grad_line):
        n, e, x, y, z = ctx.shape      # unused outputs' gradients arrive as zeros (materialized)
        plane = grad_plane / z + (grad_scene / (x * y * z))[:, :, None, None]   # (N, E, X, Y)
        line = grad_line / (x * y)                                               # (N, E, Z)
        # written NCDHW-contiguous: the broadcast sum alone would take its strides from the
        # incoming BEV gradient (channels-last after the Swin block's permute)
        out = plane.new_empty(n, e, x, y, z)
        return torch.add(plane[..., None], line[:, :, None, None, :], out=out)  # (N, E, X, Y, Z)


class TriplingAttentionFusion(nn.Module):
    """TAF on U (B, T, E, X, Y, Z) -> (B, T, E, X, Y, Z).

    Memory-format contract: the output is laid out (B, T, X, Y, Z, E), i.e. ``out.flatten(0, 1)``
    is a ``channels_last_3d`` (B*T, E, X, Y, Z) tensor (and a view).  Use ``reshape``, not
    ``view``, to merge E with a spatial axis.

    Scene and height branches use BatchNorm on per-frame vectors, so training needs B*T >= 2.
    """

    def __init__(self, embed_dims: int, num_heads: int, timesteps: int, window_size: int = 7,
                 height_kernel_size: int = 3, residual: bool = False) -> None:
        super().__init__()
        self.residual = residual
        self.scene_proj = ConvNormAct(embed_dims, embed_dims, kernel_size=1, dims=3)
        self.bev_block = SwinBlock(embed_dims, num_heads, window_size)
        self.height_proj = ConvNormAct(embed_dims, embed_dims, kernel_size=height_kernel_size,
                                       dims=1)
        self.ta_scene = TemporalAttention(embed_dims, num_heads, timesteps)
        self.ta_bev = TemporalAttention(embed_dims, num_heads, timesteps)
        self.ta_height = TemporalAttention(embed_dims, num_heads, timesteps)

    def views(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two factors of the (residual-free) output: ``out = plane[x, y] + line[z]``.

        Returns ``plane`` = BEV + scene (B, T, X, Y, E) and ``line`` = height (B, T, Z, E), both
        contiguous.  The E4A decoder consumes these instead of the broadcast volume: upsampling
        and the 3x3x3 conv of a sum of a plane and a line factor into 2-D and 1-D ops
        (``factored.upsample_conv_factored``), which is where most of the branch's time went.
        """
        b, t, e, x, y, z = u.shape
        frames = u.reshape(b * t, e, x, y, z)                                # (BT, E, X, Y, Z)

        scene, bev_mean, height_mean = view_means(frames)     # (BT, E), (BT, E, X, Y), (BT, E, Z)

        # scene: GAP3D -> 1x1x1 conv+BN+ReLU -> TA over T
        scene = self.scene_proj(scene[..., None, None, None])                # (BT, E, 1, 1, 1)
        scene = self.ta_scene(scene.view(b, t, e))                           # (B, T, E)

        # BEV: mean over Z -> Swin block on (X, Y) tokens -> TA per BEV cell over T
        bev = self.bev_block(bev_mean.permute(0, 2, 3, 1))                   # (BT, X, Y, E)
        bev = bev.view(b, t, x, y, e).permute(0, 2, 3, 1, 4)                 # (B, X, Y, T, E)
        bev = self.ta_bev(bev)                                               # (B, X, Y, T, E)

        # height: mean over X, Y -> Conv1d over Z -> TA per z over T
        height = self.height_proj(height_mean)                               # (BT, E, Z)
        height = height.view(b, t, e, z).permute(0, 3, 1, 2)                 # (B, Z, T, E)
        height = self.ta_height(height)                                      # (B, Z, T, E)

        plane = bev.permute(0, 3, 1, 2, 4).contiguous() + scene[:, :, None, None, :]
        return plane, height.permute(0, 2, 1, 3).contiguous()   # (B, T, X, Y, E), (B, T, Z, E)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        plane, line = self.views(u)                              # (B, T, X, Y, E), (B, T, Z, E)
        # broadcast sum (BEV[x, y] + scene) + height[z], written straight into (B, T, X, Y, Z, E)
        # memory order, so each frame of the result is a channels_last_3d (E, X, Y, Z) volume and
        # folding T into the batch stays a view.  Same two additions in the same order as the
        # plain broadcast.
        out = plane[:, :, :, :, None, :] + line[:, :, None, None, :, :]     # (B, T, X, Y, Z, E)
        out = out.permute(0, 1, 5, 2, 3, 4)              # no copy          # (B, T, E, X, Y, Z)
        if self.residual:
            out = out + u
        return out                                                           # (B, T, E, X, Y, Z)
