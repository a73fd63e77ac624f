"""Parameter-free vertical interpolation baselines: ``nearest``, ``bilinear``, ``bicubic``, ``bilinear_skip``.

Input row ``i`` of a ``(B, 1, H, W)`` image is placed on output row ``i * upscale`` (TULIP convention: the
low-res image is rows ``0::upscale`` of the high-res one); the rows in between are interpolated along the beam
axis only, each column (azimuth) independently. Output rows above the last measured row (``(H-1)*upscale + 1``
... ``H*upscale - 1``) have no measured row above them: the sample grid is edge-replicated there, so they repeat
the last measured row (``bicubic`` also replicates the edge for its outer taps).

Inputs and outputs are network-space ranges (:func:`flashsr.projection.to_network` with ``encoding``, like every
registry model). Two choices, both arguments of every baseline:

- ``space``: ``"metres"`` (default) converts to metres, interpolates and converts back; ``"network"``
  interpolates the network-space values themselves (what flashsr did before 0.2: ``log1p(r/80)`` is concave, so
  a linear blend there under-estimates every range between two measured rows). Measured on the 7 real KITTI
  scans (TULIP protocol) linear interpolation in metres has MAE 1.454 m against 1.463 m in log space
  (``benchmarks/README.md``). In ``"network"`` space the measured rows are copied bit-exactly; in ``"metres"``
  they go through ``to_network(from_network(x))`` (float32 rounding; :class:`flashsr.infer.Upsampler` copies
  the measured rows back exactly anyway).
- ``holes``: ``"blend"`` (default) interpolates an empty pixel (0) like any other value, so a measured pixel next
  to an empty one yields a point halfway to the sensor (the naive baseline); ``"skip"`` ignores empty taps and
  renormalises the weights of the valid ones (empty only where every tap is empty). ``bicubic`` with ``"skip"``
  uses the cubic where all four taps are valid and falls back to the hole-skipping linear value elsewhere.
  ``bilinear_skip`` (``bilinear`` in metres with ``holes="skip"``) is the strongest baseline we measured on the
  real scans (MAE 1.209 m, CD 0.151 m², IoU 0.311, F1 0.475) and the default base of residual models
  (:mod:`flashsr.models.residual`).

``bicubic`` can overshoot, so its output is clamped at 0 (never negative range).
"""
from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from flashsr.models.registry import register_model
from flashsr.projection import check_encoding, from_network, to_network

_CUBIC_A = -0.5  # Keys' choice: reproduces quadratics (torch/OpenCV use -0.75, which does not reproduce lines)
METHODS = ("nearest", "bilinear", "bicubic")
#: The registered baselines, the strongest on the real KITTI scans first (benchmarks/README.md): the default
#: comparison of ``flashsr evaluate`` and what ``flashsr demo`` scores the shipped model against.
BASELINES = ("bilinear_skip", "bilinear", "bicubic", "nearest")
SPACES = ("metres", "network")
HOLES = ("blend", "skip")


def _cubic_weights(t: Tensor) -> Tensor:
    """Weights ``(4, N)`` of taps at offsets -1, 0, 1, 2 for fractional positions ``t`` ``(N,)`` in ``[0, 1)``."""
    a = _CUBIC_A
    d = torch.stack([t + 1, t, 1 - t, 2 - t]).abs()
    near = ((a + 2) * d - (a + 3)) * d * d + 1  # |d| <= 1
    far = ((a * d - 5 * a) * d + 8 * a) * d - 4 * a  # 1 < |d| < 2
    return torch.where(d <= 1, near, far)


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"unknown interpolation {name} {value!r}; use one of {choices}")
    return value


