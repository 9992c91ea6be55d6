"""BEV and TPV representation styles: drop-in alternatives to E4A (paper table "representation
styles"; Observer and Refiner of both branches).

Both map (B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z) like E4A, start with E4A's input projection
(3-D conv+BN+ReLU Cin -> C, identity when Cin == C), so they stay residual, ``out = Q + F(Q)``,
and do all temporal mixing with causal ``TemporalAttention`` (frames are folded into the batch
for every conv; no temporal conv), so output slot t never depends on input slots > t.  The
paper only reports their cost, so the widths below are our choice, made to land on that cost.

Shared block -- :class:`PlaneUNet`, a 2-D U-Net over frames: stem 3x3 (Cin -> w0), L stride-2
3x3 levels, decoder with :class:`PlaneTemporalFusion` (the 2-D analogue of TAF: scene vector
GAP -> 1x1 conv -> TA, plus Swin window block on the map -> TA per cell, broadcast-summed) at
levels L..1 (and at full resolution when ``fuse_top``), bilinear x2 -> 3x3 conv, skip add; head
1x1 conv (w0 -> Cout).  Widths ``w_i = base * growth[i]`` rounded up to whole heads.

* **BEV** (:class:`BEVStyle`): the height axis is folded into channels, (C, Z) -> C*Z, and one
  PlaneUNet (C*Z -> C*Z) runs on the (X, Y) map, widths 2C*(1, 2, 4, 8) = 64/128/256/512 at
  C=32, with a fusion at every decoder level including full resolution; the head's C*Z channels
  are unfolded back to (C, Z).  There is no explicit height axis anywhere inside (no 3-D conv,
  no height view), which is the point of the comparison.  It is *cheaper than E4A in MACs*
  because every conv runs on X*Y positions instead of X*Y*Z (10x fewer at 128x128x10), and
  *more expensive in parameters* because its layers are 2x wider than E4A's (32..256): the
  map has to carry the folded height, and parameters grow with width^2 (4x) while a 3x3 2-D
  kernel has only 1/3 of a 3x3x3 kernel's taps, net ~1.3x per layer, plus the extra
  full-resolution fusion and the C*Z-wide stem/head.
* **TPV** (:class:`TPVStyle`, TPVFormer-style tri-perspective view): three planes XY, XZ, YZ,
  each the mean of Q over the missing axis (C channels), each through its *own* PlaneUNet
  (C -> C, widths 4C*(1, 2, 2, 2.5) = 128/256/256/320 at C=32, no full-resolution fusion), and
  broadcast-summed back, ``out = Q + XY[x, y] + XZ[x, z] + YZ[y, z]``.  Three full U-Nets make
  it the *most parameter-heavy* style; the XY plane alone costs about as much as a BEV map and
  the two side planes (128 x 10, padded to 128 x 16) add 2 x 1/8 of that, so its MACs sit
  between BEV and E4A.  It has a (rank-structured) height axis again, unlike BEV.

``height_kernel_size`` is accepted for a uniform factory signature and unused (no 1-D height
conv in either style).  ``feature_shape`` (X, Y, Z) matters only to BEV (its fold width C*Z);
``None`` means the nuScenes paper grid (128, 128, 10), and BEV raises on a different Z.

Measured costs at paper size (C=32, channels_per_head 32, window 7, grid 128x128x10; meta
device, FlopCounterMode with MATH SDPA, MACs = FLOPs/2, attention counted), voxel part =
2 branches x (Observer(70 -> 32, T=3) + Refiner(32, T=9)), against the paper's table minus the
shared ResNet18 + FPN + DepthNet image side (~39.6 M / 922 G):

=========  ===========================  =================  ===============================
style      per module params (obs/ref)  voxel part (ours)  paper-derived envelope
=========  ===========================  =================  ===============================
E4A (L=3)  6.89 M / 6.84 M              27.5 M / 812 G     ~27 M / ~815 G
BEV (L=3)  16.30 M / 16.25 M            65.1 M / 417 G     ~62 M / ~450 G  (+5 % / -7 %)
TPV (L=3)  35.99 M / 35.96 M            143.9 M / 665 G    ~141 M / ~650 G (+2 % / +2 %)
=========  ===========================  =================  ===============================

Per module MACs (obs T=3 / ref T=9): E4A 137 / 269 G, BEV 74 / 134 G, TPV 105 / 227 G.
Other depths (voxel part, params / MACs): L=1  E4A 1.4 M/315 G, BEV 4.6 M/260 G,
TPV 37.0 M/436 G; L=2  6.7 M/533 G, 16.7 M/337 G, 80.5 M/581 G; L=4  110.5 M/875 G,
122.9 M/449 G, 211.7 M/682 G (the last growth factor repeats beyond L=3).
Small configs shrink with C (all widths are multiples of C, rounded up to whole heads).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .attention import SwinBlock, TemporalAttention
from .layers import ConvNormAct, fold_time

#: the nuScenes paper feature grid, used when a factory is built without ``feature_shape``
PAPER_FEATURE_SHAPE: tuple[int, int, int] = (128, 128, 10)


def level_widths(base: float, downsample_layers: int, growth: Sequence[float],
                 channels_per_head: int) -> list[int]:
    """Widths of levels 0..L: ``base * growth[i]`` (last factor repeated), rounded up to a
    multiple of ``channels_per_head`` so every attention level splits into whole heads."""
    widths = []
    for i in range(downsample_layers + 1):
        w = int(round(base * growth[min(i, len(growth) - 1)]))
        widths.append(max(channels_per_head, -(-w // channels_per_head) * channels_per_head))
    return widths


class PlaneTemporalFusion(nn.Module):
    """2-D analogue of TAF on (B, T, E, H, W) -> (B, T, E, H, W).

    Two views instead of three (a plane has no height axis to squeeze out): the scene vector
    (GAP -> 1x1 conv+BN+ReLU -> causal TA over T) and the full map (Swin window block on the
    (H, W) tokens -> causal TA per cell over T), broadcast-summed.  Like TAF with
    ``residual=False`` it replaces its input.
    """

    def __init__(self, embed_dims: int, num_heads: int, timesteps: int,
                 window_size: int = 7) -> None:
        super().__init__()
        self.scene_proj = ConvNormAct(embed_dims, embed_dims, kernel_size=1, dims=2)
        self.map_block = SwinBlock(embed_dims, num_heads, window_size)
        self.ta_scene = TemporalAttention(embed_dims, num_heads, timesteps)
        self.ta_map = TemporalAttention(embed_dims, num_heads, timesteps)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        b, t, e, h, w = u.shape
        frames = u.reshape(b * t, e, h, w)                                   # (BT, E, H, W)
        scene = self.scene_proj(frames.mean(dim=(2, 3), keepdim=True))      # (BT, E, 1, 1)
        scene = self.ta_scene(scene.view(b, t, e))                           # (B, T, E)
        plane = self.map_block(frames.permute(0, 2, 3, 1))                   # (BT, H, W, E)
        plane = plane.view(b, t, h, w, e).permute(0, 2, 3, 1, 4)             # (B, H, W, T, E)
        plane = self.ta_map(plane)                                           # (B, H, W, T, E)
        return plane.permute(0, 3, 4, 1, 2) + scene[:, :, :, None, None]     # (B, T, E, H, W)


class PlaneUNet(nn.Module):
    """2-D U-Net over frames: (B, T, Cin, H, W) -> (B, T, Cout, H, W).

    Stem 3x3 conv (Cin -> w_0); encoder L stride-2 3x3 convs (w_i -> w_{i+1}); decoder from the
    bottom: ``x = PlaneTemporalFusion(x)`` at levels L..1 (and at level 0 if ``fuse_top``),
    bilinear x2 -> 3x3 conv (w_i -> w_{i-1}), ``x = x + skip``; head 1x1 conv (w_0 -> Cout).
    Frames are folded into the batch for every conv, so all temporal mixing is the causal TA
    inside the fusions.  H, W are zero-padded at the high end to multiples of 2^L and cropped
    back (padding not masked in convs/means, as in E4A).
    """

    def __init__(self, in_channels: int, out_channels: int, widths: Sequence[int],
                 timesteps: int, window_size: int = 7, channels_per_head: int = 32,
                 fuse_top: bool = False) -> None:
        super().__init__()
        self.divisor = 2 ** (len(widths) - 1)
        self.stem = ConvNormAct(in_channels, widths[0], kernel_size=3, dims=2)
        self.encoder = nn.ModuleList(
            ConvNormAct(widths[i], widths[i + 1], kernel_size=3, stride=2, dims=2)
            for i in range(len(widths) - 1))
        levels = range(len(widths) - 1, -1 if fuse_top else 0, -1)           # L..1 (..0)
        for i in levels:
            if widths[i] % channels_per_head:
                raise ValueError(f"plane width {widths[i]} not divisible by channels_per_head "
                                 f"{channels_per_head}")
        self.fusions = nn.ModuleDict({
            str(i): PlaneTemporalFusion(widths[i], widths[i] // channels_per_head, timesteps,
                                        window_size) for i in levels})
        self.decoder = nn.ModuleList(
            nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                          ConvNormAct(widths[i], widths[i - 1], kernel_size=3, dims=2))
            for i in range(len(widths) - 1, 0, -1))
        self.head = ConvNormAct(widths[0], out_channels, kernel_size=1, dims=2)

    def _fuse(self, x: torch.Tensor, level: int, b: int, t: int) -> torch.Tensor:
        if str(level) not in self.fusions:
            return x
        return self.fusions[str(level)](x.view(b, t, *x.shape[1:])).flatten(0, 1)

    def forward(self, planes: torch.Tensor) -> torch.Tensor:
        x, b, t = fold_time(planes)                                          # (BT, Cin, H, W)
        h, w = x.shape[-2:]
        d = self.divisor
        x = F.pad(x, (0, -(-w // d) * d - w, 0, -(-h // d) * d - h))
        x = self.stem(x)                                                     # (BT, w0, Hp, Wp)
        skips = []
        for down in self.encoder:
            skips.append(x)
            x = down(x)
        level = len(self.encoder)
        for up, skip in zip(self.decoder, reversed(skips)):
            x = up(self._fuse(x, level, b, t)) + skip
            level -= 1
        x = self.head(self._fuse(x, 0, b, t))[..., :h, :w]                  # (BT, Cout, H, W)
        return x.reshape(b, t, *x.shape[1:])


def _in_proj(in_channels: int, embed_dims: int, kernel_size: int) -> nn.Module:
    """E4A's input projection (3-D conv+BN+ReLU), identity when the widths already agree."""
    if in_channels == embed_dims:
        return nn.Identity()
    return ConvNormAct(in_channels, embed_dims, kernel_size=kernel_size)


