"""FLASH: TULIP's Swin U-Net with frequency-aware attention (FA), adaptive multi-scale fusion skips (MSF) and
patch expanding (LayerNorm eps 1e-5).

Switches ``fa=`` / ``msf=`` select the paper's ablations (``flash_none``: FLASH's backbone with plain window
attention and TULIP's concat+Linear skip). ``fft_backend="torch"`` uses ``torch.fft``; ``"matmul"`` writes
rfft2/irfft2 as real matmuls with fixed DFT matrices built for the runtime token map (exports to ONNX with either
exporter). ``flash`` is the official KITTI config with the 34,363,341 parameters the official model uses (its ~2.36 M
unused experimental parameters are not built; :func:`flashsr.models.official.load_official` drops them).
"""
from __future__ import annotations

import functools
import math

import torch
from torch import nn

from flashsr.models.layers import CBAM, NormLayer, PatchExpanding, WindowAttention, compile_friendly_cache
from flashsr.models.registry import register_model
from flashsr.models.swin_unet import ConcatSkip, SwinUNet, SwinUNetConfig, UNetParts

FFT_BACKENDS = ("torch", "matmul")


# --------------------------------------------------------------------------------------- FFT as real matmuls

@compile_friendly_cache
def dft_matrices(H: int, W: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
    """Real DFT matrices for an ``H x W`` map (built in float64, returned in ``dtype``).

    Returns ``(cw, sw, ch, sh, icw, isw)``: ``cw, sw (W, K)`` = cos/sin(2 pi w k / W) with ``K = W//2 + 1``;
    ``ch, sh (H, H)`` = cos/sin(2 pi h k / H); ``icw, isw (K, W)`` the half-spectrum inverse along W
    (weights c_k / W, c_k = 1 for the DC and Nyquist bins, else 2; their sine rows are 0 as c2r ignores those
    imaginary parts).
    """
    K = W // 2 + 1

    def angle(n: int, k: int, size: int) -> torch.Tensor:  # exact integer phase before scaling
        return 2 * math.pi * ((torch.arange(n, dtype=torch.float64)[:, None]
                               * torch.arange(k, dtype=torch.float64)[None, :]) % size) / size

    aw, ah = angle(W, K, W), angle(H, H, H)
    weight = torch.full((K,), 2.0, dtype=torch.float64)
    weight[0] = 1.0
    if W % 2 == 0:
        weight[-1] = 1.0
    isw = (weight[:, None] * torch.sin(aw).T) / W
    isw[0] = 0.0
    if W % 2 == 0:
        isw[-1] = 0.0
    mats = (torch.cos(aw), torch.sin(aw), torch.cos(ah), torch.sin(ah), (weight[:, None] * torch.cos(aw).T) / W, isw)
    return tuple(m.to(device=device, dtype=dtype) for m in mats)


def rfft2_matmul(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.fft.rfft2`` of real ``x (..., H, W)`` as matmuls: ``(real, imag)``, each ``(..., H, W//2+1)``."""
    cw, sw, ch, sh, _, _ = dft_matrices(x.shape[-2], x.shape[-1], x.dtype, x.device)
    re, im = x @ cw, -(x @ sw)                       # along W
    return ch @ re + sh @ im, ch @ im - sh @ re      # along H: times exp(-i theta)


def irfft2_matmul(re: torch.Tensor, im: torch.Tensor, W: int) -> torch.Tensor:
    """``torch.fft.irfft2(re + i*im, s=(H, W))`` as matmuls, for a half spectrum ``(..., H, W//2+1)``."""
    H = re.shape[-2]
    _, _, ch, sh, icw, isw = dft_matrices(H, W, re.dtype, re.device)
    re, im = (ch @ re - sh @ im) / H, (ch @ im + sh @ re) / H  # along H: times exp(+i theta)
    return re @ icw - im @ isw                                 # Hermitian half spectrum to real, along W


# ------------------------------------------------------------------------------------------------ FA and MSF

class FrequencyAwareAttention(WindowAttention):
    """FA: shifted-window attention plus a global frequency branch, ``(B, H, W, C) -> (B, H, W, C)``::

        m = mean_C(x)                 (B, H, W)      x = the normed block input, unshifted, un-windowed
        F = rfft2(m);  gate = sigmoid(gate_conv(|F|))   (1x1 conv 1 -> 1: 2 parameters)
        f = irfft2(F * gate, s=(H, W))
        out = window_attention(x) + alpha * f        (f broadcast over C, alpha init 0.1)

    The branch runs in float32 (float64 stays float64) with autocast disabled. Official names: ``alpha`` is
    ``attn.freq_weight``, ``gate`` is ``attn.freq_conv_orig.0``.
    """

    def __init__(self, dim: int, window_size: tuple[int, int], num_heads: int, qkv_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0, fft_backend: str = "torch"):
        super().__init__(dim, window_size, num_heads, qkv_bias, attn_drop, proj_drop)
        if fft_backend not in FFT_BACKENDS:
            raise ValueError(f"fft_backend must be one of {FFT_BACKENDS}, got {fft_backend!r}")
        self.fft_backend = fft_backend
        self.alpha = nn.Parameter(torch.tensor(0.1))
        self.gate = nn.Conv2d(1, 1, kernel_size=1)

    def frequency_branch(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, H, W, C) -> f (B, H, W)`` in float32 (or float64), whatever autocast says."""
        dtype = torch.promote_types(x.dtype, torch.float32)
        H, W = x.shape[1:3]
        with torch.autocast(device_type=x.device.type, enabled=False):
            m = x.to(dtype).mean(-1)
            w, b = self.gate.weight.to(dtype).reshape(()), self.gate.bias.to(dtype).reshape(())
            if self.fft_backend == "torch":
                spec = torch.fft.rfft2(m)
                return torch.fft.irfft2(spec * torch.sigmoid(w * spec.abs() + b), s=(H, W))
            re, im = rfft2_matmul(m)
            # |F| with a zero gradient at F = 0 (like torch.abs of a complex tensor), no NaN
            gate = torch.sigmoid(w * torch.sqrt((re * re + im * im).clamp_min(1e-30)) + b)
            return irfft2_matmul(re * gate, im * gate, W)

    def forward_map(self, x: torch.Tensor, shift: tuple[int, int] = (0, 0)) -> torch.Tensor:
        return super().forward_map(x, shift) + self.alpha * self.frequency_branch(x)[..., None]

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, fft_backend={self.fft_backend!r}"


class MultiScaleFusion(nn.Module):
    """MSF skip ``(enc, dec) -> fused``, all ``(B, H, W, C)`` (NCHW convs, channels-last memory)::

        s = enc + dec;  f_k = conv_kxk(s) for k = 1, 3, 5 (C -> C, bias, 'same' padding)
        w = softmax_3(fusion_weights(cat(f1, f3, f5)))   Conv1x1(3C -> C) -> ReLU -> Conv1x1(C -> 3)
        out = project(CBAM(sum_k w_k * f_k))             project = Conv1x1(C -> C) -> GroupNorm(8, C) -> ReLU

    ``norm_layer`` is unused (skip interface of the U-Net); official names except ``cbam.`` (see official.py).
    """

    def __init__(self, dim: int, norm_layer: NormLayer | None = None, groups: int = 8, reduction: int = 8):
        super().__init__()
        self.conv1x1 = nn.Conv2d(dim, dim, 1)
        self.conv3x3 = nn.Conv2d(dim, dim, 3, padding=1)
        self.conv5x5 = nn.Conv2d(dim, dim, 5, padding=2)
        self.fusion_weights = nn.Sequential(nn.Conv2d(3 * dim, dim, 1), nn.ReLU(inplace=True), nn.Conv2d(dim, 3, 1))
        self.cbam = CBAM(dim, reduction)
        self.project = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.GroupNorm(min(groups, dim), dim), nn.ReLU(inplace=True))

    def forward(self, enc: torch.Tensor, dec: torch.Tensor) -> torch.Tensor:
        s = (enc + dec).permute(0, 3, 1, 2)  # channels-last memory
        if s.shape[2] * s.shape[3] < 4 * s.shape[1]:
            s = s.contiguous()  # oneDNN's NCHW convs win on small maps with many channels (4x64x384: 18 vs 27 ms)
        feats = [self.conv1x1(s), self.conv3x3(s), self.conv5x5(s)]
        w = torch.softmax(self.fusion_weights(torch.cat(feats, 1)), dim=1)
        fused = sum(w[:, k:k + 1] * f for k, f in enumerate(feats))
        return self.project(self.cbam(fused)).permute(0, 2, 3, 1).contiguous()


# -------------------------------------------------------------------------------------------------- factories

FLASH_KITTI = dict(img_size=(16, 1024), upscale=4, patch_size=(1, 4), embed_dim=96, depths=(2, 2, 2, 2),
                   num_heads=(3, 6, 12, 24), window_size=(2, 8), mlp_ratio=4.0, drop_path_rate=0.1, norm_eps=1e-5)
FLASH_TINY = {**FLASH_KITTI, "embed_dim": 16, "depths": (2, 2, 2), "num_heads": (1, 2, 4)}
FLASH_SMALL = {**FLASH_KITTI, "embed_dim": 32, "num_heads": (1, 2, 4, 8)}


def flash_parts(fa: bool = True, msf: bool = True, fft_backend: str = "torch") -> UNetParts:
    """FLASH's pluggable parts: FA or window attention, MSF or concat skip; always patch expanding."""
    if fft_backend not in FFT_BACKENDS:
        raise ValueError(f"fft_backend must be one of {FFT_BACKENDS}, got {fft_backend!r}")
    attn = functools.partial(FrequencyAwareAttention, fft_backend=fft_backend) if fa else WindowAttention
    return UNetParts(attn_layer=attn, upsample_layer=PatchExpanding, skip_layer=MultiScaleFusion if msf else ConcatSkip)


def build_flash(defaults: dict, overrides: dict) -> SwinUNet:
    """FLASH skeleton; ``overrides`` may hold ``fa``, ``msf``, ``fft_backend`` and any :class:`SwinUNetConfig` field."""
    kw = {"fa": True, "msf": True, "fft_backend": "torch", **defaults, **overrides}
    parts = flash_parts(kw.pop("fa"), kw.pop("msf"), kw.pop("fft_backend"))
    return SwinUNet(SwinUNetConfig.from_overrides(kw, {}), parts)


@register_model
def flash(**overrides) -> SwinUNet:
    """Official FLASH, KITTI config (16x1024 -> 64x1024), FA + MSF."""
    return build_flash(FLASH_KITTI, overrides)


@register_model
def flash_msf_only(**overrides) -> SwinUNet:
    """FLASH ablation: MSF skips, plain window attention."""
    return build_flash({**FLASH_KITTI, "fa": False}, overrides)


@register_model
def flash_fa_only(**overrides) -> SwinUNet:
    """FLASH ablation: FA attention, TULIP's concat+Linear skips."""
    return build_flash({**FLASH_KITTI, "msf": False}, overrides)


@register_model
def flash_none(**overrides) -> SwinUNet:
    """FLASH ablation with neither module: window attention, concat skips, patch expanding, eps 1e-5."""
    return build_flash({**FLASH_KITTI, "fa": False, "msf": False}, overrides)


@register_model
def flash_tiny(**overrides) -> SwinUNet:
    """FLASH (FA + MSF) with embed 16, three stages (2, 2, 2) and heads (1, 2, 4): ~0.25 M parameters."""
    return build_flash(FLASH_TINY, overrides)


@register_model
def flash_small(**overrides) -> SwinUNet:
    """FLASH (FA + MSF) with embed 32 and heads (1, 2, 4, 8), official depths: ~3.8 M parameters (CPU scale)."""
    return build_flash(FLASH_SMALL, overrides)
