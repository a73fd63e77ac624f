"""LiDAR-SR U-Net: paper layout, shapes for upscale 2/4/8 and heights 8/16/32, input validation."""
import pytest
import torch
from torch import nn

from flashsr.models import create_model

PAPER_PARAMS = 31_110_593  # lidarsr (base 64, levels 4, upscale 4), measured


def _count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_paper_config_layout():
    model = create_model("lidarsr")
    assert _count(model) == PAPER_PARAMS
    heads = [m for m in model.head if isinstance(m, nn.ConvTranspose2d)]
    assert [(m.out_channels, m.kernel_size, m.stride) for m in heads] == [(64, (3, 3), (2, 1))] * 2
    assert model.down[-1][-1][0].out_channels == 1024  # bottleneck
    drops = [m for m in model.modules() if isinstance(m, nn.Dropout)]
    assert len(drops) == 8 and all(m.p == 0.25 for m in drops)
    assert isinstance(model.out[-1], nn.ReLU)


def test_tiny_is_small():
    assert _count(create_model("lidarsr_tiny")) < 1_000_000


@pytest.mark.parametrize("upscale", [2, 4, 8])
@pytest.mark.parametrize("rows", [8, 16, 32])
def test_shapes(upscale, rows):
    model = create_model("lidarsr_tiny", upscale=upscale).eval()
    with torch.no_grad():
        y = model(torch.rand(2, 1, rows, 64))
    assert y.shape == (2, 1, rows * upscale, 64)
    assert (y >= 0).all()


def test_dropout_override_and_errors():
    model = create_model("lidarsr_tiny", dropout=0.1)
    assert {m.p for m in model.modules() if isinstance(m, nn.Dropout)} == {0.1}
    with pytest.raises(ValueError, match="divisible"):
        model(torch.rand(1, 1, 16, 100))
    with pytest.raises(ValueError, match="power of two"):
        create_model("lidarsr_tiny", upscale=3)
