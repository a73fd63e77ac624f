"""The Swin U-Net skeleton shared by TULIP and FLASH (and their ablations).

Data flow for the official KITTI config (tokens are ``(B, H, W, C)``)::

    (B,1,16,1024) -patch_embed-> 16x256x96 -> [stage0] -merge-> 8x128x192 -> [stage1] -merge-> 4x64x384
      -> [stage2] -merge-> 2x32x768 -> [stage3] -bottleneck up-> 4x64x384
      -> skip(enc2) -> [dec0] -up-> 8x128x192 -> skip(enc1) -> [dec1] -up-> 16x256x96 -> skip(enc0) -> [dec2]
      -> norm_up -> head -> (B,1,64,1024)

The encoder features kept for the skips are the INPUTS of the encoder stages. Three parts are pluggable
(:class:`UNetParts`): the block attention, the up-sampler and the skip. Everything else (layer order, drop-path
schedule, init) is fixed here. The token resolution is read from the input at every call, so one model serves any
input whose size fits the patch/merge/window arithmetic (:meth:`SwinUNet.check_input_size`).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from flashsr.models.layers import (Dropout, NormLayer, PatchEmbed, PatchMerging, PixelShuffleHead, SwinBlock,
                                   WindowAttention, effective_window, init_weights, to_pair)


@dataclass
class SwinUNetConfig:
    """Hyper-parameters (official argument names where they exist).

    ``img_size`` is the nominal input ``(rows, cols)`` (validated at construction, used as the benchmark input);
    other sizes work at run time. ``upscale`` is the vertical factor done by the head. ``drop_rate`` is the
    official dropout (after the patch embedding, attention projections and MLPs, everywhere). ``dropout`` is the
    MC-dropout rate: a :class:`~flashsr.models.layers.Dropout` on the input of every decoder stage (after its
    skip) and on the features before the head; the encoder has none, so
    :func:`~flashsr.models.mc_dropout.mc_predict` computes it once per frame (:meth:`SwinUNet.forward_features`).
    0 keeps the official model unchanged. ``norm_eps``: TULIP 1e-6, FLASH 1e-5.
    """

    img_size: tuple[int, int] = (16, 1024)
    upscale: int = 4
    patch_size: tuple[int, int] = (1, 4)
    in_chans: int = 1
    embed_dim: int = 96
    depths: tuple[int, ...] = (2, 2, 2, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: tuple[int, int] = (2, 8)
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    drop_rate: float = 0.0
    attn_drop_rate: float = 0.0
    drop_path_rate: float = 0.1
    dropout: float = 0.0
    norm_eps: float = 1e-6
    circular_padding: bool = True

    def __post_init__(self) -> None:
        self.img_size, self.patch_size, self.window_size = map(to_pair, (self.img_size, self.patch_size,
                                                                         self.window_size))
        self.depths, self.num_heads = tuple(self.depths), tuple(self.num_heads)
        if len(self.depths) != len(self.num_heads) or len(self.depths) < 2:
            raise ValueError(f"depths {self.depths} and num_heads {self.num_heads} need the same length >= 2")
        if self.upscale < 1:
            raise ValueError(f"upscale must be >= 1, got {self.upscale}")
        for name in ("drop_rate", "attn_drop_rate", "drop_path_rate", "dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")

    @classmethod
    def from_overrides(cls, defaults: dict, overrides: dict) -> "SwinUNetConfig":
        """Config from factory ``defaults`` updated by user ``overrides``.

        Also accepts the official ``target_img_size=(rows*upscale, cols)`` and ``in_rows`` (sets ``img_size[0]``).
        Unknown names raise ``TypeError`` listing the accepted ones.
        """
        kw = {**defaults, **overrides}
        if "in_rows" in kw:
            kw["img_size"] = (int(kw.pop("in_rows")), to_pair(kw.get("img_size", cls.img_size))[1])
        if "target_img_size" in kw:
            (h, w), (th, tw) = to_pair(kw.get("img_size", cls.img_size)), to_pair(kw.pop("target_img_size"))
            if tw != w or th % h:
                raise ValueError(f"target_img_size {(th, tw)} must be (k*{h}, {w}) for img_size {(h, w)}")
            kw["upscale"] = th // h
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kw) - names)
        if unknown:
            raise TypeError(f"unknown model argument(s) {unknown}; accepted: {sorted(names | {'in_rows', 'target_img_size'})}")
        return cls(**kw)


@dataclass(frozen=True)
class UNetParts:
    """The pluggable parts. ``attn_layer(dim, window, heads, qkv_bias=, attn_drop=, proj_drop=)`` is a
    :class:`WindowAttention` (sub)class; ``upsample_layer(dim, norm_layer)`` maps ``(B,H,W,C) -> (B,2H,2W,C/2)``;
    ``skip_layer(dim, norm_layer)`` is a module ``(enc, dec) -> fused``, all ``(B, H, W, C)``."""

    attn_layer: Callable[..., WindowAttention]
    upsample_layer: Callable[[int, NormLayer], nn.Module]
    skip_layer: Callable[[int, NormLayer], nn.Module]


class ConcatSkip(nn.Module):
    """TULIP's skip: ``Linear(2C, C)`` of ``concat(dec, enc)`` on channels, ``(B, H, W, C)`` (``norm_layer``
    unused, part of the skip interface)."""

    def __init__(self, dim: int, norm_layer: NormLayer | None = None):
        super().__init__()
        self.proj = nn.Linear(2 * dim, dim)

    def forward(self, enc: torch.Tensor, dec: torch.Tensor) -> torch.Tensor:
        return self.proj(torch.cat([dec, enc], -1))


class SwinStage(nn.Module):
    """``depth`` Swin blocks (shift 0 on even, window/2 on odd blocks), then an optional down- or up-sampler."""

    def __init__(self, cfg: SwinUNetConfig, dim: int, depth: int, num_heads: int, drop_path: list[float],
                 norm_layer: NormLayer, attn_layer: Callable[..., WindowAttention],
                 downsample: nn.Module | None = None, upsample: nn.Module | None = None):
        super().__init__()
        wh, ww = cfg.window_size
        self.blocks = nn.ModuleList(
            SwinBlock(dim, num_heads, cfg.window_size, (0, 0) if i % 2 == 0 else (wh // 2, ww // 2),
                      mlp_ratio=cfg.mlp_ratio, qkv_bias=cfg.qkv_bias, drop=cfg.drop_rate,
                      attn_drop=cfg.attn_drop_rate, drop_path=drop_path[i], norm_layer=norm_layer,
                      attn_layer=attn_layer)
            for i in range(depth))
        self.downsample = downsample
        self.upsample = upsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        if self.downsample is not None:
            x = self.downsample(x)
        if self.upsample is not None:
            x = self.upsample(x)
        return x


class SwinUNet(nn.Module):
    """Swin U-Net super-resolution: ``(B, in_chans, H, W) -> (B, in_chans, upscale*H, W)`` in network space."""

    def __init__(self, config: SwinUNetConfig, parts: UNetParts):
        super().__init__()
        cfg = self.config = config
        self.parts = parts
        norm = functools.partial(nn.LayerNorm, eps=cfg.norm_eps)
        n = len(cfg.depths)
        dims = [cfg.embed_dim * 2 ** i for i in range(n)]
        dpr = torch.linspace(0, cfg.drop_path_rate, sum(cfg.depths)).tolist()
        stage_dpr = [dpr[sum(cfg.depths[:i]):sum(cfg.depths[:i + 1])] for i in range(n)]

        def stage(i: int, **resample: nn.Module | None) -> SwinStage:
            return SwinStage(cfg, dims[i], cfg.depths[i], cfg.num_heads[i], stage_dpr[i], norm, parts.attn_layer,
                             **resample)

        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.in_chans, cfg.embed_dim, norm, cfg.circular_padding)
        self.pos_drop = Dropout(cfg.drop_rate)
        self.encoder_layers = nn.ModuleList(
            stage(i, downsample=PatchMerging(dims[i], norm) if i < n - 1 else None) for i in range(n))
        self.bottleneck = parts.upsample_layer(dims[-1], norm)
        dec = range(n - 2, -1, -1)  # decoder stage k works at encoder stage k's resolution and reuses its drop path
        self.skip_connections = nn.ModuleList(parts.skip_layer(dims[k], norm) for k in dec)
        self.decoder_drops = nn.ModuleList(Dropout(cfg.dropout) for _ in dec)
        self.decoder_layers = nn.ModuleList(
            stage(k, upsample=parts.upsample_layer(dims[k], norm) if k > 0 else None) for k in dec)
        self.norm_up = norm(cfg.embed_dim)
        self.head_drop = Dropout(cfg.dropout)
        self.head = PixelShuffleHead(cfg.embed_dim, (cfg.upscale, cfg.patch_size[1]), cfg.in_chans)
        self.apply(init_weights)
        self.check_input_size(*cfg.img_size)

    def check_input_size(self, H: int, W: int) -> None:
        """Raise ``ValueError`` unless an ``H x W`` input fits the patch, merge and window sizes at every stage."""
        cfg = self.config
        (ph, pw), (wh, ww), n = cfg.patch_size, cfg.window_size, len(cfg.depths)
        hint = (f"input {H}x{W} does not fit this model (patch {cfg.patch_size}, {n - 1} merges, window "
                f"{cfg.window_size}): use rows divisible by {ph * 2 ** (n - 1)} and columns divisible by "
                f"{pw * 2 ** (n - 1) * ww}, e.g. {ph * 2 ** (n - 1) * wh}x{pw * 2 ** (n - 1) * ww * 4}")
        h, w = H, W
        for i in range(n):
            div = (ph, pw) if i == 0 else (2, 2)
            if h % div[0] or w % div[1]:
                raise ValueError(hint)
            h, w = h // div[0], w // div[1]
            try:
                effective_window(h, w, cfg.window_size, (wh // 2, ww // 2))
            except ValueError as e:
                raise ValueError(f"{hint} ({e})") from None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, in_chans, H, W)`` network-space image -> ``(B, in_chans, upscale*H, W)``."""
        return self.forward_head(*self.forward_features(x))

    def forward_features(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Encoder half: patch embedding, encoder stages, bottleneck up-sampler.

        Returns ``(bottleneck, *skips)``: the up-sampled bottleneck tokens and the encoder features the decoder
        uses, deepest first, all ``(B, h, w, C)``. No ``dropout`` site lies here (only the official ``drop_rate``).
        """
        if x.ndim != 4 or x.shape[1] != self.config.in_chans:
            raise ValueError(f"expected (B, {self.config.in_chans}, H, W), got {tuple(x.shape)}")
        if not torch.compiler.is_compiling():
            self.check_input_size(x.shape[-2], x.shape[-1])
        x = self.pos_drop(self.patch_embed(x))
        skips = []
        for layer in self.encoder_layers:
            skips.append(x)
            x = layer(x)
        return (self.bottleneck(x), *reversed(skips[:-1]))

    def forward_head(self, x: torch.Tensor, *skips: torch.Tensor) -> torch.Tensor:
        """Decoder half, from :meth:`forward_features`' outputs to ``(B, in_chans, upscale*H, W)``."""
        for skip, drop, layer, enc in zip(self.skip_connections, self.decoder_drops, self.decoder_layers, skips):
            x = layer(drop(skip(enc, x)))
        return self.head(self.head_drop(self.norm_up(x)))
