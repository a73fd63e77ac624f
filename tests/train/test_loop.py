"""The training loop in-process on a tiny data set: outputs, per-step lr, checks that fail before training, NaN."""
import collections
import json
import math
import warnings
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file
from torch import nn

from flashsr.cli import main
from flashsr.sensors import get_sensor
from flashsr.train import loop
from flashsr.models.factory import load_model, read_meta
from flashsr.train.config import config_from_dict, config_to_dict, load_config
from flashsr.train.loop import RunRefused, TrainingError, loss_fn, param_groups, train
from flashsr.train.schedule import learning_rate

from conftest import TINY_SENSOR, tiny_config


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def finished_run(tiny_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    cfg = config_from_dict(tiny_config(tiny_root, out, epochs=2, keep_last_n=1))
    return cfg, train(cfg)


def test_outputs(finished_run):
    cfg, summary = finished_run
    out = Path(cfg.train.out_dir)
    assert summary["epoch"] == 2 and summary["step"] == 8  # 8 training frames (2 drives), batch 2
    assert sorted(p.name for p in out.iterdir()) == [
        "best.safetensors", "config.yaml", "epoch_0002.safetensors", "last.safetensors", "last.state.pt",
        "metrics.jsonl", "split"]
    assert load_config(out / "config.yaml") == cfg
    assert sorted(p.name for p in (out / "split").iterdir()) == ["split.json", "test.txt", "train.txt", "val.txt"]
    model, meta = load_model(out / "best.safetensors")
    assert meta["model"] == "lidarsr_tiny" and meta["factor"] == 4 and meta["range_window"] == [2, 80]
    assert meta["sensor"] == get_sensor(TINY_SENSOR).to_dict()
    assert read_meta(out / "last.safetensors")["epoch"] == 2


def test_linear_encoding_travels_to_inference(tiny_root, tmp_path):
    """LiDAR-SR's r/100 network space: the dataset encodes with it, the checkpoint records it, inference uses it."""
    from flashsr.infer import Upsampler

    out = tmp_path / "linear"
    data = tiny_config(tiny_root, out, epochs=2, loss="l1_m")
    data["data"]["encoding"] = "linear"
    summary = train(config_from_dict(data))
    assert math.isfinite(summary["best_mae"]) and summary["best_mae"] < 80
    assert read_meta(out / "best.safetensors")["encoding"] == "linear"
    up = Upsampler.from_checkpoint(out / "best.safetensors")
    assert up.encoding == "linear"
    low = torch.full((1, 4, 64), 20.0)
    seen = []
    up.model.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    up.predict_raw(low)
    torch.testing.assert_close(seen[0], torch.full((1, 1, 4, 64), 0.2))  # 20 m in, 0.2 to the network


def test_metrics_log_has_per_step_lr_and_validation(finished_run):
    cfg, summary = finished_run
    logs = records(Path(cfg.train.out_dir))
    steps = [r for r in logs if "loss" in r]
    assert [r["step"] for r in steps] == list(range(1, 9))
    for r in steps:  # the lr of step s is taken at fractional epoch (s - 1) / steps_per_epoch
        assert r["lr"] == pytest.approx(learning_rate(cfg.schedule, cfg.optim.lr, (r["step"] - 1) / 4, 2))
        assert math.isfinite(r["loss"]) and r["time"] > 0
    vals = [r for r in logs if "val_mae" in r]
    assert [(r["step"], r["epoch"]) for r in vals] == [(4, 1), (8, 2)]
    assert {"val_cd", "val_iou", "val_f1"} <= set(vals[0])
    assert summary["best_mae"] == min(r["val_mae"] for r in vals)
    assert read_meta(Path(cfg.train.out_dir) / "best.safetensors")["val_mae"] == summary["best_mae"]


def test_refuses_to_overwrite_or_resume_another_config(finished_run):
    cfg, _ = finished_run
    with pytest.raises(RunRefused, match="already holds a run; pass --resume"):
        train(cfg)
    other = config_from_dict(yaml.safe_load((Path(cfg.train.out_dir) / "config.yaml").read_text()), ["optim.lr=0.5"])
    with pytest.raises(RunRefused, match=r"config differs .* optim.lr \(0.001 -> 0.5\)"):
        train(other, resume=True)


def test_resume_of_a_finished_run_does_nothing(finished_run):
    cfg, summary = finished_run
    same = config_from_dict(config_to_dict(cfg), ["train.log_every=5", "data.cache=true"])  # keys free to change
    assert train(same, resume=True)["step"] == summary["step"]


def test_unwritable_out_dir_fails_before_training(tiny_root, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cfg = config_from_dict(tiny_config(tiny_root, blocker / "run"))
    with pytest.raises(TrainingError, match="is not writable"):
        train(cfg)


def test_full_disk_fails_before_training(tiny_root, tmp_path, monkeypatch):
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(loop.shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 1000, 1000))
    with pytest.raises(TrainingError, match=r"0\.0 MB free, need at least [\d.]+ MB \(twice"):
        train(config_from_dict(tiny_config(tiny_root, tmp_path / "run")))
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny_root, tmp_path, monkeypatch):
    calls = []

    def poisoned(*args):
        calls.append(1)
        loss = loss_fn(*args)
        return loss * math.nan if len(calls) == 6 else loss  # step 2 of epoch 2

    monkeypatch.setattr(loop, "loss_fn", poisoned)
    out = tmp_path / "run"
    with pytest.raises(TrainingError, match=r"loss is nan at step 6 \(epoch 2\): training diverged.*"
                                            r"last good checkpoint: .*last.safetensors \(epoch 1\)"):
        train(config_from_dict(tiny_config(tiny_root, out)))
    model, meta = load_model(out / "last.safetensors")
    assert meta["epoch"] == 1 and all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.parametrize("model, message", [
    ({"name": "bicubic"}, "has no parameters to train"),
    ({"name": "no_such_model"}, "unknown model 'no_such_model'; available: "),
    ({"name": "lidarsr_tiny", "kwargs": {"no_such_arg": 1}}, "unexpected keyword argument 'no_such_arg'"),
    ({"name": "lidarsr_tiny", "kwargs": {"upscale": 2}}, "check data.factor against its upscale"),
])
def test_models_that_cannot_train_here(tiny_root, tmp_path, model, message):
    with pytest.raises(TrainingError, match=message):
        train(config_from_dict(tiny_config(tiny_root, tmp_path / "run") | {"model": model}))