class BEVStyle(nn.Module):
    """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z) through a bird's-eye-view plane."""

    def __init__(self, in_channels: int, embed_dims: int = 32, timesteps: int = 3,
                 downsample_layers: int = 3, in_proj_kernel_size: int = 3, window_size: int = 7,
                 channels_per_head: int = 32, height_kernel_size: int = 3,
                 feature_shape: Sequence[int] = PAPER_FEATURE_SHAPE,
                 base_mult: float = 2, growth: Sequence[float] = (1, 2, 4, 8),
                 fuse_top: bool = True) -> None:
        super().__init__()
        del height_kernel_size                         # no height axis survives in a BEV plane
        if downsample_layers < 1:
            raise ValueError(f"downsample_layers must be >= 1, got {downsample_layers}")
        self.feature_shape = tuple(feature_shape)
        self.embed_dims = embed_dims
        z = self.feature_shape[2]
        self.in_proj = _in_proj(in_channels, embed_dims, in_proj_kernel_size)
        self.widths = level_widths(base_mult * embed_dims, downsample_layers, growth,
                                   channels_per_head)
        self.unet = PlaneUNet(embed_dims * z, embed_dims * z, self.widths, timesteps,
                              window_size, channels_per_head, fuse_top)

    def forward(self, feats: torch.Tensor, last: int | None = None) -> torch.Tensor:
        """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z); with ``last``, its last ``last`` frames."""
        if feats.shape[-1] != self.feature_shape[2]:
            raise ValueError(f"BEVStyle folds Z={self.feature_shape[2]} height bins into "
                             f"channels (feature_shape {self.feature_shape}), got grid "
                             f"{tuple(feats.shape[-3:])}; pass the grid's feature_shape")
        x, b, t = fold_time(feats)                                           # (BT, Cin, X, Y, Z)
        q = self.in_proj(x)                                                  # (BT, C, X, Y, Z)
        bt, c, nx, ny, nz = q.shape
        bev = q.permute(0, 1, 4, 2, 3).reshape(b, t, c * nz, nx, ny)         # (B, T, C*Z, X, Y)
        bev = self.unet(bev)                                                 # (B, T, C*Z, X, Y)
        out = bev.reshape(bt, c, nz, nx, ny).permute(0, 1, 3, 4, 2) + q      # (BT, C, X, Y, Z)
        out = out.reshape(b, t, c, nx, ny, nz)
        return out if last is None else out[:, t - last:]


