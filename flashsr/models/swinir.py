"""SwinIR (Liang et al. 2021) adapted to range images: 4x vertical super-resolution (SPEC 3.4).

Data flow for ``swinir_range`` (SwinIR-M; tokens are ``(B, H, W, C)``, C = 180)::

    (B,1,16,1024) -pad-> conv_first 3x3 -> LayerNorm -> 6 x [6 Swin blocks (window 8x8, shift 0/4) -> conv 3x3
      -> + group input] -> LayerNorm -> conv 3x3 -> + conv_first output -> Dropout(dropout)
      -> conv 3x3 (C -> 64) + LeakyReLU -> conv 3x3 (64 -> 4*64) -> vertical pixel shuffle (64, 64x1024)
      -> conv 3x3 (64 -> 1) -> crop -> (B,1,64,1024)

Windows: SwinIR's square 8x8 window is kept. A 16-row map holds two window rows; the shifted blocks roll by 4
rows/columns and use the standard Swin mask (no attention across the roll seam). As in SwinIR the input is padded
to a multiple of the window before the network and the output cropped: rows with *reflect* padding (at the top
rows, beyond the last beam), columns with *circular* padding (azimuth wraps around, so the padded columns are
real neighbours). Heights 8/16/32 and widths 512/1024 need no padding. A map smaller than the window uses a
window as large as the map (:func:`flashsr.models.layers.effective_window`). SwinIR's RGB mean/range
normalisation is dropped (one channel of network-space ranges).

MC dropout (``dropout``, default 0 = SwinIR unchanged), as in TULIP/FLASH here: only the second half of the network
samples, with a ``Dropout`` on the input of each of the last ``floor(groups / 2)`` residual groups (3 of SwinIR-M's
6; none of the tiny config's 1) and on the deep features before the upsampler, so
:func:`~flashsr.models.mc_dropout.mc_predict` runs the first half once per frame
(:meth:`SwinIRRange.forward_features`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flashsr.models.layers import Dropout, SwinBlock, init_weights
from flashsr.models.registry import register_model


class ResidualSwinGroup(nn.Module):
    """SwinIR's RSTB on ``(B, H, W, C)``: ``x + conv3x3(blocks(x))``; blocks alternate shift 0 and window/2."""

    def __init__(self, dim: int, depth: int, num_heads: int, window_size: int, mlp_ratio: float, drop: float,
                 attn_drop: float, drop_path: list[float]):
        super().__init__()
        window, half = (window_size, window_size), (window_size // 2, window_size // 2)
        self.blocks = nn.Sequential(*(
            SwinBlock(dim, num_heads, window, shift_size=half if i % 2 else (0, 0), mlp_ratio=mlp_ratio, drop=drop,
                      attn_drop=attn_drop, drop_path=drop_path[i])
            for i in range(depth)
        ))
        self.conv = nn.Conv2d(dim, dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(self.blocks(x).permute(0, 3, 1, 2)).permute(0, 2, 3, 1)


def vertical_pixel_shuffle(x: torch.Tensor, r: int) -> torch.Tensor:
    """``(B, C*r, H, W) -> (B, C, H*r, W)``; channel ``c*r + i`` goes to row ``h*r + i`` (``nn.PixelShuffle`` order).

    Done in channels-last layout (a view for the channels-last input the convs here produce) and returned
    channels-last strided, so the next conv stays on the fast channels-last path.
    """
    B, D, H, W = x.shape
    y = x.permute(0, 2, 3, 1).reshape(B, H, W, D // r, r).permute(0, 1, 4, 2, 3).reshape(B, H * r, W, D // r)
    return y.permute(0, 3, 1, 2)


class SwinIRRange(nn.Module):
    """SwinIR with a vertical-only pixel-shuffle upsampler: ``(B, 1, H, W) -> (B, 1, upscale*H, W)``.

    Args (SwinIR names): ``embed_dim``; ``depths``/``num_heads`` per residual group; ``window_size`` (square);
    ``mlp_ratio``; ``drop_rate`` (MLP/projection dropout), ``attn_drop_rate``, ``drop_path_rate`` (linear over all
    blocks); ``num_feat`` (upsampler width); ``upscale`` (vertical factor); ``dropout`` (MC dropout, see module doc).
    """

    learned = True

    def __init__(self, upscale: int = 4, embed_dim: int = 180, depths: tuple[int, ...] = (6,) * 6,
                 num_heads: tuple[int, ...] = (6,) * 6, window_size: int = 8, mlp_ratio: float = 2.0,
                 drop_rate: float = 0.0, attn_drop_rate: float = 0.0, drop_path_rate: float = 0.1,
                 num_feat: int = 64, dropout: float = 0.0):
        super().__init__()
        if len(depths) != len(num_heads):
            raise ValueError(f"depths {depths} and num_heads {num_heads} differ in length")
        if upscale < 1:
            raise ValueError(f"upscale must be >= 1, got {upscale}")
        self.upscale, self.window_size = upscale, window_size
        self.conv_first = nn.Conv2d(1, embed_dim, 3, padding=1)
        self.embed_norm = nn.LayerNorm(embed_dim)
        self.pos_drop = Dropout(drop_rate)
        dpr = torch.linspace(0, drop_path_rate, sum(depths)).tolist()
        starts = [sum(depths[:i]) for i in range(len(depths))]
        self.layers = nn.ModuleList(
            ResidualSwinGroup(embed_dim, d, h, window_size, mlp_ratio, drop_rate, attn_drop_rate,
                              dpr[s:s + d])
            for d, h, s in zip(depths, num_heads, starts)
        )
        self.sampled_from = (len(depths) + 1) // 2  # groups from this index on get an MC-dropout input
        self.group_drops = nn.ModuleList(Dropout(dropout) for _ in depths[self.sampled_from:])
        self.norm = nn.LayerNorm(embed_dim)
        self.conv_after_body = nn.Conv2d(embed_dim, embed_dim, 3, padding=1)
        self.head_drop = Dropout(dropout)
        self.conv_before_upsample = nn.Sequential(nn.Conv2d(embed_dim, num_feat, 3, padding=1),
                                                  nn.LeakyReLU(inplace=True))
        self.upsample = nn.Conv2d(num_feat, upscale * num_feat, 3, padding=1)
        self.conv_last = nn.Conv2d(num_feat, 1, 3, padding=1)
        self.apply(init_weights)

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        """Pad ``(B, 1, H, W)`` up to multiples of the window: reflect rows at the top end, wrap columns around.

        A side shorter than the window is left alone (the blocks then use a window as large as that side).
        """
        H, W = x.shape[-2:]
        ws = self.window_size
        ph = (-H) % ws if H > ws else 0
        pw = (-W) % ws if W > ws else 0
        if ph:
            x = F.pad(x, (0, 0, 0, ph), mode="reflect")
        if pw:
            x = F.pad(x, (0, pw, 0, 0), mode="circular")
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(B, 1, H, W)`` network-space ranges -> ``(B, 1, upscale*H, W)``."""
        return self.forward_head(*self.forward_features(x))

    def forward_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
        """First half (no ``dropout`` site): tokens ``(B, h, w, C)`` after the first ``sampled_from`` groups, the
        ``conv_first`` output ``(B, C, h, w)`` of the padded input, and ``(H, W)`` of the unpadded input."""
        if x.ndim != 4 or x.shape[1] != 1:
            raise ValueError(f"SwinIR-range expects (B, 1, H, W), got {tuple(x.shape)}")
        feat = self.conv_first(self.pad(x)).contiguous(memory_format=torch.channels_last)  # = (B, H, W, C) tokens
        t = self.pos_drop(self.embed_norm(feat.permute(0, 2, 3, 1)))
        for layer in self.layers[:self.sampled_from]:
            t = layer(t)
        return t, feat, (x.shape[-2], x.shape[-1])

    def forward_head(self, t: torch.Tensor, feat: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """Second half, from :meth:`forward_features`' outputs to ``(B, 1, upscale*H, W)``."""
        for drop, layer in zip(self.group_drops, self.layers[self.sampled_from:]):
            t = layer(drop(t))
        y = self.conv_after_body(self.norm(t).permute(0, 3, 1, 2)) + feat
        y = self.upsample(self.conv_before_upsample(self.head_drop(y)))
        y = self.conv_last(vertical_pixel_shuffle(y, self.upscale))
        return y[:, :, : self.upscale * size[0], :size[1]]


SWINIR_M = dict(embed_dim=180, depths=(6,) * 6, num_heads=(6,) * 6, window_size=8, mlp_ratio=2.0, num_feat=64)
SWINIR_TINY = dict(embed_dim=32, depths=(2,), num_heads=(2,), window_size=8, mlp_ratio=2.0, num_feat=16)


@register_model
def swinir_range(**overrides) -> nn.Module:
    """SwinIR-M (6 groups x 6 blocks, embed 180, window 8, heads 6, MLP 2) with a 4x vertical upsampler."""
    return SwinIRRange(**{**SWINIR_M, **overrides})


@register_model
def swinir_range_tiny(**overrides) -> nn.Module:
    """Small CPU/CI variant: embed 32, one group of 2 blocks (plain + shifted), 2 heads, upsampler width 16."""
    return SwinIRRange(**{**SWINIR_TINY, **overrides})