def test_loss_fn_by_hand():
    target = torch.tensor([[[[0.0, 0.5], [1.0, 0.0]]]])
    pred = torch.tensor([[[[0.2, 0.4], [1.3, 0.1]]]])
    assert loss_fn(pred, target, "l1_log", False).item() == pytest.approx((0.2 + 0.1 + 0.3 + 0.1) / 4)
    assert loss_fn(pred, target, "l1_log", True).item() == pytest.approx((0.1 + 0.3) / 2)
    metres = 80 * (math.exp(0.5) - math.exp(0.4))
    assert loss_fn(pred[..., :1, 1:], target[..., :1, 1:], "l1_m", False).item() == pytest.approx(metres, rel=1e-5)


def test_param_groups_skip_biases_norms_and_listed_names():
    class Toy(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv, self.norm = nn.Conv2d(1, 2, 3), nn.LayerNorm(2)
            self.table, self.alpha = nn.Parameter(torch.zeros(5, 2)), nn.Parameter(torch.tensor(0.1))

        def no_weight_decay(self):
            return {"table"}

    toy = Toy()
    decay, plain = param_groups(toy, 0.05)
    assert decay["weight_decay"] == 0.05 and plain["weight_decay"] == 0.0
    assert [p is toy.conv.weight for p in decay["params"]] == [True]
    assert {id(p) for p in plain["params"]} == {id(p) for p in (toy.conv.bias, toy.norm.weight, toy.norm.bias,
                                                                  toy.table, toy.alpha)}


def test_cli_reports_config_errors(tmp_path, capsys):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, tmp_path / "run")))
    assert main(["train", "--config", str(path), "train.epochs=many"]) == 2
    assert "train.epochs: expected int, got 'many'" in capsys.readouterr().err


def test_simulates_missing_data_then_reuses_it(tmp_path, capsys):
    (tmp_path / "tiny16.yaml").write_text(yaml.safe_dump(TINY_SENSOR))
    cfg = tiny_config(tmp_path / "sim", tmp_path / "run1", epochs=1, val_every=0)
    cfg["schedule"] = {"name": "constant", "warmup_epochs": 0}
    cfg["data"] |= {"split": [0.5, 0.5, 0.0],
                    "simulate": {"sensor": str(tmp_path / "tiny16.yaml"), "sequences": 2, "frames": 4, "seed": 3}}
    assert train(config_from_dict(cfg))["step"] == 2  # 4 frames of one sequence, batch 2
    assert sorted(p.name for p in (tmp_path / "sim" / "sequences").iterdir()) == ["00", "01"]
    assert len(list((tmp_path / "sim").rglob("*.bin"))) == 8 and not (tmp_path / ".sim.partial").exists()
    assert "simulating 2 sequences x 4 frames" in capsys.readouterr().out
    train(config_from_dict(cfg, [f"train.out_dir={tmp_path / 'run2'}"]))
    assert "simulating" not in capsys.readouterr().out


