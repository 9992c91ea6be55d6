"""Tripling-Attention Fusion (paper Sec. 3.2.2, Eq. 1-4).

A 4-D feature is squeezed into three cheap views -- one scene vector, a BEV map and a height
profile per frame -- each view is mixed over time by its own causal temporal attention, and the
three are broadcast-summed back to a full (X, Y, Z) volume.  The output is therefore
rank-structured (BEV[x, y] + height[z] + scene); with ``residual=False`` (all official configs)
it *replaces* the input at that decoder level.  (The fast path, :mod:`.fast.e4a`, never builds
that volume: the E4A decoder after it works on its plane and line factors.)
"""

from __future__ import annotations

import torch
from torch import nn

from .attention import SwinBlock, TemporalAttention
from .layers import ConvNormAct


def mean_views(frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, E, X, Y, Z) -> its means over X, Y, Z (N, E), over Z (N, E, X, Y), over X, Y (N, E, Z)."""
    return frames.mean(dim=(2, 3, 4)), frames.mean(dim=4), frames.mean(dim=(2, 3))


class TriplingAttentionFusion(nn.Module):
    """TAF on U (B, T, E, X, Y, Z) -> (B, T, E, X, Y, Z):
    ``out[b, t, :, x, y, z] = BEV[x, y] + scene + height[z]`` (+ U with ``residual``).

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

    def views(self, u: torch.Tensor, means=mean_views,
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The three views of U, each mixed over time by its own causal temporal attention:
        scene (B, T, E), BEV (B, T, X, Y, E), height (B, T, Z, E).  ``means`` squeezes the
        volume (:func:`mean_views`; the fast path passes one with a cheaper backward)."""
        b, t, e, x, y, z = u.shape
        frames = u.reshape(b * t, e, x, y, z)                                # (BT, E, X, Y, Z)
        scene, bev, height = means(frames)    # (BT, E), (BT, E, X, Y), (BT, E, Z)

        # scene: GAP3D -> 1x1x1 conv+BN+ReLU -> TA over T
        scene = self.scene_proj(scene[..., None, None, None])                # (BT, E, 1, 1, 1)
        scene = self.ta_scene(scene.view(b, t, e))                           # (B, T, E)

        # BEV: mean over Z -> Swin block on (X, Y) tokens -> TA per BEV cell over T
        bev = self.bev_block(bev.permute(0, 2, 3, 1))                        # (BT, X, Y, E)
        bev = self.ta_bev(bev.view(b, t, x, y, e).permute(0, 2, 3, 1, 4))    # (B, X, Y, T, E)

        # height: mean over X, Y -> Conv1d over Z -> TA per z over T
        height = self.height_proj(height).view(b, t, e, z)                   # (B, T, E, Z)
        height = self.ta_height(height.permute(0, 3, 1, 2))                  # (B, Z, T, E)
        return scene, bev.permute(0, 3, 1, 2, 4), height.permute(0, 2, 1, 3)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        scene, bev, height = self.views(u)     # (B, T, E), (B, T, X, Y, E), (B, T, Z, E)
        out = (bev.permute(0, 1, 4, 2, 3)[..., None]                        # (B, T, E, X, Y, 1)
               + scene[:, :, :, None, None, None]                           # (B, T, E, 1, 1, 1)
               + height.permute(0, 1, 3, 2)[:, :, :, None, None, :])        # (B, T, E, 1, 1, Z)
        return out + u if self.residual else out                            # (B, T, E, X, Y, Z)