class VerticalInterpolation(nn.Module):
    """``(B, C, H, W) -> (B, C, upscale*H, W)`` network-space images by interpolation between measured rows.

    Each output row is a fixed weighted sum of a few input rows (gather + multiply-add, no matmul, so the
    result does not depend on a backend running matmuls in reduced precision such as TF32). No parameters.

    Args:
        method: ``"nearest"``, ``"bilinear"`` or ``"bicubic"``.
        upscale: vertical factor.
        space: ``"metres"`` or ``"network"`` (module docstring).
        holes: ``"blend"`` or ``"skip"`` (module docstring).
        encoding: the network space of inputs and outputs (``"log"`` or ``"linear"``).
    """

    learned = False

    def __init__(self, method: str = "bilinear", upscale: int = 4, *,
                 space: Literal["metres", "network"] = "metres", holes: Literal["blend", "skip"] = "blend",
                 encoding: str = "log") -> None:
        super().__init__()
        self.method = _check_choice("method", method, METHODS)
        self.space = _check_choice("space", space, SPACES)
        self.holes = _check_choice("holes", holes, HOLES)
        self.encoding = check_encoding(encoding)
        if not isinstance(upscale, int) or upscale < 1:
            raise ValueError(f"upscale must be a positive integer, got {upscale!r}")
        self.upscale = upscale

    def taps(self, rows: int, device: torch.device | None = None,
             method: str | None = None) -> tuple[Tensor, Tensor]:
        """Input-row indices ``(T, upscale*rows)`` (int64) and weights ``(T, upscale*rows)`` (float64) of
        ``method`` (default: this module's)."""
        s, method = self.upscale, method or self.method
        pos = torch.arange(rows * s, device=device, dtype=torch.float64) / s  # output row in input-row units
        pos = pos.clamp(max=rows - 1)  # edge replicate above the last measured row
        base = pos.floor()
        t = pos - base
        base = base.long()
        if method == "nearest":  # ties (t == 0.5) go to the lower row
            idx, w = (base + (t > 0.5).long())[None], torch.ones_like(t)[None]
        elif method == "bilinear":
            idx, w = torch.stack([base, base + 1]), torch.stack([1 - t, t])
        else:
            idx, w = base + torch.arange(-1, 3, device=device)[:, None], _cubic_weights(t)
        return idx.clamp(0, rows - 1), w

    def _blend(self, x: Tensor, method: str) -> Tensor:
        idx, w = self.taps(x.shape[-2], x.device, method)
        w = w.to(x.dtype)
        return sum(w[k][:, None] * x.index_select(-2, idx[k]) for k in range(len(idx)))

    def _skip(self, x: Tensor, method: str) -> Tensor:
        """Weighted mean over the non-empty taps; 0 where all taps are empty."""
        idx, w = self.taps(x.shape[-2], x.device, method)
        w = w.to(x.dtype)
        valid = (x > 0).to(x.dtype)
        num = sum(w[k][:, None] * x.index_select(-2, idx[k]) for k in range(len(idx)))  # empty taps add 0
        den = sum(w[k][:, None] * valid.index_select(-2, idx[k]) for k in range(len(idx)))
        full = sum(valid.index_select(-2, idx[k]) for k in range(len(idx))) == len(idx)
        renorm = torch.where(den > 0, num / den.clamp(min=torch.finfo(x.dtype).tiny), torch.zeros_like(num))
        return torch.where(full, num, renorm)  # all taps valid: the plain weighted sum, bit for bit

    def interpolate(self, x: Tensor) -> Tensor:
        """Interpolate ``x (B, C, H, W)`` in its own units (metres or network space) -> ``(B, C, s*H, W)``."""
        if self.holes == "blend":
            out = self._blend(x, self.method)
        elif self.method != "bicubic":
            out = self._skip(x, self.method)
        else:
            idx, _ = self.taps(x.shape[-2], x.device)
            valid = x > 0
            full = torch.stack([valid.index_select(-2, idx[k]) for k in range(len(idx))]).all(0)
            out = torch.where(full, self._blend(x, "bicubic"), self._skip(x, "bilinear"))
        return out.clamp(min=0) if self.method == "bicubic" else out

    def forward(self, x: Tensor) -> Tensor:
        if self.space == "network":
            return self.interpolate(x)
        return to_network(self.interpolate(from_network(x, self.encoding)), self.encoding)

    def extra_repr(self) -> str:
        return (f"method={self.method!r}, upscale={self.upscale}, space={self.space!r}, holes={self.holes!r}, "
                f"encoding={self.encoding!r}")


@register_model
def nearest(**overrides) -> nn.Module:
    """Nearest measured row (ties to the lower row). Overrides: ``upscale`` (4), ``space``, ``holes``,
    ``encoding``."""
    return VerticalInterpolation("nearest", **overrides)


@register_model
def bilinear(**overrides) -> nn.Module:
    """Linear interpolation in metres between the two neighbouring measured rows (empty pixels blended as 0)."""
    return VerticalInterpolation("bilinear", **overrides)


@register_model
def bicubic(**overrides) -> nn.Module:
    """Cubic convolution (Keys, a=-0.5) over four measured rows in metres, clamped at 0."""
    return VerticalInterpolation("bicubic", **overrides)


@register_model
def bilinear_skip(**overrides) -> nn.Module:
    """Linear interpolation in metres that skips empty neighbours: the strongest baseline on real KITTI scans."""
    return VerticalInterpolation("bilinear", **{"holes": "skip", **overrides})
