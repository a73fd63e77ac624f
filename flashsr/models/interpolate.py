"""Parameter-free vertical interpolation baselines: ``nearest``, ``bilinear``, ``bicubic``.

Input row ``i`` of a ``(B, 1, H, W)`` image is placed on output row ``i * upscale`` (TULIP convention: the
low-res image is rows ``0::upscale`` of the high-res one) and copied there exactly; the rows in between are
interpolated along the beam axis only, each column (azimuth) independently. Output rows above the last measured
row (``(H-1)*upscale + 1`` ... ``H*upscale - 1``) have no measured row above them: the sample grid is
edge-replicated there, so they repeat the last measured row (``bicubic`` also replicates the edge for its outer
taps).

Values are network-space ranges ``log1p(r / 80)`` (any non-negative unit works); empty pixels are 0 and are
interpolated like any other value, so a measured pixel next to an empty one yields a blend (an honest naive
baseline, not a hole-aware one). ``bicubic`` can overshoot, so its output is clamped at 0 (never negative range).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from flashsr.models.registry import register_model

_CUBIC_A = -0.5  # Keys' choice: reproduces quadratics (torch/OpenCV use -0.75, which does not reproduce lines)


def _cubic_weights(t: Tensor) -> Tensor:
    """Weights ``(4, N)`` of taps at offsets -1, 0, 1, 2 for fractional positions ``t`` ``(N,)`` in ``[0, 1)``."""
    a = _CUBIC_A
    d = torch.stack([t + 1, t, 1 - t, 2 - t]).abs()
    near = ((a + 2) * d - (a + 3)) * d * d + 1  # |d| <= 1
    far = ((a * d - 5 * a) * d + 8 * a) * d - 4 * a  # 1 < |d| < 2
    return torch.where(d <= 1, near, far)


class VerticalInterpolation(nn.Module):
    """``(B, C, H, W) -> (B, C, upscale*H, W)`` by interpolation between measured rows; no parameters.

    Each output row is a fixed weighted sum of a few input rows (gather + multiply-add, no matmul, so the
    measured rows stay bit-exact even where a backend would run matmuls in reduced precision such as TF32).
    """

    learned = False

    def __init__(self, method: str = "bilinear", upscale: int = 4) -> None:
        super().__init__()
        if method not in ("nearest", "bilinear", "bicubic"):
            raise ValueError(f"unknown interpolation method {method!r}")
        if not isinstance(upscale, int) or upscale < 1:
            raise ValueError(f"upscale must be a positive integer, got {upscale!r}")
        self.method = method
        self.upscale = upscale

    def taps(self, rows: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
        """Input-row indices ``(T, upscale*rows)`` (int64) and weights ``(T, upscale*rows)`` (float64)."""
        s = self.upscale
        pos = torch.arange(rows * s, device=device, dtype=torch.float64) / s  # output row in input-row units
        pos = pos.clamp(max=rows - 1)  # edge replicate above the last measured row
        base = pos.floor()
        t = pos - base
        base = base.long()
        if self.method == "nearest":  # ties (t == 0.5) go to the lower row
            idx, w = (base + (t > 0.5).long())[None], torch.ones_like(t)[None]
        elif self.method == "bilinear":
            idx, w = torch.stack([base, base + 1]), torch.stack([1 - t, t])
        else:
            idx, w = base + torch.arange(-1, 3, device=device)[:, None], _cubic_weights(t)
        return idx.clamp(0, rows - 1), w

    def forward(self, x: Tensor) -> Tensor:
        idx, w = self.taps(x.shape[-2], x.device)
        w = w.to(x.dtype)
        out = sum(w[k][:, None] * x.index_select(-2, idx[k]) for k in range(len(idx)))
        return out.clamp(min=0) if self.method == "bicubic" else out

    def extra_repr(self) -> str:
        return f"method={self.method!r}, upscale={self.upscale}"


@register_model
def nearest(**overrides) -> nn.Module:
    """Nearest measured row (ties to the lower row). Overrides: ``upscale`` (default 4)."""
    return VerticalInterpolation("nearest", **overrides)


@register_model
def bilinear(**overrides) -> nn.Module:
    """Linear interpolation between the two neighbouring measured rows. Overrides: ``upscale``."""
    return VerticalInterpolation("bilinear", **overrides)


@register_model
def bicubic(**overrides) -> nn.Module:
    """Cubic convolution (Keys, a=-0.5) over four measured rows, clamped at 0. Overrides: ``upscale``."""
    return VerticalInterpolation("bicubic", **overrides)
