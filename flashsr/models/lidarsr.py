"""LiDAR-SR (Shan et al. 2020): a CNN U-Net for vertical range-image super-resolution (SPEC 3.3).

``(B, 1, H, W) -> (B, 1, upscale*H, W)``. ``log2(upscale)`` transposed convs (3x3, stride (2, 1), ``base``
filters, BN, ReLU) first bring the image to full height; a U-Net with ``levels`` average-pool stages (widths
``base * 2**k``; the paper: base 64, levels 4, i.e. 64/128/256/512 and a 1024 bottleneck) then refines it, and a
1x1 conv + ReLU gives the range. Every pooling step is followed by ``Dropout(dropout)``, every decoder concat too
(paper: 0.25); they are :class:`~flashsr.models.layers.Dropout` modules (an ``nn.Dropout``), off in ``eval()``
and switched on alone by ``flashsr.models.mc_dropout.mc_predict``, which runs the part before the first dropout
once per frame (:meth:`LiDARSR.forward_features`). Convs use zero padding, as in the paper. Activations after
the head are kept channels-last (oneDNN convs with few channels run 2-4x faster so on CPU); weights stay
contiguous.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from flashsr.models.layers import Dropout
from flashsr.models.registry import register_model


def conv_block(c_in: int, c_out: int) -> nn.Sequential:
    """2 x (Conv3x3 + BN + ReLU); keeps H, W."""
    layers: list[nn.Module] = []
    for c in (c_in, c_out):
        layers += [nn.Conv2d(c, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class LiDARSR(nn.Module):
    """LiDAR-SR U-Net. ``H*upscale`` and ``W`` must be divisible by ``2**levels``.

    Args:
        upscale: vertical factor, a power of two (2, 4, 8).
        base: filters of the head and the first U-Net level; level k has ``base * 2**k``.
        levels: number of 2x2 average-pool stages (the last one leads to the bottleneck).
        dropout: rate of every dropout (after each pool and each decoder concat).
    """

    learned = True

    def __init__(self, upscale: int = 4, base: int = 64, levels: int = 4, dropout: float = 0.25) -> None:
        super().__init__()
        if upscale < 2 or upscale & (upscale - 1):
            raise ValueError(f"upscale must be a power of two >= 2, got {upscale}")
        self.upscale, self.levels = upscale, levels
        head: list[nn.Module] = []
        for i in range(upscale.bit_length() - 1):
            head += [
                nn.ConvTranspose2d(1 if i == 0 else base, base, 3, stride=(2, 1), padding=1, output_padding=(1, 0)),
                nn.BatchNorm2d(base),
                nn.ReLU(inplace=True),
            ]
        self.head = nn.Sequential(*head)
        widths = [base * 2**k for k in range(levels + 1)]
        self.enc0 = conv_block(base, widths[0])
        self.down = nn.ModuleList(
            nn.Sequential(nn.AvgPool2d(2), Dropout(dropout), conv_block(widths[k], widths[k + 1]))
            for k in range(levels)
        )
        self.up = nn.ModuleList(nn.ConvTranspose2d(widths[k + 1], widths[k], 2, stride=2) for k in range(levels))
        self.dec = nn.ModuleList(
            nn.Sequential(Dropout(dropout), conv_block(2 * widths[k], widths[k])) for k in range(levels)
        )
        self.out = nn.Sequential(nn.Conv2d(widths[0], 1, 1), nn.ReLU())

    def prepare_residual(self) -> None:
        """Residual mode (:mod:`flashsr.models.residual`): drop the final ReLU, which would clip corrections."""
        self.out[1] = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        """``x``: ``(B, 1, H, W)`` network-space ranges -> ``(B, 1, upscale*H, W)``."""
        return self.forward_head(*self.forward_features(x))

    def forward_features(self, x: Tensor) -> tuple[Tensor]:
        """The part before the first dropout (transposed convs, first conv block): ``((B, base, upscale*H, W),)``."""
        m = 2**self.levels
        if x.ndim != 4 or x.shape[1] != 1 or (x.shape[2] * self.upscale) % m or x.shape[3] % m:
            raise ValueError(
                f"LiDAR-SR needs (B, 1, H, W) with H*{self.upscale} and W divisible by {m}, got {tuple(x.shape)}"
            )
        return (self.enc0(self.head(x).contiguous(memory_format=torch.channels_last)),)

    def forward_head(self, top: Tensor) -> Tensor:
        """The rest of the U-Net, from :meth:`forward_features`' output to ``(B, 1, upscale*H, W)``."""
        skips = [top]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips.pop()
        for k in reversed(range(self.levels)):
            y = self.dec[k](torch.cat([self.up[k](y), skips[k]], dim=1))
        return self.out(y)


@register_model
def lidarsr(**overrides) -> nn.Module:
    """Paper configuration: base 64, 4 levels (64-1024 filters), dropout 0.25, upscale 4."""
    return LiDARSR(**overrides)


@register_model
def lidarsr_tiny(**overrides) -> nn.Module:
    """Small CPU/CI variant: base 8, 3 levels (8-64 filters), dropout 0.25."""
    return LiDARSR(**{"base": 8, "levels": 3, **overrides})
