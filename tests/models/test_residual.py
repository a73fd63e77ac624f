"""Residual learning (``residual=`` on every learned family): the zero-initialised model is the interpolation bit
for bit, the paper-exact models are untouched, gradients reach every parameter, MC dropout, checkpoints and the
Upsampler carry the setting."""
import numpy as np
import pytest
import torch

from flashsr.infer import Upsampler
from flashsr.models import create_model
from flashsr.models.mc_dropout import mc_predict
from flashsr.models.residual import Residual
from flashsr.projection import to_network
from flashsr.models.factory import load_model, save_weights

FAMILIES = ["tulip_tiny", "flash_tiny", "flash_fa_only", "lidarsr_tiny", "swinir_range_tiny", "tulip_small",
            "flash_small"]
SHAPE = {"lidarsr_tiny": (2, 1, 16, 64), "swinir_range_tiny": (2, 1, 16, 64)}


def _x(name, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = to_network(torch.rand(SHAPE.get(name, (2, 1, 16, 256)), generator=g) * 60 + 2)
    x[torch.rand(x.shape, generator=g) < 0.15] = 0  # empty pixels, as in real scans
    return x


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("base", ["bilinear_skip", "bilinear", "bicubic"])
def test_zero_init_reproduces_the_interpolation_bit_for_bit(name, base):
    torch.manual_seed(0)
    model = create_model(name, residual=base).eval()
    x = _x(name)
    with torch.no_grad():
        assert torch.equal(model(x), create_model(base)(x))
        default = create_model(name, residual=base, residual_init="default").eval()
        assert not torch.equal(default(x), create_model(base)(x))


@pytest.mark.parametrize("name", ["tulip", "flash", "lidarsr", "swinir_range", "tulip_tiny", "flash_small"])
def test_residual_adds_no_parameters_and_keeps_the_default_model(name):
    plain, res = create_model(name), create_model(name, residual="bilinear_skip")
    assert not isinstance(plain, Residual) and isinstance(res, Residual)
    assert sum(p.numel() for p in res.parameters()) == sum(p.numel() for p in plain.parameters())
    assert sorted(res.state_dict()) == sorted(f"net.{k}" for k in plain.state_dict())


@pytest.mark.parametrize("name", ["tulip_tiny", "flash_tiny", "lidarsr_tiny", "swinir_range_tiny"])
def test_gradients_reach_the_whole_network_after_one_step(name):
    torch.manual_seed(0)
    no_drop_path = {"drop_path_rate": 0.0} if name[:5] in ("tulip", "flash") else {}  # a dropped block: no grad
    model = create_model(name, residual="bilinear_skip", **no_drop_path).train()
    x, target = _x(name), _x(name, seed=1).repeat_interleave(4, dim=2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):  # step 1 moves the zeroed output layer; from step 2 on every layer gets a gradient
        opt.zero_grad()
        (model(x) - target).abs().mean().backward()
        opt.step()
    assert all(p.grad is not None for p in model.parameters())
    flat = [n for n, p in model.named_parameters() if not p.grad.abs().sum() > 0]
    # a few small tensors may see a zero gradient on this input (a ReLU that is off); a stuck start zeroes all
    assert len(flat) <= 0.05 * len(list(model.parameters())), f"no gradient: {flat}"


def test_lidarsr_drops_its_final_relu_so_corrections_can_be_negative():
    model = create_model("lidarsr_tiny", residual="bilinear_skip")
    assert not any(isinstance(m, torch.nn.ReLU) for m in model.net.out)
    assert isinstance(create_model("lidarsr_tiny").out[1], torch.nn.ReLU)


def test_bad_residual_arguments():
    with pytest.raises(ValueError, match="interpolation"):
        create_model("tulip_tiny", residual="flash_tiny")
    with pytest.raises(ValueError, match="learned"):
        create_model("bilinear", residual="bilinear")
    with pytest.raises(ValueError, match="residual_init"):
        create_model("tulip_tiny", residual="bilinear", residual_init="ones")


@pytest.mark.parametrize("name", ["tulip_tiny", "lidarsr_tiny"])
def test_mc_dropout_runs_the_front_and_the_base_once(name):
    torch.manual_seed(0)
    model = create_model(name, residual="bilinear_skip", residual_init="default", dropout=0.3)
    x = _x(name)
    calls = []
    model.base.register_forward_hook(lambda m, args, out: calls.append(args[0].shape[0]))
    mean, std = mc_predict(model, x, samples=5, batch=2, seed=7)
    assert calls == [2] and (std > 0).any() and torch.isfinite(mean).all()


def test_checkpoint_and_upsampler_carry_the_residual_and_encoding(tmp_path):
    model = create_model("tulip_tiny", residual="bilinear_skip", encoding="linear")
    meta = {"model": "tulip_tiny", "model_kwargs": {"residual": "bilinear_skip", "encoding": "linear"},
            "sensor": {"name": "kitti-tulip"}, "factor": 4, "range_window": [2.0, 80.0], "encoding": "linear"}
    from flashsr.sensors import get_sensor

    meta["sensor"] = get_sensor("kitti-tulip").to_dict()
    save_weights(tmp_path / "r.safetensors", model, meta)
    loaded, _ = load_model(tmp_path / "r.safetensors")
    assert isinstance(loaded, Residual) and loaded.base.encoding == "linear"
    up = Upsampler.load(tmp_path / "r.safetensors")
    low = np.random.default_rng(0).uniform(3, 50, (16, 1024)).astype(np.float32)
    skip = Upsampler(create_model("bilinear_skip", encoding="linear"), encoding="linear")
    np.testing.assert_array_equal(up.upsample_image(low), skip.upsample_image(low))  # untrained = the base


def test_training_config_passes_the_data_encoding_to_the_base():
    from flashsr.train.config import ConfigError, load_config

    cfg = load_config("tulip_tiny_sim", ["model.kwargs.residual=bilinear_skip", "data.encoding=linear",
                                         "train.loss=l1_m"])
    assert cfg.model.kwargs["encoding"] == "linear"
    with pytest.raises(ConfigError, match="encoding"):
        load_config("tulip_tiny_sim", ["model.kwargs.residual=bilinear_skip", "model.kwargs.encoding=linear"])


def _slow_mask(x_m: np.ndarray, s: int, jump: float) -> np.ndarray:
    """Loop version of correction_mask for one (h, W) image."""
    h, w = x_m.shape
    out = np.zeros((h * s, w), bool)
    for i in range(h):
        for j in range(1, s):
            for c in range(w):
                if i == h - 1:
                    out[i * s + j, c] = True
                    continue
                a, b = x_m[i, c], x_m[i + 1, c]
                out[i * s + j, c] = a <= 0 or b <= 0 or abs(a - b) / min(a, b) > jump
    return out


def test_gate_mask_and_gated_model_keep_smooth_pixels_exact():
    from flashsr.models.residual import correction_mask
    from flashsr.projection import from_network

    x = _x("tulip_tiny")
    metres = from_network(x)
    mask = correction_mask(metres, 4, 0.1)
    np.testing.assert_array_equal(mask[1, 0].numpy(), _slow_mask(metres[1, 0].double().numpy(), 4, 0.1))
    torch.manual_seed(0)
    model = create_model("tulip_tiny", residual="bilinear_skip", residual_init="default", residual_gate=0.1).eval()
    with torch.no_grad():
        y, base = model(x), create_model("bilinear_skip")(x)
    assert torch.equal(y[~mask], base[~mask]) and not torch.equal(y[mask], base[mask])


def test_under_bf16_autocast_the_base_gate_and_clamp_stay_float32():
    """Reduced precision touches only the network's correction: the interpolation, the gate and the clamp run in
    float32, so every gated pixel is what the float32 model gives, bit for bit, and the output is float32."""
    from flashsr.models.residual import correction_mask
    from flashsr.projection import from_network

    x = _x("flash_tiny")
    torch.manual_seed(0)
    model = create_model("flash_tiny", residual="bilinear_skip", residual_init="default", residual_gate=0.1,
                         residual_clamp=True).eval()
    with torch.no_grad():
        full = model(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = model(x)
    mask = correction_mask(from_network(x), 4, 0.1)
    assert y.dtype == torch.float32
    assert torch.equal(y[~mask], full[~mask]) and not torch.equal(y[mask], full[mask])
