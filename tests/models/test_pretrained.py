"""Shipped weights by name (timm's ``pretrained=True``), the catalogue behind ``flashsr models``, the refusal of
untrained learned models for prediction, and the training configs shipped inside the package."""
import json

import numpy as np
import pytest
import torch

from flashsr.cli import main
from flashsr.infer import CheckpointError, Upsampler
from flashsr.models import create_model
from flashsr.models.pretrained import CATALOGUE, default_model, shipped_models, weights_path
from flashsr.models.residual import Residual
from flashsr.models.factory import read_meta
from flashsr.train.config import ConfigError, load_config, packaged_configs, resolve_config


def test_catalogue_lists_every_shipped_file_and_the_budget_holds():
    cat = json.loads(CATALOGUE.read_text())
    assert cat["default"] in cat["models"]
    files = [weights_path(n) for n in shipped_models()]
    assert all(f.is_file() for f in files)
    assert sum(f.stat().st_size for f in files) <= 25 * 2**20  # the package budget
    for name, entry in shipped_models().items():  # a per-sensor name says its registered model
        assert read_meta(weights_path(name))["model"] == entry.get("model", name)


def test_pretrained_and_load_by_name_give_the_shipped_weights():
    name = default_model()
    model = create_model(name, pretrained=True)
    up = Upsampler.load(name)
    assert type(up.model) is type(model)
    for (k, a), (_, b) in zip(model.state_dict().items(), up.model.state_dict().items()):
        assert torch.equal(a, b), k
    fresh = create_model(name)
    assert any(not torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), model.state_dict().values()))
    with pytest.raises(TypeError, match="pretrained"):
        create_model(name, pretrained=True, embed_dim=8)
    with pytest.raises(KeyError, match="no shipped weights"):
        create_model("tulip", pretrained=True)


def test_default_model_is_a_residual_model_that_keeps_measured_rows():
    up = Upsampler.load(default_model())
    assert isinstance(up.model, Residual)
    low = np.random.default_rng(0).uniform(3, 60, (16, 1024)).astype(np.float32)
    out = up.upsample_image(low)
    assert out.shape == (64, 1024) and np.array_equal(out[::4], low)


def test_untrained_learned_models_are_refused_for_prediction():
    with pytest.raises(ValueError, match="no shipped weights"):
        Upsampler.load("tulip")
    with pytest.raises(ValueError, match="random_weights"):
        Upsampler.from_name("tulip_tiny")
    assert Upsampler.from_name("tulip_tiny", random_weights=True).model is not None
    assert Upsampler.load("bilinear_skip").model is not None  # no weights to miss


def test_a_file_that_is_not_a_checkpoint_is_one_clear_error(tmp_path):
    for name, blob in (("x.safetensors", b"junk"), ("x.pth", b"\x80\x04\x95junk"), ("passwd", b"root:x:0:0\n")):
        path = tmp_path / name
        path.write_bytes(blob)
        with pytest.raises(CheckpointError, match=str(path)):
            Upsampler.load(path)


def test_shipped_configs_resolve_by_name_and_paths_still_work(tmp_path):
    assert {"flash_tiny_sim", "flash_small_res_sim", "tulip_tiny_res_sim"} <= set(packaged_configs())
    assert resolve_config("flash_tiny_sim") == resolve_config("flash_tiny_sim.yaml")
    cfg = load_config("flash_small_res_sim")
    assert cfg.model.kwargs["residual"] == "bilinear_skip" and cfg.data.simulate.preset == "legacy"
    path = tmp_path / "mine.yaml"
    path.write_text(resolve_config("tulip_tiny_sim").read_text())
    assert load_config(path).model.name == "tulip_tiny"
    with pytest.raises(ConfigError, match="shipped config"):
        load_config("no_such_config")


def test_flashsr_models_lists_shipped_models_with_scores(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert f"default: {default_model()}" in out and "trained on:" in out


def test_write_catalogue_replaces_the_file_atomically_and_forgets_the_cached_one(tmp_path, monkeypatch):
    from flashsr.models import pretrained

    path = tmp_path / "pretrained.json"
    path.write_text(json.dumps({"default": "a", "models": {}}))
    monkeypatch.setattr(pretrained, "CATALOGUE", path)
    pretrained.catalogue.cache_clear()
    try:
        assert pretrained.default_model() == "a"
        pretrained.write_catalogue({"default": "b", "models": {}})
        assert pretrained.default_model() == "b" and json.loads(path.read_text())["default"] == "b"
        assert [p.name for p in tmp_path.iterdir()] == ["pretrained.json"]  # no temp file left behind
    finally:
        pretrained.catalogue.cache_clear()
