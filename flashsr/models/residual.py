"""Global residual learning (VDSR-style) for every learned family: ``output = base(x) + net(x)``.

``base`` is a parameter-free interpolation baseline (:mod:`flashsr.models.interpolate`), by default
``bilinear_skip``: linear interpolation in metres that skips empty neighbours, the strongest interpolation we
measured on the real KITTI scans. The network then only learns a correction in network space, so on smooth
surfaces (ground, walls), where interpolation is already within centimetres, it need not reproduce the range
itself; on depth edges and empty pixels it can move a pixel to either surface or push it below the 2 m window
(an empty prediction).

``init="zero"`` (default) zeroes the network's last layer, so the untrained model reproduces the interpolation
bit for bit (``base(x) + 0``); ``"default"`` keeps the family's own init. Families whose output layer ends in an
activation that would clip a correction (LiDAR-SR's final ReLU) drop it in residual mode
(``prepare_residual``).

``residual_gate=J`` (optional) lets the network correct only the pixels where interpolation is unreliable: those
between two measured rows whose relative range jump ``|r_a - r_b| / min(r_a, r_b)`` exceeds ``J`` (as
:func:`flashsr.surface.bracket_jump`), or with an empty bracket, and the rows above the last measured one. On
every other pixel (smooth surfaces, and the measured rows themselves) the output is the interpolation exactly,
trained or not, so the model can never be worse than it there. The mask depends on the input only.

``residual_clamp=True`` (optional) keeps every output between its two bracketing measured ranges where both are
valid (in network space, which is monotone in metres): a depth edge then takes one surface, the other or a blend,
never a range beyond both (the large outliers a regression can make), and ground seen at a grazing angle stays
within the chord. The measured rows are the input exactly; rows with an empty bracket are not clamped. With
``residual_clamp="allow_empty"`` an output below the 2 m window edge (:data:`EMPTY_BELOW_M`: an empty pixel, the
network deleting a point where it expects no return) passes the clamp.

Use it through the registry: ``create_model("tulip_tiny", residual="bilinear_skip")`` (kwargs ``residual``,
``residual_init``, ``residual_gate``, ``encoding``; the training config's ``data.encoding`` is passed as
``encoding``). Without
``residual`` a model is the paper-exact one, parameter counts and state-dict keys unchanged; with it the keys
gain a ``net.`` prefix. MC dropout works as for the bare network: :meth:`forward_features` computes the base
once with the network's front half, :meth:`forward_head` adds it to each sampled head.
"""
from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from flashsr.models.interpolate import BASELINES, VerticalInterpolation
from flashsr.models.registry import build_model, is_learned
from flashsr.projection import from_network, to_network

INITS = ("zero", "default")
#: Ranges below this (the FLASH/TULIP 2 m window) are empty pixels (``residual_clamp="allow_empty"``).
EMPTY_BELOW_M = 2.0


