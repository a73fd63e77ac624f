"""Interpolation baselines: measured rows exact, shapes, edge handling, bilinear against a slow numpy reference."""
import numpy as np
import pytest
import torch

from flashsr.models import create_model

METHODS = ["nearest", "bilinear", "bicubic"]


def _lowres(b=2, h=16, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 1, h, w, generator=g)
    x[x < 0.1] = 0  # some empty pixels
    return x


def _bilinear_reference(x: np.ndarray, s: int) -> np.ndarray:
    """Obvious loop version: output row j sits at j/s input rows; clamp at the last row; mix the two neighbours."""
    b, c, h, w = x.shape
    out = np.zeros((b, c, s * h, w))
    for j in range(s * h):
        p = min(j / s, h - 1)
        lo = int(np.floor(p))
        hi = min(lo + 1, h - 1)
        t = p - lo
        out[:, :, j, :] = (1 - t) * x[:, :, lo, :] + t * x[:, :, hi, :]
    return out


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("upscale", [2, 4, 8])
def test_shape_and_measured_rows_exact(method, upscale):
    model = create_model(method, upscale=upscale)
    assert model.learned is False and sum(p.numel() for p in model.parameters()) == 0
    x = _lowres()
    y = model(x)
    assert y.shape == (2, 1, 16 * upscale, 32) and y.dtype == x.dtype
    assert torch.equal(y[:, :, ::upscale], x)
    assert (y >= 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_rows_above_last_measured_repeat_it(method):
    x = _lowres()
    y = create_model(method)(x)
    for j in range(61, 64):
        assert torch.equal(y[:, :, j], x[:, :, -1])


@pytest.mark.parametrize("upscale", [2, 4, 8])
def test_bilinear_matches_numpy_reference(upscale):
    x = _lowres(h=8, w=16, seed=1)
    y = create_model("bilinear", upscale=upscale)(x.double())
    np.testing.assert_allclose(y.numpy(), _bilinear_reference(x.double().numpy(), upscale), rtol=0, atol=1e-12)


def test_nearest_and_bicubic_values():
    x = torch.tensor([0.0, 1.0, 3.0, 2.0]).view(1, 1, 4, 1)
    near = create_model("nearest")(x).flatten().tolist()
    assert near[:8] == [0, 0, 0, 1, 1, 1, 1, 3]  # tie (row 2, half-way) goes to the lower row
    cubic = create_model("bicubic")(x).flatten()
    # half-way between rows 1 and 2: Keys weights (a=-0.5) -1/16, 9/16, 9/16, -1/16 on rows 0..3
    assert cubic[6].item() == pytest.approx((-0 + 9 * 1 + 9 * 3 - 2) / 16)
    # a linear ramp is reproduced wherever no tap is clamped (bilinear: everywhere below the last row)
    ramp = torch.arange(8.0).view(1, 1, 8, 1)
    rows = {"bilinear": slice(0, 29), "bicubic": slice(4, 25)}
    for method, r in rows.items():
        y = create_model(method)(ramp).flatten()
        np.testing.assert_allclose(y[r].numpy(), np.arange(29)[r] / 4, atol=1e-6)


def test_unknown_override_and_bad_upscale():
    with pytest.raises(TypeError):
        create_model("bilinear", dropout=0.1)
    with pytest.raises(ValueError):
        create_model("nearest", upscale=0)
