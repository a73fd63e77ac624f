"""Upsampler: measured data kept bit-exactly, ~4x the returns, batching, MC dropout, checkpoint loading."""
import numpy as np
import pytest
import torch

from flashsr.infer import Upsampler, keep_rows, official_family
from flashsr.projection import project
from flashsr.sensors import get_sensor

SENSOR = get_sensor("kitti-tulip")


def _rows_as_bytes(points: np.ndarray) -> set[bytes]:
    return {row.tobytes() for row in np.ascontiguousarray(points, dtype=np.float32)}


def _check_output(up: Upsampler, kept: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Input first and bit-exact with confidence 1, then the predicted points, which must lie within the output range with
    a confidence in (0, 1]; returns the predicted points without their confidence."""
    assert out.dtype == np.float32 and out.shape[1] == kept.shape[1] + 1
    assert out[:len(kept), :-1].tobytes() == kept.tobytes() and (out[:len(kept), -1] == 1).all()
    assert _rows_as_bytes(kept) <= _rows_as_bytes(out[:, :-1])
    new = out[len(kept):]
    assert ((new[:, -1] > 0) & (new[:, -1] <= 1)).all()
    new = new[:, :-1]
    dist = np.linalg.norm(new[:, :3], axis=1)
    lo, hi = up.output_range()
    assert ((dist > lo - 0.01) & (dist < hi + 0.01)).all()
    assert (new[:, 3:] == 0).all()
    return new


def test_bicubic_drop_beams_gives_4x_returns_and_keeps_input(kitti_scan):
    up = Upsampler.from_name("bicubic")
    up.valid_range = (2.0, 80.0)  # the TULIP/FLASH window
    out = up.upsample(kitti_scan, drop_beams=4, keep="all")
    kept = keep_rows(kitti_scan, SENSOR, 4)
    assert 0.2 * len(kitti_scan) < len(kept) < 0.3 * len(kitti_scan)
    new = _check_output(up, kept, out)
    # "4x" counts returns at the network's resolution: KITTI has ~1.8 points per 1024-column pixel, so the cloud
    # grows by 3 predicted points per filled low-res pixel (~2.4x the raw points).
    low_pixels = (project(kept, SENSOR.low_res(4)).range > 0).sum()
    assert 3.5 < (low_pixels + len(new)) / low_pixels < 4.5
    high_pixels = (project(kitti_scan, SENSOR).range > 0).sum()
    assert 0.9 < (low_pixels + len(new)) / high_pixels < 1.15


def test_low_res_input_equals_drop_beams_path(kitti_scan):
    up = Upsampler.from_name("bilinear")
    kept = keep_rows(kitti_scan, SENSOR, 4)
    assert np.array_equal(up.upsample(kept), up.upsample(kitti_scan, drop_beams=4))


def test_tiny_model_keeps_input_bit_exactly(kitti_scan):
    up = Upsampler.from_name("flash_tiny", random_weights=True)
    out = up.upsample(kitti_scan, drop_beams=4)
    _check_output(up, keep_rows(kitti_scan, SENSOR, 4), out)


def test_upsample_image_copies_measured_rows_and_clips():
    rng = np.random.default_rng(0)
    low = rng.uniform(0.5, 120, (2, 16, 1024)).astype(np.float32)
    low[:, 3, :100] = 0
    up = Upsampler.from_name("tulip_tiny", random_weights=True)
    pred = up.upsample_image(low)
    assert pred.shape == (2, 64, 1024) and pred.dtype == np.float32
    assert np.array_equal(pred[:, ::4], low)
    mask = np.ones(64, bool)
    mask[::4] = False
    other = pred[:, mask]
    assert ((other == 0) | ((other >= 2) & (other <= 80))).all()
    assert np.allclose(up.upsample_image(low[1]), pred[1], atol=1e-5)


def test_batches_match_single_frames(kitti_scan):
    up = Upsampler.from_name("bicubic")
    frames = [kitti_scan, kitti_scan[::2], kitti_scan[1::3]]
    batched = up.upsample_batch(frames, drop_beams=4, batch=2)
    for frame, out in zip(frames, batched):
        assert np.array_equal(out, up.upsample(frame, drop_beams=4))


def test_mc_dropout_filters_uncertain_points_and_returns_std(kitti_scan):
    up = Upsampler.from_name("lidarsr_tiny", random_weights=True)
    kept = keep_rows(kitti_scan, SENSOR, 4)
    torch.manual_seed(0)
    out = up.upsample(kept, mc_samples=4, max_rel_std=0.03, with_std=True)
    assert out.shape[1] == kept.shape[1] + 2  # the std, then the confidence
    assert out[:len(kept), :4].tobytes() == kept.tobytes() and (out[:len(kept), 4] == 0).all()
    new = out[len(kept):]
    assert (new[:, 4] <= 0.03 * np.linalg.norm(new[:, :3], axis=1) + 1e-3).all()
    torch.manual_seed(0)
    loose = up.upsample(kept, mc_samples=4, max_rel_std=1e9)
    assert len(loose) >= len(out)


def test_mc_dropout_needs_dropout_layers():
    with pytest.raises(ValueError, match="dropout"):
        Upsampler.from_name("bicubic").predict(np.ones((16, 1024), np.float32), mc_samples=2)


def test_drop_beams_must_match_factor(kitti_scan):
    with pytest.raises(ValueError, match="drop_beams=2"):
        Upsampler.from_name("bicubic").upsample(kitti_scan, drop_beams=2)


def test_official_family_from_keys():
    flash_keys = ["encoder_layers.0.blocks.0.attn.freq_weight", "skip_connections.0.conv1x1.weight"]
    assert official_family(flash_keys) == "flash"
    assert official_family(["module.layers.0.blocks.0.norm1.weight", "skip_connection_layers.0.weight",
                            "layers_up.0.blocks.0.norm1.weight"]) == "tulip"


def test_from_checkpoint_official_pth(tmp_path):
    from flashsr.models import create_model
    from flashsr.models.official import export_official

    model = create_model("tulip_tiny")
    path = tmp_path / "tulip.pth"
    torch.save({"model": export_official(model, "tulip"), "epoch": 1}, path)
    with pytest.raises(ValueError):  # detected as official TULIP, but built as the full-size model
        Upsampler.from_checkpoint(path)
    up = Upsampler.from_checkpoint(path, family="tulip_tiny")
    x = np.random.default_rng(0).uniform(2, 80, (16, 1024)).astype(np.float32)
    assert np.array_equal(up.upsample_image(x), Upsampler(model).upsample_image(x))


def test_from_checkpoint_safetensors(tmp_path):
    from flashsr.models import factory as checkpoint
    model = Upsampler.from_name("tulip_tiny", random_weights=True).model
    meta = {"model": "tulip_tiny", "model_kwargs": {}, "sensor": get_sensor("vlp16").to_dict(), "factor": 4,
            "range_window": [2.0, 80.0]}
    checkpoint.save_weights(tmp_path / "m.safetensors", model, meta)
    up = Upsampler.load(tmp_path / "m.safetensors")
    assert up.sensor.name == "vlp16" and up.factor == 4 and up.input_window == (2.0, 80.0)
    x = np.random.default_rng(0).uniform(2, 80, (4, 1024)).astype(np.float32)
    ref = Upsampler(model, sensor="vlp16", input_window=(2.0, 80.0))
    assert np.array_equal(up.upsample_image(x), ref.upsample_image(x))


@pytest.mark.parametrize("sensor, needle", [(None, "no 'sensor'"), ({"name": "x"}, "'sensor' in its metadata")])
def test_from_checkpoint_safetensors_without_a_sensor_names_the_file_and_key(tmp_path, sensor, needle):
    """A flashsr checkpoint whose metadata lacks the sensor (or holds a broken one) is a CheckpointError naming
    the file and the key, not a bare KeyError."""
    from flashsr.infer import CheckpointError

    from flashsr.models import factory as checkpoint
    meta = {"model": "tulip_tiny", "model_kwargs": {}, "factor": 4}
    if sensor is not None:
        meta["sensor"] = sensor
    path = tmp_path / "nosensor.safetensors"
    checkpoint.save_weights(path, Upsampler.from_name("tulip_tiny", random_weights=True).model, meta)
    with pytest.raises(CheckpointError) as error:
        Upsampler.load(path)
    assert str(path) in str(error.value) and needle in str(error.value)


@pytest.mark.real
def test_native_azimuth_resolution_gives_about_four_times_the_points(real_data):
    """At 1024 columns a KITTI ring has ~2 returns per pixel, so the cloud grows ~2.4x; with an image as wide as the
    HDL-64E's ~2000 azimuth steps (2048 columns) a 4x model gives about 4x the input points (measured 3.71x)."""
    import dataclasses


    pts = np.fromfile(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", np.float32).reshape(-1, 4)
    wide = dataclasses.replace(get_sensor("kitti-tulip"), name="kitti-tulip-2048", width=2048)
    up = Upsampler.load("bicubic", sensor=wide.to_dict())
    kept = keep_rows(pts, wide, 4)
    out = up.upsample(pts, drop_beams=4, keep="all")
    assert 3.4 < len(out) / len(kept) < 4.5
    assert np.array_equal(out[: len(kept), :4], kept)  # the measured points come first, bit-exactly


class _CoinFlip(torch.nn.Module):
    """Each predicted network-space pixel is 0 or twice the input row above it (inverted dropout, p=0.5): the mean
    of the samples in metres and the metres of their mean in network space differ a lot (Jensen)."""

    def __init__(self):
        super().__init__()
        self.drop = torch.nn.Dropout(0.5)

    def forward(self, x):
        return self.drop(x.repeat_interleave(4, dim=2))


def test_mc_dropout_mean_and_std_are_taken_in_metres():
    from flashsr.models.mc_dropout import mc_filter, mc_predict
    from flashsr.projection import from_network, to_network

    sensor = {"name": "s", "beams": 16, "width": 32, "fov_up_deg": 2.0, "fov_down_deg": -24.8}
    up = Upsampler(_CoinFlip(), sensor=sensor, factor=4)
    low = torch.linspace(5, 60, 4 * 32).reshape(1, 4, 32)
    torch.manual_seed(1)
    pred, std = up.predict_raw(low, mc_samples=12, max_rel_std=0.5)
    x = to_network(low)[:, None]
    torch.manual_seed(1)
    mean_m, std_m = mc_predict(up.model, x, samples=12, batch=8, transform=from_network)
    torch.manual_seed(1)
    mean_n, std_n = mc_predict(up.model, x, samples=12, batch=8)
    assert torch.allclose(std, std_m[:, 0]) and torch.allclose(pred, mc_filter(mean_m, std_m, 0.5)[:, 0])
    assert not torch.allclose(mean_m, from_network(mean_n), rtol=0.05)  # the two spaces really differ here



@pytest.mark.slow
def test_compiled_model_gives_the_eager_prediction():
    torch.manual_seed(0)
    up = Upsampler.from_name("tulip_tiny", random_weights=True)
    low = np.random.default_rng(0).uniform(2, 60, (2, 16, 256)).astype(np.float32)
    eager = up.predict(low).range
    compiled = up.compile().predict(low).range
    assert up._compiled is not None  # it compiled, did not fall back
    np.testing.assert_allclose(compiled, eager, rtol=1e-4, atol=1e-3)


def test_compile_failure_warns_and_runs_eagerly(monkeypatch):
    def broken(model, **kwargs):
        def call(x):
            raise RuntimeError("CppCompileError: no C++ compiler\nlong details")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    up = Upsampler.from_name("bilinear_skip")
    low = np.random.default_rng(0).uniform(2, 60, (16, 64)).astype(np.float32)
    eager = up.upsample_image(low)
    with pytest.warns(UserWarning, match="torch.compile failed, running the model eagerly: CppCompileError"):
        assert np.array_equal(up.compile().upsample_image(low), eager)
    assert up._compiled is None


def _ramp() -> np.ndarray:
    """A ``(64, 1024)`` range image of 1 m per row (10 m at row 0): linear in rows, so every linear
    interpolation is exact on it and a prediction one row off is 1 m off."""
    return np.repeat(10.0 + np.arange(64, dtype=np.float32)[:, None], 1024, axis=1)


def _ramp_errors(up: Upsampler) -> np.ndarray:
    """|error| in metres of ``up``'s predictions of the ramp on the rows between its measured ones."""
    gt = _ramp()
    pred = up.predict(gt[up.offset::up.factor], keep="all").range[0]
    between = np.zeros(gt.shape, bool)
    between[up.offset + 1:up.offset + (gt.shape[0] // up.factor - 1) * up.factor] = True
    between[up.offset::up.factor] = False
    assert (pred[between] > 0).all()
    return np.abs(pred[between] - gt[between])


@pytest.mark.parametrize("offset", [0, 1, 2, 3])
@pytest.mark.parametrize("name", ["bilinear", "bilinear_skip"])
def test_offset_puts_predictions_on_their_rows(name, offset):
    """Low-res rows ``offset::4``: the interpolation between them is the ramp exactly (0.000 m) at every offset,
    and the measured rows are the input; rows below the first measured row are not predicted."""
    up = Upsampler(Upsampler.from_name(name).model, sensor=SENSOR, offset=offset)
    assert _ramp_errors(up).max() < 1e-3
    pred = up.predict(_ramp()[offset::4], keep="all").range[0]
    assert (pred[offset::4] == _ramp()[offset::4]).all() and (pred[:offset] == 0).all()


@pytest.mark.parametrize("offset", [1, 3])
def test_offset_of_a_learned_model_is_as_good_as_offset_0(offset):
    """A shipped model (residual on the interpolation) is as close to the ramp at offset k as at offset 0 (one row
    off would be 1 m off)."""
    base = Upsampler.load("tulip_tiny")
    shifted = Upsampler(base.model, sensor=base.sensor, offset=offset, input_window=base.input_window,
                        confidence=base.confidence)
    assert np.median(_ramp_errors(shifted)) < np.median(_ramp_errors(base)) + 0.05
