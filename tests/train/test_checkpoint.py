"""Checkpoint files: safetensors weights that rebuild their model, weights_only training state, RNG, pruning."""
import random

import numpy as np
import pytest
import torch
from torch import nn

import flashsr
from flashsr.models import create_model, factory
from flashsr.models.mc_dropout import dropout_layers
from flashsr.sensors import get_sensor
from flashsr.train import checkpoint as ckpt

META = {"model": "lidarsr_tiny", "model_kwargs": {"dropout": 0.1}, "sensor": get_sensor("vlp16").to_dict(),
        "factor": 4, "range_window": [2.0, 80.0], "flashsr_version": flashsr.__version__, "epoch": 3}


class Wrapper(nn.Module):
    """Puts the model under ``attr`` so that state-dict keys get that prefix (as DDP / torch.compile do)."""

    def __init__(self, attr: str, model: nn.Module):
        super().__init__()
        setattr(self, attr, model)


@pytest.mark.parametrize("wrap", [None, "module", "_orig_mod"])
def test_load_model_rebuilds_from_metadata(tmp_path, wrap):
    model = create_model("lidarsr_tiny", dropout=0.1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    saved = Wrapper(wrap, Wrapper("_orig_mod", model)) if wrap else model
    factory.save_weights(tmp_path / "w.safetensors", saved, META)
    loaded, meta = factory.load_model(tmp_path / "w.safetensors")
    assert meta == META and not loaded.training
    assert {m.p for m in dropout_layers(loaded)} == {0.1}  # the kwargs came back from the metadata
    x = torch.rand(1, 1, 16, 64)
    model.eval()
    assert torch.equal(loaded(x), model(x))
    assert list(tmp_path.iterdir()) == [tmp_path / "w.safetensors"]  # no temporary file left behind


def test_load_model_refuses_foreign_files(tmp_path):
    from safetensors.torch import save_file
    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(ValueError, match="not a flashsr checkpoint"):
        factory.load_model(tmp_path / "plain.safetensors")
    with pytest.raises(FileNotFoundError):
        factory.load_model(tmp_path / "missing.safetensors")


def test_state_is_weights_only_and_restores_rng(tmp_path):
    model = create_model("lidarsr_tiny")
    opt = torch.optim.AdamW(model.parameters(), betas=(0.9, 0.95))
    model(torch.rand(2, 1, 4, 32)).mean().backward()
    opt.step()
    ckpt.save_state(tmp_path / "s.state.pt", {"optimizer": opt.state_dict(), "rng": [ckpt.rng_state()], "step": 7,
                                              "best_mae": float("inf")})
    draws = random.random(), np.random.rand(), torch.rand(3)
    state = torch.load(tmp_path / "s.state.pt", weights_only=True)  # the property asked for, checked directly
    assert state["step"] == 7 and state["best_mae"] == float("inf")
    ckpt.set_rng_state(state["rng"][0])
    again = random.random(), np.random.rand(), torch.rand(3)
    assert draws[:2] == again[:2] and torch.equal(draws[2], again[2])
    opt2 = torch.optim.AdamW(create_model("lidarsr_tiny").parameters())
    opt2.load_state_dict(ckpt.load_state(tmp_path / "s.state.pt")["optimizer"])
    assert opt2.param_groups[0]["betas"] == (0.9, 0.95)


def test_prune_epochs_keeps_the_newest(tmp_path):
    for e in range(1, 6):
        (tmp_path / f"epoch_{e:04d}.safetensors").touch()
    (tmp_path / "last.safetensors").touch()
    ckpt.prune_epochs(tmp_path, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epoch_0004.safetensors", "epoch_0005.safetensors",
                                                          "last.safetensors"]


def test_strip_prefixes():
    t = torch.zeros(1)
    assert list(factory.strip_prefixes({"module._orig_mod.a.b": t, "c": t, "x.module.d": t})) == ["a.b", "c", "x.module.d"]
