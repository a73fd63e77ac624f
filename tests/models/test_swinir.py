"""SwinIR for range images: SwinIR-M parameter count, shapes, padding, vertical pixel shuffle, MC-dropout switch."""
import pytest
import torch
from torch import nn

from flashsr.models import create_model
from flashsr.models.mc_dropout import dropout_layers
from flashsr.models.swinir import vertical_pixel_shuffle

SWINIR_M_PARAMS = 11_748_093  # swinir_range (embed 180, 6x6 blocks, window 8, upsampler width 64), measured


def _count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_full_config():
    model = create_model("swinir_range")
    assert _count(model) == SWINIR_M_PARAMS
    assert len(model.layers) == 6 and all(len(g.blocks) == 6 for g in model.layers)
    block = model.layers[0].blocks[1]
    assert block.attn.window_size == (8, 8) and block.shift_size == (4, 4) and block.attn.num_heads == 6
    assert block.mlp.fc1.out_features == 360
    assert not dropout_layers(model)  # dropout=0 by default: SwinIR unchanged


def test_tiny_is_small():
    assert _count(create_model("swinir_range_tiny")) < 1_000_000


@pytest.mark.parametrize("rows,width", [(16, 512), (16, 1024), (32, 512), (8, 512), (12, 500)])
def test_shapes(rows, width):
    """Heights/widths off the window grid (12x500) are padded (reflect rows, circular columns) and cropped."""
    model = create_model("swinir_range_tiny").eval()
    with torch.no_grad():
        y = model(torch.rand(2, 1, rows, width))
    assert y.shape == (2, 1, 4 * rows, width)
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("upscale", [2, 8])
def test_other_upscales(upscale):
    model = create_model("swinir_range_tiny", upscale=upscale).eval()
    with torch.no_grad():
        assert model(torch.rand(1, 1, 16, 64)).shape == (1, 1, 16 * upscale, 64)


def test_vertical_pixel_shuffle_order():
    x = torch.arange(2 * 3 * 4 * 2 * 5.0).view(2, 3 * 4, 2, 5)
    y = vertical_pixel_shuffle(x, 4)
    assert y.shape == (2, 3, 8, 5)
    for c in range(3):
        for h in range(2):
            for i in range(4):
                assert torch.equal(y[:, c, h * 4 + i], x[:, c * 4 + i, h])


def test_dropout_override_keeps_params():
    base = create_model("swinir_range_tiny")
    mc = create_model("swinir_range_tiny", dropout=0.2)
    assert _count(mc) == _count(base)
    assert [m.p for m in dropout_layers(mc)] == pytest.approx([0.2])  # before the upsampler (1 group: none in it)
    full = create_model("swinir_range", dropout=0.2)  # SwinIR-M: inputs of groups 3-5, then before the upsampler
    assert [n for n, m in full.named_modules() if m in dropout_layers(full)] == [
        "group_drops.0", "group_drops.1", "group_drops.2", "head_drop"]
    overrides = dict(embed_dim=16, depths=(2,), num_heads=(4,), window_size=4, mlp_ratio=1.0, drop_path_rate=0.0,
                     drop_rate=0.1, attn_drop_rate=0.1)
    model = create_model("swinir_range_tiny", **overrides)
    assert model.layers[0].blocks[1].shift_size == (2, 2) and model.layers[0].blocks[0].mlp.fc1.out_features == 16
    assert model(torch.rand(1, 1, 8, 32)).shape == (1, 1, 32, 32)