def output_layer(net: nn.Module) -> nn.Module:
    """The last registered ``Conv2d``/``Linear`` of ``net``: every family registers its output layer last."""
    layers = [m for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    if not layers:
        raise ValueError(f"{type(net).__name__} has no Conv2d/Linear output layer to zero-initialise")
    return layers[-1]


def _rows(measured: Tensor, gaps: Tensor, above: Tensor, upscale: int) -> Tensor:
    """Per output row of a ``(B, C, h, W)`` input: ``measured`` on the measured rows, the value of their gap
    (``gaps``, ``(B, C, h-1, W)``) on the rows between two measured rows, ``above`` (``(B, C, 1, W)``) on the rows
    after the last measured one -> ``(B, C, upscale*h, W)``."""
    B, C, h, W = measured.shape
    rows = torch.cat([gaps, above], dim=2).unsqueeze(3).expand(B, C, h, upscale - 1, W)
    return torch.cat([measured.unsqueeze(3), rows], dim=3).reshape(B, C, h * upscale, W)


def correction_mask(x_m: Tensor, upscale: int, jump: float) -> Tensor:
    """Where the network may correct: ``(B, C, h, W)`` measured ranges in metres -> ``(B, C, upscale*h, W)``
    bool, True on predicted rows whose bracketing measured rows jump by more than ``jump`` (relative) or have an
    empty one, and on the rows above the last measured row; False on measured rows and smooth gaps."""
    a, b = x_m[:, :, :-1], x_m[:, :, 1:]
    rel = (a - b).abs() / torch.minimum(a, b).clamp(min=1e-6)
    learn = (a <= 0) | (b <= 0) | (rel > jump)  # (B, C, h-1, W): one per gap
    # measured rows: never; above the last measured row (no bracket): always
    return _rows(torch.zeros_like(x_m, dtype=torch.bool), learn, torch.ones_like(learn[:, :, :1]), upscale)


def bracket_bounds(x: Tensor, upscale: int) -> tuple[Tensor, Tensor]:
    """``(lo, hi)``, each ``(B, C, upscale*h, W)``: the smaller and larger of the two measured values around
    each output row of ``x (B, C, h, W)``; ``x`` itself on the measured rows; ``-inf``/``inf`` where a bracket is
    empty (<= 0) or missing (above the last measured row)."""
    a, b = x[:, :, :-1], x[:, :, 1:]
    both = (a > 0) & (b > 0)
    inf = torch.full_like(a, float("inf"))
    lo = torch.where(both, torch.minimum(a, b), -inf)
    hi = torch.where(both, torch.maximum(a, b), inf)
    return _rows(x, lo, -inf[:, :, :1], upscale), _rows(x, hi, inf[:, :, :1], upscale)


class Residual(nn.Module):
    """``(B, 1, h, W) -> (B, 1, upscale*h, W)`` network-space images: ``base(x) + net(x)``.

    Args:
        net: a learned registry model with ``forward_features``/``forward_head``.
        base: the interpolation whose output the network corrects (same ``upscale``).
        init: ``"zero"`` (start as the interpolation exactly) or ``"default"``.
        gate: ``residual_gate`` (module docstring): correct only where the brackets jump by more than this;
            None corrects every pixel.
        clamp: ``residual_clamp`` (module docstring): ``True`` keeps outputs within their bracketing measured
            values, ``"allow_empty"`` also lets empty (< 2 m) outputs through.
    """

    learned = True

    def __init__(self, net: nn.Module, base: VerticalInterpolation,
                 init: Literal["zero", "default"] = "zero", gate: float | None = None,
                 clamp: "bool | str" = False) -> None:
        super().__init__()
        if init not in INITS:
            raise ValueError(f"unknown residual_init {init!r}; use one of {INITS}")
        if gate is not None and not gate >= 0:
            raise ValueError(f"residual_gate must be a relative jump >= 0 or None, got {gate}")
        if clamp not in (False, True, "allow_empty"):
            raise ValueError(f"residual_clamp must be false, true or 'allow_empty', got {clamp!r}")
        self.net, self.base, self.gate = net, base, gate
        self.clamp, self.clamp_empty = bool(clamp), clamp == "allow_empty"
        #: network-space value of the 2 m window edge: outputs below it are empty pixels
        self.empty_below = float(to_network(torch.tensor(EMPTY_BELOW_M), base.encoding))
        if hasattr(net, "prepare_residual"):
            net.prepare_residual()
        if init == "zero":
            layer = output_layer(net)
            nn.init.zeros_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)

    @property
    def upscale(self) -> int:
        return self.base.upscale

    def check_input_size(self, H: int, W: int) -> None:
        if hasattr(self.net, "check_input_size"):
            self.net.check_input_size(H, W)

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_head(*self.forward_features(x))

    def forward_features(self, x: Tensor) -> tuple:
        """``(base(x), mask, bounds, *net.forward_features(x))`` (``mask`` None without a gate, ``bounds`` None
        without the clamp); base, mask and bounds run once per frame under MC dropout too."""
        mask = bounds = None
        if self.gate is not None:
            mask = correction_mask(from_network(x, self.base.encoding), self.upscale, self.gate)
        if self.clamp:
            bounds = torch.stack(bracket_bounds(x, self.upscale))
        return (self.base(x), mask, bounds, *self.net.forward_features(x))

    def forward_head(self, base: Tensor, mask: Tensor | None, bounds: Tensor | None, *features) -> Tensor:
        delta = self.net.forward_head(*features).to(base.dtype)
        out = base + (delta if mask is None else delta * mask.to(base.dtype))
        if bounds is not None:
            kept = torch.minimum(torch.maximum(out, bounds[0].to(base.dtype)), bounds[1].to(base.dtype))
            out = torch.where(out < self.empty_below, out, kept) if self.clamp_empty else kept
        return out


def wrap_residual(net: nn.Module, residual: str, *, init: str = "zero", gate: float | None = None,
                  clamp: "bool | str" = False, encoding: str = "log") -> Residual:
    """``net`` with the registered interpolation ``residual`` (e.g. ``"bilinear_skip"``) as its base."""
    if not is_learned(net):
        raise ValueError("residual= applies to learned models only")
    if residual not in BASELINES:
        raise ValueError(f"residual={residual!r} is not an interpolation baseline ({', '.join(BASELINES)})")
    upscale = getattr(net, "upscale", None) or net.config.upscale
    return Residual(net, build_model(residual, encoding=encoding, upscale=int(upscale)), init, gate, clamp)