class TPVStyle(nn.Module):
    """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z) through three orthogonal planes."""

    def __init__(self, in_channels: int, embed_dims: int = 32, timesteps: int = 3,
                 downsample_layers: int = 3, in_proj_kernel_size: int = 3, window_size: int = 7,
                 channels_per_head: int = 32, height_kernel_size: int = 3,
                 feature_shape: Sequence[int] = PAPER_FEATURE_SHAPE,
                 base_mult: float = 4, growth: Sequence[float] = (1, 2, 2, 2.5),
                 fuse_top: bool = False) -> None:
        super().__init__()
        del height_kernel_size
        if downsample_layers < 1:
            raise ValueError(f"downsample_layers must be >= 1, got {downsample_layers}")
        self.feature_shape = tuple(feature_shape)
        self.in_proj = _in_proj(in_channels, embed_dims, in_proj_kernel_size)
        self.widths = level_widths(base_mult * embed_dims, downsample_layers, growth,
                                   channels_per_head)
        self.planes = nn.ModuleDict({
            name: PlaneUNet(embed_dims, embed_dims, self.widths, timesteps, window_size,
                            channels_per_head, fuse_top) for name in ("xy", "xz", "yz")})

    def forward(self, feats: torch.Tensor, last: int | None = None) -> torch.Tensor:
        """(B, T, Cin, X, Y, Z) -> (B, T, C, X, Y, Z); with ``last``, its last ``last`` frames."""
        x, b, t = fold_time(feats)                                           # (BT, Cin, X, Y, Z)
        q = self.in_proj(x)                                                  # (BT, C, X, Y, Z)
        bt, c, nx, ny, nz = q.shape
        xy = self.planes["xy"](q.mean(dim=4).view(b, t, c, nx, ny)).flatten(0, 1)
        xz = self.planes["xz"](q.mean(dim=3).view(b, t, c, nx, nz)).flatten(0, 1)
        yz = self.planes["yz"](q.mean(dim=2).view(b, t, c, ny, nz)).flatten(0, 1)
        out = q + xy[..., None] + xz[:, :, :, None, :] + yz[:, :, None, :, :]   # (BT, C, X, Y, Z)
        out = out.reshape(b, t, c, nx, ny, nz)
        return out if last is None else out[:, t - last:]


