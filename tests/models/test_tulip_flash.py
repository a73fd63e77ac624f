"""TULIP / FLASH models: sizes, shapes, fidelity details (eps, init, drop path), switches, dropout, backends."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from flashsr.models import create_model, list_models
from flashsr.models.flash import FrequencyAwareAttention, MultiScaleFusion
from flashsr.models.layers import DropPath, PatchExpanding, PatchUnmerging
from flashsr.models.swin_unet import ConcatSkip

ALL = ["tulip", "tulip_tiny", "flash", "flash_msf_only", "flash_fa_only", "flash_none", "flash_tiny"]


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def randomise_norms(model: nn.Module, seed: int = 0) -> nn.Module:
    """Random LayerNorm affine params, so FA's channel mean is not ~0 as at init."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.copy_(1 + 0.3 * torch.randn(m.weight.shape, generator=g))
                m.bias.copy_(0.3 * torch.randn(m.bias.shape, generator=g))
    return model


def test_registered():
    assert set(ALL) <= set(list_models())


@pytest.mark.parametrize("name,count", [("tulip", 27_149_076), ("flash", 34_363_341)])
def test_official_parameter_counts(name, count):
    assert n_params(create_model(name)) == count


@pytest.mark.parametrize("name", ["tulip_tiny", "flash_tiny"])
def test_tiny_models_are_small(name):
    assert n_params(create_model(name)) < 500_000


def test_ablation_switches():
    def kinds(model):
        return {type(m) for m in model.modules()}

    full, msf_only, fa_only, none = (create_model(n) for n in ("flash", "flash_msf_only", "flash_fa_only", "flash_none"))
    assert {FrequencyAwareAttention, MultiScaleFusion, PatchExpanding} <= kinds(full)
    assert MultiScaleFusion in kinds(msf_only) and FrequencyAwareAttention not in kinds(msf_only)
    assert FrequencyAwareAttention in kinds(fa_only) and ConcatSkip in kinds(fa_only)
    assert not {FrequencyAwareAttention, MultiScaleFusion} & kinds(none) and PatchExpanding in kinds(none)
    assert n_params(create_model("flash", fa=False, msf=False)) == n_params(none)
    assert PatchUnmerging in kinds(create_model("tulip_tiny"))
    # FA adds 3 scalars per block (alpha, gate weight, gate bias): 14 blocks
    assert n_params(full) - n_params(msf_only) == 14 * 3


@pytest.mark.parametrize("name,eps", [("tulip", 1e-6), ("flash", 1e-5)])
def test_layernorm_eps_and_init(name, eps):
    model = create_model(name)
    norms = [m for m in model.modules() if isinstance(m, nn.LayerNorm)]
    assert norms and all(m.eps == eps for m in norms)
    assert all(torch.all(m.weight == 1) and torch.all(m.bias == 0) for m in norms)
    linears = [m for m in model.modules() if isinstance(m, nn.Linear)]
    w = torch.cat([m.weight.flatten() for m in linears])
    assert abs(w.std().item() - 0.02) < 0.002 and w.abs().max() <= 2.0  # trunc normal(0, 0.02) cut at +-2
    assert all(m.bias is None or torch.all(m.bias == 0) for m in linears)
    alphas = [m.alpha.item() for m in model.modules() if isinstance(m, FrequencyAwareAttention)]
    assert alphas == ([pytest.approx(0.1)] * 14 if name == "flash" else [])


def test_drop_path_schedule():
    model = create_model("tulip")
    enc = [b.drop_path.p for layer in model.encoder_layers for b in layer.blocks]
    assert enc == pytest.approx(torch.linspace(0, 0.1, 8).tolist())
    dec = [[b.drop_path.p for b in layer.blocks] for layer in model.decoder_layers]
    assert dec == [pytest.approx(enc[4:6]), pytest.approx(enc[2:4]), pytest.approx(enc[0:2])]
    assert all(m.p == 0 for m in model.modules() if isinstance(m, nn.Dropout))  # official: no dropout


@pytest.mark.parametrize("name", ["tulip_tiny", "flash_tiny"])
@pytest.mark.parametrize("H,W", [(16, 1024), (16, 512), (16, 2048), (32, 1024), (8, 512)])
def test_shapes_for_heights_and_widths(name, H, W):
    model = create_model(name).eval()
    with torch.no_grad():
        y = model(torch.randn(2, 1, H, W))
    assert y.shape == (2, 1, 4 * H, W) and torch.isfinite(y).all()