def test_cache_gives_the_same_run(tiny_root, tmp_path):
    runs = [train(config_from_dict(tiny_config(tiny_root, tmp_path / str(cache), epochs=2, val_every=0),
                                   [f"data.cache={cache}"])) for cache in (False, True)]
    a, b = (load_file(str(tmp_path / str(cache) / "last.safetensors")) for cache in (False, True))
    assert runs[0]["step"] == runs[1]["step"] == 8 and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_resume_keeps_the_best_checkpoint_of_the_earlier_run(tiny_root, tmp_path, monkeypatch):
    """Epoch 1 validates at 1.0 and is best; the run stops; resumed, epoch 2 validates worse (2.0) and must not
    replace best.safetensors (best_mae comes back from last.state.pt)."""
    maes = iter([1.0, 2.0])
    real_validate, real_save = loop.validate, loop.save_epoch
    monkeypatch.setattr(loop, "validate", lambda *a, **k: real_validate(*a, **k) | {"mae": next(maes)})
    saved = []

    def save_then_stop(*args, **kwargs):
        real_save(*args, **kwargs)
        saved.append(1)
        if len(saved) == 1:
            raise KeyboardInterrupt  # the first run ends after its epoch-1 checkpoint

    monkeypatch.setattr(loop, "save_epoch", save_then_stop)
    cfg = config_from_dict(tiny_config(tiny_root, tmp_path / "out", epochs=2))
    with pytest.raises(KeyboardInterrupt):
        train(cfg)
    best = Path(cfg.train.out_dir) / "best.safetensors"
    first = best.read_bytes()
    summary = train(cfg, resume=True)
    assert summary["epoch"] == 2 and summary["best_mae"] == 1.0
    assert best.read_bytes() == first and read_meta(best)["val_mae"] == 1.0


def test_val_mae_is_what_evaluate_reports(finished_run):
    """Validation scores as ``flashsr evaluate`` does: windowed input, ground truth as measured (the tiny frames
    reach 120 m, so a ground truth clipped to 2-80 m would give another number)."""
    from flashsr.data import read_split
    from flashsr.evaluate import scan_frames, score
    from flashsr.infer import Upsampler
    from flashsr.metrics import DEFAULT_BINS, aggregate

    cfg, _ = finished_run
    out = Path(cfg.train.out_dir)
    files = read_split(out / "split" / "val.txt")[: cfg.data.val_frames]
    up = Upsampler.from_checkpoint(out / "last.safetensors")
    rows = score({"m": up}, scan_frames(files, Path(cfg.data.root), up.sensor), up.sensor, ("tulip",), device="cpu",
                 mc_samples=0, voxel_size=0.1, bins=DEFAULT_BINS)
    val = [r for r in records(out) if "val_mae" in r][-1]
    assert val["val_mae"] == pytest.approx(aggregate(m for *_, m in rows)["mean"]["mae"], rel=1e-4)


def test_bf16_autocast_trains_on_the_cpu(tiny_root, tmp_path, monkeypatch):
    """``train.amp: bf16`` autocasts on the CPU too (AMX / AVX-512 bf16): the forward runs in bfloat16, the
    weights and the optimiser stay float32."""
    seen = []
    real_autocast = torch.autocast

    def recording_autocast(device_type, *args, **kwargs):
        seen.append((device_type, kwargs.get("dtype"), kwargs.get("enabled", True)))
        return real_autocast(device_type, *args, **kwargs)

    monkeypatch.setattr(loop.torch, "autocast", recording_autocast)
    cfg = config_from_dict(tiny_config(tiny_root, tmp_path / "out", epochs=2, amp="bf16"))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="train.amp")  # no "needs CUDA; training in float32"
        summary = train(cfg)
    assert ("cpu", torch.bfloat16, True) in seen
    assert math.isfinite(summary["best_mae"])
    model, _ = load_model(tmp_path / "out" / "last.safetensors")
    assert all(p.dtype == torch.float32 for p in model.parameters())

