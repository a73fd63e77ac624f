"""Interpolation baselines: measured rows exact, shapes, edge handling, bilinear against a slow numpy reference,
the metre space and the hole-skipping variant against slow references.

The arithmetic tests run in ``space="network"`` (values interpolated as given); the metre-space tests check the
conversion around the same arithmetic."""
import numpy as np
import pytest
import torch

from flashsr.models import create_model
from flashsr.projection import from_network, to_network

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
    model = create_model(method, upscale=upscale, space="network")
    assert model.learned is False and sum(p.numel() for p in model.parameters()) == 0
    x = _lowres()
    y = model(x)
    assert y.shape == (2, 1, 16 * upscale, 32) and y.dtype == x.dtype
    assert torch.equal(y[:, :, ::upscale], x)
    assert (y >= 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_rows_above_last_measured_repeat_it(method):
    x = _lowres()
    y = create_model(method, space="network")(x)
    for j in range(61, 64):
        assert torch.equal(y[:, :, j], x[:, :, -1])


@pytest.mark.parametrize("upscale", [2, 4, 8])
def test_bilinear_matches_numpy_reference(upscale):
    x = _lowres(h=8, w=16, seed=1)
    y = create_model("bilinear", upscale=upscale, space="network")(x.double())
    np.testing.assert_allclose(y.numpy(), _bilinear_reference(x.double().numpy(), upscale), rtol=0, atol=1e-12)


def test_nearest_and_bicubic_values():
    x = torch.tensor([0.0, 1.0, 3.0, 2.0]).view(1, 1, 4, 1)
    near = create_model("nearest", space="network")(x).flatten().tolist()
    assert near[:8] == [0, 0, 0, 1, 1, 1, 1, 3]  # tie (row 2, half-way) goes to the lower row
    cubic = create_model("bicubic", space="network")(x).flatten()
    # half-way between rows 1 and 2: Keys weights (a=-0.5) -1/16, 9/16, 9/16, -1/16 on rows 0..3
    assert cubic[6].item() == pytest.approx((-0 + 9 * 1 + 9 * 3 - 2) / 16)
    # a linear ramp is reproduced wherever no tap is clamped (bilinear: everywhere below the last row)
    ramp = torch.arange(8.0).view(1, 1, 8, 1)
    rows = {"bilinear": slice(0, 29), "bicubic": slice(4, 25)}
    for method, r in rows.items():
        y = create_model(method, space="network")(ramp).flatten()
        np.testing.assert_allclose(y[r].numpy(), np.arange(29)[r] / 4, atol=1e-6)


def test_unknown_override_and_bad_upscale():
    with pytest.raises(TypeError):
        create_model("bilinear", dropout=0.1)
    with pytest.raises(ValueError):
        create_model("nearest", upscale=0)
    with pytest.raises(ValueError, match="space"):
        create_model("bilinear", space="inches")
    with pytest.raises(ValueError, match="holes"):
        create_model("bilinear", holes="fill")


@pytest.mark.parametrize("encoding", ["log", "linear"])
@pytest.mark.parametrize("method", METHODS)
def test_metre_space_is_network_interpolation_of_metres(method, encoding):
    x = _lowres(seed=3)
    y = create_model(method, encoding=encoding)(x)
    plain = create_model(method, space="network")
    assert torch.equal(y, to_network(plain(from_network(x, encoding)), encoding))
    np.testing.assert_allclose(y[:, :, ::4].numpy(), x.numpy(), rtol=1e-5, atol=1e-6)  # measured rows kept


def test_metre_space_reproduces_a_metre_ramp():
    metres = torch.linspace(5.0, 40.0, 16).view(1, 1, 16, 1)
    y = from_network(create_model("bilinear")(to_network(metres)))
    np.testing.assert_allclose(y[0, 0, :61, 0].numpy(), np.linspace(5.0, 40.0, 61), rtol=1e-5)
    log_space = from_network(create_model("bilinear", space="network")(to_network(metres)))
    assert (log_space[0, 0, 1:60:4, 0] < y[0, 0, 1:60:4, 0] - 1e-3).all()  # log1p is concave: a blend undershoots


def _skip_reference(x: np.ndarray, s: int) -> np.ndarray:
    """Loop version of holes="skip" bilinear: mean of the valid neighbours weighted by the linear weights."""
    b, c, h, w = x.shape
    out = np.zeros((b, c, s * h, w))
    for j in range(s * h):
        p = min(j / s, h - 1)
        lo = int(np.floor(p))
        hi, t = min(lo + 1, h - 1), p - lo
        for i in np.ndindex(b, c, w):
            a, z = x[i[0], i[1], lo, i[2]], x[i[0], i[1], hi, i[2]]
            wa, wz = (1 - t) * (a > 0), t * (z > 0)
            out[i[0], i[1], j, i[2]] = (wa * a + wz * z) / (wa + wz) if wa + wz > 0 else 0.0
    return out


def test_skip_matches_slow_reference_and_keeps_full_pixels():
    x = _lowres(h=8, w=12, seed=4).double()
    x[x < 0.4] = 0  # many holes
    y = create_model("bilinear_skip", space="network")(x)
    np.testing.assert_allclose(y.numpy(), _skip_reference(x.numpy(), 4), rtol=0, atol=1e-12)
    blend = create_model("bilinear", space="network")(x)
    both = (x[:, :, :-1] > 0) & (x[:, :, 1:] > 0)  # rows 4i+1..4i+3 lie between measured rows i and i+1
    for k in (1, 2, 3):
        assert torch.equal(y[:, :, k:28:4][both], blend[:, :, k:28:4][both])  # no hole: the plain blend exactly


def test_bicubic_skip_falls_back_to_linear_skip_near_holes():
    x = _lowres(h=8, w=12, seed=5) + 0.2  # no holes but these:
    x[:, :, 3, :6] = 0
    cubic = create_model("bicubic", space="network", holes="skip")(x)
    linear = create_model("bilinear_skip", space="network")(x)
    plain = create_model("bicubic", space="network")(x)
    # rows between measured rows 2 and 3 (taps 1-4) have a hole in columns < 6: linear there, cubic elsewhere
    assert torch.equal(cubic[:, :, 9:12, :6], linear[:, :, 9:12, :6])
    assert torch.equal(cubic[:, :, 9:12, 6:], plain[:, :, 9:12, 6:])
    assert (cubic >= 0).all()


def test_baselines_are_exactly_the_parameter_free_models():
    """Upsampler.load and residual= decide by name (BASELINES) instead of building every model."""
    from flashsr.models import is_learned, list_models
    from flashsr.models.interpolate import BASELINES

    assert set(BASELINES) == {n for n in list_models() if not is_learned(create_model(n))}
