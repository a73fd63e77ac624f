"""Config loading: YAML + dotted overrides, type checks, clear errors, round trip, the shipped configs."""
from pathlib import Path

import pytest
import yaml

from flashsr.models import list_models
from flashsr.train.config import ConfigError, config_from_dict, config_to_dict, dump_config, load_config

CONFIGS = sorted(p for p in (Path(__file__).resolve().parents[2] / "configs").glob("*.yaml")
                 if not p.name.startswith("study_"))  # study files: tests/train/test_study.py
BASE = {"data": {"root": "/data/kitti"}, "schedule": {"warmup_epochs": 1}}


def write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_defaults_overrides_and_coercion(tmp_path):
    cfg = load_config(write(tmp_path, BASE | {"optim": {"lr": 1, "eps": "1e-7"}}), [
        "train.epochs=3", "optim.betas=[0.9, 0.999]", "data.range_window=null", "data.simulate.frames=10",
        "model.kwargs.embed_dim=48", "data.augment.crop_width=256", "data.augment.input_noise_m=0.03",
        "train.out_dir=runs/x"])
    assert cfg.optim.lr == 1.0 and isinstance(cfg.optim.lr, float)  # int accepted where a float is expected
    assert cfg.optim.eps == 1e-7  # YAML 1.1 reads 1e-7 as a string; a float field accepts it
    assert cfg.train.epochs == 3 and cfg.optim.betas == (0.9, 0.999) and cfg.data.range_window is None
    assert cfg.data.simulate.frames == 10 and cfg.data.simulate.sensor == "hdl64e-kitti"  # section created
    assert cfg.model.kwargs == {"embed_dim": 48} and cfg.data.augment.crop_width == 256
    assert cfg.data.augment.input_noise_m == 0.03
    assert cfg.schedule.name == "tulip" and cfg.data.sensor == "kitti-tulip"


def test_round_trip(tmp_path):
    cfg = load_config(write(tmp_path, BASE), ["data.sensor={name: s, beams: 16, fov_up_deg: 2, fov_down_deg: -2}"])
    again = config_from_dict(yaml.safe_load(dump_config(cfg)))
    assert again == cfg and config_to_dict(again) == config_to_dict(cfg)


@pytest.mark.parametrize("overrides, message", [
    (["train.epoch=3"], "unknown key 'train.epoch' (did you mean 'epochs'?)"),
    (["trian.epochs=3"], "unknown key 'trian'"),
    (["train.epochs=three"], "train.epochs: expected int, got 'three'"),
    (["train.epochs=2.5"], "train.epochs: expected int"),
    (["train.compile=1"], "train.compile: expected bool"),
    (["train.amp=fp8"], "train.amp: expected one of ['none', 'bf16', 'fp16']"),
    (["optim.betas=[0.9]"], "optim.betas: expected a list of 2 values"),
    (["optim.betas=[0.9, x]"], "optim.betas[1]: expected a number"),
    (["optim.lr=-1"], "optim.lr: must be > 0"),
    (["data.range_window=[80, 2]"], "data.range_window: need 0 <= min < max"),
    (["data.augment=5"], "data.augment: expected a mapping"),
    (["data.augment.input_noise_m=-0.03"], "data.augment.input_noise_m: must be >= 0"),
    (["data.encoding=linear"], "train.loss: l1_log is L1 on log1p(r/80); with data.encoding=linear use l1_m"),
    (["data.encoding=sqrt"], "data.encoding: expected one of ['log', 'linear']"),
    (["schedule.warmup_epochs=700"], "schedule.warmup_epochs: the tulip schedule needs warmup_epochs < train.epochs"),
    (["data.sensor=nope"], "data.sensor: unknown sensor 'nope'"),
    (["data.sensor={name: s, beams: 16}"], "data.sensor: sensor 's': give either elevations_deg or both"),
    (["data.factor=3"], "data.factor: must be >= 1 and divide the 64 beams of sensor 'kitti-tulip'"),
    (["data.root=null"], "data.root: give data.root or data.train_list + data.val_list"),
    (["data.train_list=a.txt"], "give both train_list and val_list"),
    (["train.epochs"], "is not of the form key=value"),
    (["train=3", "train.epochs=1"], "train is not a section"),
])
def test_errors_name_the_key(tmp_path, overrides, message):
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, BASE), overrides)
    assert message in str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_config(tmp_path / "list.yaml")


def test_shipped_configs_exist():
    names = {p.stem for p in CONFIGS}
    for model in ("flash", "tulip", "lidarsr", "swinir", "flash_msf_only", "flash_fa_only", "flash_none"):
        assert f"{model}_kitti" in names
    assert {"flash_tiny_sim", "tulip_tiny_sim"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.model.name in list_models()
    assert cfg.train.out_dir == f"runs/{path.stem}"
    if path.stem.endswith("_tiny_sim"):
        assert cfg.data.simulate is not None and cfg.train.device == "auto"
