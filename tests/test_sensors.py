import numpy as np
import pytest

from flashsr.cli import main
from flashsr.sensors import SENSORS, get_sensor, sensor_from_dict

REQUIRED = {"kitti-tulip", "kitti-rangenet", "hdl64e-kitti", "hdl32e", "vlp16", "os1-64", "os1-128"}


def test_builtins_present_and_consistent():
    assert REQUIRED <= set(SENSORS)
    for s in SENSORS.values():
        el = s.row_elevations_deg()
        assert el.shape == (s.beams,)
        assert (np.diff(el) > 0).all() if s.row0 == "bottom" else (np.diff(el) < 0).all()
        assert sensor_from_dict(s.to_dict()) == s


def test_tulip_rows_match_spec():
    el = get_sensor("kitti-tulip").row_elevations_deg()
    np.testing.assert_allclose(el, np.arange(64) * 26.8 / 63 - 24.8, atol=1e-12)


def test_rangenet_rows_are_bin_centres_top_first():
    el = get_sensor("kitti-rangenet").row_elevations_deg()
    assert el[0] == pytest.approx(3.0 - 28.0 / 128) and el[-1] == pytest.approx(-25.0 + 28.0 / 128)


def test_user_sensor_from_yaml_and_errors(tmp_path):
    f = tmp_path / "my.yaml"
    f.write_text("name: my16\nbeams: 16\nwidth: 512\nfov_up_deg: 15\nfov_down_deg: -15\n")
    s = get_sensor(f)
    assert s.beams == 16 and s.width == 512
    with pytest.raises(ValueError, match="unknown sensor keys"):
        sensor_from_dict({"name": "x", "beams": 4, "fov": 3})
    with pytest.raises(ValueError, match="elevations_deg has 3 entries"):
        sensor_from_dict({"name": "x", "beams": 4, "elevations_deg": [1, 2, 3]})
    with pytest.raises(ValueError, match="must exceed"):
        sensor_from_dict({"name": "x", "beams": 4, "fov_up_deg": -1, "fov_down_deg": 1})
    with pytest.raises(KeyError, match="unknown sensor"):
        get_sensor("nope")


def test_low_res_keeps_every_kth_row():
    s = get_sensor("hdl64e-kitti")
    lo = s.low_res(4)
    assert lo.beams == 16
    np.testing.assert_allclose(lo.row_elevations_deg(), s.row_elevations_deg()[0::4])
    np.testing.assert_allclose(lo.row_heights_m(), s.row_heights_m()[0::4])


def test_sensors_cli(capsys):
    assert main(["sensors"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in REQUIRED)


def test_high_res_is_the_inverse_of_low_res():
    for name in ("vlp16", "os1-64", "hdl64e-kitti"):  # uniform, row 0 top, per-laser table with heights
        sensor = get_sensor(name)
        for offset in (0, 1):
            dense = sensor.high_res(4, offset)
            assert dense.beams == 4 * sensor.beams and dense.row0 == sensor.row0
            low = dense.low_res(4, offset)
            assert np.allclose(low.row_elevations_deg(), sensor.row_elevations_deg())
            assert np.allclose(low.row_heights_m(), sensor.row_heights_m())


def test_one_factor_offset_check_in_every_layer():
    """Sensors, projection, surface classes and the Upsampler refuse rows ``offset::factor`` that are no beam
    down-sampling with the same words (one check, :func:`flashsr.sensors.check_factor_offset`)."""
    from flashsr.infer import Upsampler
    from flashsr.projection import downsample
    from flashsr.surface import surface_classes

    sensor, image = get_sensor("kitti-tulip"), np.ones((64, 8), np.float32)
    message = "need factor >= 1 and 0 <= offset < factor, got factor=4, offset=4"
    for refused in (lambda: sensor.low_res(4, 4), lambda: sensor.high_res(4, 4), lambda: downsample(image, 4, 4),
                    lambda: surface_classes(image, 4, 4),
                    lambda: Upsampler(Upsampler.from_name("bicubic").model, sensor=sensor, offset=4)):
        with pytest.raises(ValueError) as e:
            refused()
        assert str(e.value) == message
    for refused in (lambda: downsample(image[:63], 4), lambda: surface_classes(image[:63], 4)):
        with pytest.raises(ValueError, match="^image height 63 is not divisible by factor 4$"):
            refused()
