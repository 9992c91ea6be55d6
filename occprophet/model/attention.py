"""Attention blocks of the voxel side: causal temporal attention and a windowed Swin block.

Both are clean pre-LN transformer layers.  The official code inherits mmcv's habit of adding the
*normalised* query back on top of the residual (``q + LN(q) + attn(LN(q))``); we deliberately do
not reproduce that double add (DESIGN.md).  Every attention product goes through
``torch.nn.functional.scaled_dot_product_attention`` so that the FLOP profiler, which forces the
MATH backend, sees and counts it; masks are built from static shapes only, so the blocks also run
on the ``meta`` device.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class FeedForward(nn.Sequential):
    """Linear(E -> hidden) -> ReLU -> Linear(hidden -> E): the transformer MLP (no dropout)."""

    def __init__(self, embed_dims: int, hidden_dims: int) -> None:
        super().__init__(nn.Linear(embed_dims, hidden_dims), nn.ReLU(inplace=True),
                         nn.Linear(hidden_dims, embed_dims))


class MultiheadSelfAttention(nn.Module):
    """Self-attention over (N, L, E) with a fused qkv projection; the core is SDPA.

    ``attn_mask`` is passed straight to SDPA (boolean "may attend" or an additive float bias,
    broadcastable to (N, heads, L, L)); ``is_causal`` uses SDPA's own lower-triangular mask.
    Parameter count equals ``nn.MultiheadAttention`` (4E^2 + 4E).
    """

    def __init__(self, embed_dims: int, num_heads: int) -> None:
        super().__init__()
        if num_heads < 1 or embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(embed_dims, 3 * embed_dims)
        self.proj = nn.Linear(embed_dims, embed_dims)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None,
                is_causal: bool = False) -> torch.Tensor:
        n, length, e = x.shape
        h = self.num_heads
        qkv = self.qkv(x).view(n, length, 3, h, e // h).permute(2, 0, 3, 1, 4)  # (3, N, h, L, d)
        q, k, v = qkv.unbind(0)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, is_causal=is_causal)
        y = y.transpose(1, 2).reshape(n, length, e)                               # (N, L, E)
        return self.proj(y)


class TemporalAttention(nn.Module):
    """Causal pre-LN transformer layer along the time axis of (..., T, E).

    Any leading dims are flattened into independent sequences (one per scene / BEV cell / height
    bin), so the same module serves all three TAF branches and the conditional-TA Forecaster.
    Step t only attends to steps <= t (the official mask): in the Refiner this keeps the observed
    slots blind to the forecast slots.  The learned positional embedding is initialised with
    trunc_normal(std 0.02) instead of the official ``randn`` (std 1), which would swamp
    unit-scale features at initialisation.
    """

    def __init__(self, embed_dims: int, num_heads: int, timesteps: int) -> None:
        super().__init__()
        self.timesteps = timesteps
        self.pos_embed = nn.Parameter(torch.empty(timesteps, embed_dims))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.attn = MultiheadSelfAttention(embed_dims, num_heads)
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = FeedForward(embed_dims, 4 * embed_dims)
        self.norm_out = nn.LayerNorm(embed_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead, (t, e) = x.shape[:-2], x.shape[-2:]
        if t != self.timesteps:
            raise ValueError(f"TemporalAttention built for {self.timesteps} steps, got {t}")
        x = x.reshape(-1, t, e) + self.pos_embed                     # (N, T, E)
        x = x + self.attn(self.norm1(x), is_causal=True)             # causal MHA
        x = x + self.ffn(self.norm2(x))
        return self.norm_out(x).view(*lead, t, e)                    # (..., T, E)


def _relative_position_index(window_size: int, device: torch.device) -> torch.Tensor:
    """(N, N) index into the ((2w-1)^2, heads) bias table, N = w*w tokens in row-major order."""
    w = window_size
    coords = torch.stack(torch.meshgrid(torch.arange(w, device=device),
                                        torch.arange(w, device=device), indexing="ij"))
    coords = coords.flatten(1)                                       # (2, N)
    rel = coords[:, :, None] - coords[:, None, :] + (w - 1)          # (2, N, N) in [0, 2w-2]
    return rel[0] * (2 * w - 1) + rel[1]


def _partition(x: torch.Tensor, w: int) -> torch.Tensor:
    """(B, H, W, E) with H, W multiples of w -> (B * nW, w*w, E), windows row-major."""
    b, h, wd, e = x.shape
    x = x.view(b, h // w, w, wd // w, w, e).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b * (h // w) * (wd // w), w * w, e)


def _merge(x: torch.Tensor, w: int, b: int, h: int, wd: int) -> torch.Tensor:
    """Inverse of :func:`_partition`."""
    e = x.shape[-1]
    x = x.view(b, h // w, wd // w, w, w, e).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, wd, e)


class WindowAttention2d(nn.Module):
    """Non-shifted window MSA on a token map (B', H, W, E) with a relative-position bias.

    The map is zero-padded at the bottom/right to a multiple of the window (also when it is
    smaller than one window, the official ``pad_small_map`` behaviour) and cropped back after.
    Unlike the official code the padding tokens are *masked out as keys*, so what the valid
    tokens see does not depend on the grid happening to be a window multiple.  Every window
    keeps at least one valid key (padding is < w per side), so no row is fully masked.
    """

    def __init__(self, embed_dims: int, num_heads: int, window_size: int) -> None:
        super().__init__()
        if window_size < 1:
            raise ValueError(f"window_size must be >= 1, got {window_size}")
        self.window_size = window_size
        self.num_heads = num_heads
        self.attn = MultiheadSelfAttention(embed_dims, num_heads)
        self.relative_position_bias_table = nn.Parameter(
            torch.empty((2 * window_size - 1) ** 2, num_heads))
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def _mask(self, b: int, h: int, wd: int, hp: int, wp: int, like: torch.Tensor) -> torch.Tensor:
        """Additive attention mask: relative bias (+ -inf on padded keys), 4-D for fused SDPA."""
        w, n = self.window_size, self.window_size ** 2
        index = _relative_position_index(w, like.device)
        bias = self.relative_position_bias_table[index.flatten()]            # (N*N, heads)
        bias = bias.view(n, n, -1).permute(2, 0, 1).to(like.dtype)[None]     # (1, heads, N, N)
        if hp == h and wp == wd:
            return bias                                                       # broadcasts over B'nW
        rows = torch.arange(hp, device=like.device) < h                      # (Hp,)
        cols = torch.arange(wp, device=like.device) < wd                     # (Wp,)
        valid = (rows[:, None] & cols[None, :])[None, :, :, None]            # (1, Hp, Wp, 1)
        valid = _partition(valid, w)[..., 0]                                  # (nW, N)
        pad = torch.zeros(valid.shape, dtype=like.dtype, device=like.device)
        pad = pad.masked_fill(~valid, float("-inf"))[:, None, None, :]        # (nW, 1, 1, N)
        return (bias + pad).repeat(b, 1, 1, 1)                                # (B'nW, heads, N, N)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, wd, _ = x.shape
        w = self.window_size
        hp, wp = -(-h // w) * w, -(-wd // w) * w
        x = F.pad(x, (0, 0, 0, wp - wd, 0, hp - h))                 # (B', Hp, Wp, E) zero pad
        windows = _partition(x, w)                                  # (B' nW, N, E)
        windows = self.attn(windows, attn_mask=self._mask(b, h, wd, hp, wp, windows))
        x = _merge(windows, w, b, hp, wp)                           # (B', Hp, Wp, E)
        return x[:, :h, :wd]                                        # crop back


class SwinBlock(nn.Module):
    """One non-shifted Swin layer on (B', H, W, E): W-MSA and FFN(4E) residuals + a final LN.

    This is what the paper calls "W-MSA" in the TAF BEV branch (the official code uses a whole
    block, with the output LayerNorm).
    """

    def __init__(self, embed_dims: int, num_heads: int, window_size: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(embed_dims)
        self.attn = WindowAttention2d(embed_dims, num_heads, window_size)
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = FeedForward(embed_dims, 4 * embed_dims)
        self.norm_out = nn.LayerNorm(embed_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))                            # (B', H, W, E)
        x = x + self.ffn(self.norm2(x))
        return self.norm_out(x)