def _factory(cls: type[nn.Module], embed_dims: int, downsample_layers: int,
             in_proj_kernel_size: int, window_size: int, channels_per_head: int,
             height_kernel_size: int, feature_shape: Sequence[int] | None,
             ) -> Callable[[int, int], nn.Module]:
    shape = tuple(feature_shape) if feature_shape is not None else PAPER_FEATURE_SHAPE

    def factory(in_channels: int, timesteps: int) -> nn.Module:
        return cls(in_channels, embed_dims, timesteps, downsample_layers=downsample_layers,
                   in_proj_kernel_size=in_proj_kernel_size, window_size=window_size,
                   channels_per_head=channels_per_head, height_kernel_size=height_kernel_size,
                   feature_shape=shape)

    return factory


def make_bev_factory(embed_dims: int = 32, downsample_layers: int = 3,
                     in_proj_kernel_size: int = 3, window_size: int = 7,
                     channels_per_head: int = 32, height_kernel_size: int = 3,
                     feature_shape: Sequence[int] | None = None,
                     ) -> Callable[[int, int], nn.Module]:
    """A ``representation_factory(in_channels, timesteps)`` building :class:`BEVStyle`."""
    return _factory(BEVStyle, embed_dims, downsample_layers, in_proj_kernel_size, window_size,
                    channels_per_head, height_kernel_size, feature_shape)


def make_tpv_factory(embed_dims: int = 32, downsample_layers: int = 3,
                     in_proj_kernel_size: int = 3, window_size: int = 7,
                     channels_per_head: int = 32, height_kernel_size: int = 3,
                     feature_shape: Sequence[int] | None = None,
                     ) -> Callable[[int, int], nn.Module]:
    """A ``representation_factory(in_channels, timesteps)`` building :class:`TPVStyle`."""
    return _factory(TPVStyle, embed_dims, downsample_layers, in_proj_kernel_size, window_size,
                    channels_per_head, height_kernel_size, feature_shape)
