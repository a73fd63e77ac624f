"""Official checkpoints: the manifest key sets map 1:1, loading is strict and safe, and outputs match a literal
transcription of the spec (``reference_official.py``) under the same weights."""
from __future__ import annotations

import argparse
import functools
import warnings

import pytest
import torch

from flashsr.models import create_model, load_official
from flashsr.models.mc_dropout import mc_predict
from flashsr.models.official import (check_state_dict, export_official, official_state_dict, official_to_ours,
                                     ours_to_official)
from reference_official import FORWARD, manifest, synth_state_dict

FAMILIES = ("tulip", "flash")


@functools.lru_cache(maxsize=None)
def synth(family: str, include_unused: bool = True) -> dict[str, torch.Tensor]:
    """Cached synthesised official state dict (tests copy it, never modify it)."""
    return synth_state_dict(family, seed=1, include_unused=include_unused)


@pytest.fixture(scope="module", params=FAMILIES)
def official(request):
    """(family, synthesised official state dict incl. FLASH's unused tensors, model loaded from it)."""
    family = request.param
    sd = synth(family)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = load_official(sd, family)
    return family, sd, model


def load_quiet(sd, family, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_official(sd, family, **kw)


def test_manifest_maps_one_to_one(official):
    family, sd, model = official
    rows = [r for r in manifest(family) if r["status"] != "unused"]
    exported = export_official(model, family)
    assert set(exported) == {r["name"] for r in rows}
    for r in rows:
        assert list(exported[r["name"]].shape) == r["shape"], r["name"]
        assert torch.equal(exported[r["name"]], sd[r["name"]]), r["name"]  # every tensor landed on its module
    assert len(model.state_dict()) == len(rows)
    for k in model.state_dict():
        assert official_to_ours(ours_to_official(k, family), family) == k


def test_flash_drops_exactly_the_90_unused_tensors():
    sd = synth("flash")
    with pytest.warns(UserWarning, match="dropping 90 unused"):
        load_official(sd, "flash")
    unused = sum(r["status"] == "unused" for r in manifest("flash"))
    assert unused == 90
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # without them: no notice
        load_official(synth("flash", False), "flash")


@pytest.mark.parametrize("family", FAMILIES)
def test_strict_loading_fails_loudly(family):
    sd = synth(family, False)
    model = create_model(family)
    name = next(n for n in sd if n.endswith("mlp.fc1.weight"))

    def check(state):
        check_state_dict(model, official_state_dict(state, family), family)

    check(sd)
    with pytest.raises(ValueError, match=r"missing: " + name.replace(".", r"\.")):
        load_quiet({k: v for k, v in sd.items() if k != name}, family)
    with pytest.raises(ValueError, match=r"unexpected: foo\.bar"):
        check({**sd, "foo.bar": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"shape mismatch: " + name.replace(".", r"\.")):
        check({**sd, name: torch.zeros(3, 3)})
    idx = next(n for n in sd if n.endswith("relative_position_index"))
    with pytest.raises(ValueError, match="relative_position_index"):
        check({**sd, idx: sd[idx].flip(0)})
    with pytest.raises(ValueError, match="does not match"):  # another config than the checkpoint's
        load_quiet(sd, family + "_tiny")


@pytest.mark.parametrize("family", FAMILIES)
def test_module_prefix_and_model_key(family):
    sd = synth(family, False)
    wrapped = {"model": {"module." + k: v for k, v in sd.items()}, "epoch": 3}
    model = load_quiet(wrapped, family)
    assert torch.equal(export_official(model, family)["norm_up.weight"], sd["norm_up.weight"])


def test_tulip_legacy_names():
    sd = synth("tulip")
    legacy = dict(sd)
    legacy["head.weight"] = legacy.pop("decoder_pred.weight")
    for leaf in ("weight", "bias"):
        legacy[f"pixel_shuffle_layer.conv_expand.0.{leaf}"] = legacy.pop(f"ps_head.conv_expand.0.{leaf}")
    model = load_official(legacy, "tulip")
    out = export_official(model, "tulip")
    assert torch.equal(out["decoder_pred.weight"], sd["decoder_pred.weight"])
    assert torch.equal(out["ps_head.conv_expand.0.bias"], sd["ps_head.conv_expand.0.bias"])


def test_pth_with_namespace_args_loads_under_weights_only(tmp_path):
    sd = synth("tulip")
    model = create_model("tulip_tiny")
    opt = torch.optim.AdamW(model.parameters())
    ckpt = {"model": sd, "optimizer": opt.state_dict(), "epoch": 599, "scaler": {"scale": 65536.0, "_growth_tracker": 0},
            "args": argparse.Namespace(model="tulip_base", img_size=[16, 1024], lr=5e-4, output_dir="./out")}
    path = tmp_path / "checkpoint-599.pth"
    torch.save(ckpt, path)
    with pytest.raises(Exception):  # plain weights_only refuses the Namespace: we must opt in, not unpickle freely
        torch.load(path, weights_only=True)
    model = load_official(path, "tulip")
    assert torch.equal(export_official(model, "tulip")["norm_up.bias"], sd["norm_up.bias"])


def test_zero_gradient_pattern_of_the_last_shifted_block():
    """README fact: in layers.3.blocks.1 of TULIP, 720 of the 1080 bias-table entries get exactly zero gradient
    (2-row token map, window height 2, vertical shift 1: the mask separates the rows)."""
    torch.manual_seed(0)
    model = create_model("tulip").eval()
    x, target = torch.randn(1, 1, 16, 512), torch.randn(1, 1, 64, 512)  # >= 2 windows across at stage 3
    torch.nn.functional.l1_loss(model(x), target).backward()
    for name, zeros in (("encoder_layers.3.blocks.1", 720), ("encoder_layers.3.blocks.0", 0)):
        grad = model.get_submodule(name).attn.relative_position_bias_table.grad
        assert grad.numel() == 1080 and int((grad == 0).sum()) == zeros


@pytest.mark.slow
def test_output_parity_with_spec_transcription(official):
    """Same synthesised weights in the literal transcription and in our model: float64 agrees to 1e-10 (same
    math), float32 to 1e-5 (summation order only). Small input (16x256: every stage still has full windows)."""
    family, sd, model = official
    torch.manual_seed(0)
    x = torch.randn(1, 1, 16, 256)
    with torch.no_grad():
        out, ref = model(x), FORWARD[family](x, sd)
        assert out.shape == (1, 1, 64, 256)
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
        sd64 = {k: v.double() if v.is_floating_point() else v for k, v in sd.items()}
        out64 = load_quiet(sd64, family).double()(x.double())
        torch.testing.assert_close(out64, FORWARD[family](x.double(), sd64), atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("family", FAMILIES)
def test_official_weights_with_mc_dropout(family):
    """``dropout=`` adds parameter-free layers: the official file loads strictly, eval output is unchanged, and MC
    sampling (decoder only, encoder run once) gives samples that differ."""
    sd = synth(family, False)
    plain, mc = load_quiet(sd, family), load_quiet(sd, family, dropout=0.1)
    x = torch.rand(1, 1, 16, 256)
    with torch.no_grad():
        torch.testing.assert_close(mc.eval()(x), plain.eval()(x), rtol=0, atol=0)
    mean, std = mc_predict(mc, x, samples=3, batch=2, seed=0)
    assert mean.shape == (1, 1, 64, 256) and (std > 0).float().mean() > 0.5


@pytest.mark.slow
def test_official_flash_checkpoint_windows_its_input_to_2_80_m(tmp_path):
    """Official FLASH training zeroed input pixels outside 2-80 m; its checkpoints must see their input that way."""
    from flashsr.infer import Upsampler
    from flashsr.projection import from_network

    path = tmp_path / "flash.pth"
    torch.save({"model": synth("flash")}, path)
    up = Upsampler.from_checkpoint(path)
    seen = []

    def probe(x):
        seen.append(from_network(x[0, 0]))
        return x.repeat_interleave(4, dim=2)

    up.model = probe
    low = torch.full((1, 16, 1024), 10.0)
    low[0, 0, :3] = torch.tensor([1.0, 100.0, 30.0])
    up.predict_raw(low)
    assert seen[0][0, :3].tolist() == pytest.approx([0.0, 0.0, 30.0], abs=1e-4)
    tulip = tmp_path / "tulip.pth"
    torch.save({"model": synth("tulip")}, tulip)
    assert Upsampler.from_checkpoint(tulip).input_window is None  # TULIP trained without one