@pytest.mark.parametrize("upscale", [2, 4, 8])
def test_upscale_factors(upscale):
    model = create_model("flash_tiny", upscale=upscale).eval()
    with torch.no_grad():
        assert model(torch.randn(1, 1, 16, 512)).shape == (1, 1, 16 * upscale, 512)
    assert create_model("tulip_tiny", img_size=(32, 1024), target_img_size=(128, 1024)).config.upscale == 4


def test_full_models_run_on_other_sizes():
    for name in ("tulip", "flash"):
        model = create_model(name).eval()
        with torch.no_grad():
            assert model(torch.randn(1, 1, 32, 512)).shape == (1, 1, 128, 512)
            assert model(torch.randn(1, 1, 8, 256)).shape == (1, 1, 32, 256)


def test_bad_sizes_raise_clear_errors():
    model = create_model("tulip_tiny")
    for shape in [(1, 1, 16, 1000), (1, 1, 12, 1024), (1, 2, 16, 1024), (1, 16, 1024)]:
        with pytest.raises(ValueError):
            model(torch.randn(*shape))
    with pytest.raises(ValueError, match="columns divisible by"):
        create_model("tulip", img_size=(16, 1000))
    with pytest.raises(TypeError, match="unknown model argument"):
        create_model("flash", embed_dims=96)
    with pytest.raises(ValueError, match="fft_backend"):
        create_model("flash_tiny", fft_backend="numpy")


@pytest.mark.parametrize("name", ["tulip_tiny", "flash_tiny"])
def test_mc_dropout_really_samples(name):
    torch.manual_seed(0)
    base = create_model(name).eval()
    mc = create_model(name, dropout=0.2).eval()
    assert n_params(mc) == n_params(base)
    mc.load_state_dict(base.state_dict())
    x = torch.randn(1, 1, 16, 512)
    with torch.no_grad():
        assert torch.equal(mc(x), base(x))  # dropout only acts when switched on
        drops = [m for m in mc.modules() if isinstance(m, nn.Dropout) and m.p > 0]
        assert drops and all(not isinstance(m, DropPath) for m in drops)
        # decoder only (the encoder runs once per frame under MC sampling): each decoder stage input + the head
        assert [n for n, m in mc.named_modules() if m in drops] == ["decoder_drops.0", "decoder_drops.1", "head_drop"]
        for m in drops:
            m.train()
        a, b = mc(x), mc(x)
    assert not torch.allclose(a, b)
    assert (a - base(x)).abs().mean() < base(x).abs().mean()  # perturbation, not garbage


def test_fft_backends_agree_on_flash():
    torch.manual_seed(0)
    ref = randomise_norms(create_model("flash_tiny")).eval()
    mm = create_model("flash_tiny", fft_backend="matmul").eval()
    mm.load_state_dict(ref.state_dict())
    x = torch.randn(1, 1, 16, 512)
    with torch.no_grad():
        torch.testing.assert_close(mm(x), ref(x), atol=1e-5, rtol=1e-5)


def test_training_step_and_bf16_autocast():
    torch.manual_seed(0)
    model = randomise_norms(create_model("flash_tiny", drop_rate=0.1, attn_drop_rate=0.1, dropout=0.1)).train()
    x, y = torch.randn(2, 1, 16, 256), torch.randn(2, 1, 64, 256)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = (model(x).float() - y).abs().mean()
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    with torch.no_grad():
        model.eval()
        before = model(x)
        for p in model.parameters():  # weights change after eval inference: cached biases must follow
            p.add_(0.01 * torch.randn_like(p))
        after = model(x)
        fresh = create_model("flash_tiny").eval()
        fresh.load_state_dict(model.state_dict())
        assert not torch.allclose(before, after)
        torch.testing.assert_close(after, fresh(x))


@pytest.mark.slow
def test_torch_compile_matches_eager():
    torch.manual_seed(0)
    model = randomise_norms(create_model("flash_tiny")).eval()
    x = torch.randn(1, 1, 16, 256)
    compiled = torch.compile(model)
    with torch.no_grad():
        torch.testing.assert_close(compiled(x), model(x), atol=1e-5, rtol=1e-5)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning", "ignore::DeprecationWarning")
def test_onnx_export_with_matmul_fft(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    torch.manual_seed(0)
    model = randomise_norms(create_model("flash_tiny", fft_backend="matmul")).eval()
    x = torch.randn(1, 1, 16, 256)
    path = tmp_path / "flash_tiny.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["x"])
    (out,) = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})
    with torch.no_grad():
        torch.testing.assert_close(torch.from_numpy(out), model(x), atol=1e-4, rtol=1e-4)
