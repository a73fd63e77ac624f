"""Sensor captures and ROS bags through the commands: ``upsample``, ``evaluate``, ``prepare``, ``figure``."""
import json
import warnings

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from flashsr.cli import main
from flashsr.infer import Upsampler, target_sensor
from flashsr.projection import column_azimuths
from flashsr.sources import open_capture

CAPTURES = [  # (capture in pcap/, its decoded first rotation, extra options)
    ("hdl32_example.pcap", "velodyne-hdl32e/hdl32e_frame0.bin", []),
    ("velodyne_example.pcap", "velodyne-vlp16/vlp16_example_frame0.bin", []),
    ("velodyne_vlp16.pcap", "velodyne-vlp16/vlp16_testfile_frame0.bin", ["--sensor", "vlp16"]),
    ("OS-1-32-G_v2.1.1_1024x10.pcap", "ouster-os1-32/OS-1-32-G_v2.1.1_1024x10_frame0.bin", []),
    ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "ouster-os1-128/OS-1-128_v2.3.0_1024x10_lb_n3_frame0.bin", []),
    ("ouster_example.pcap", "ouster-os1-64/rustlidarutils_ouster_example_frame0.bin", []),
]


def assert_on_rays_of_predicted_rows(points: np.ndarray, sensor, factor: int = 4, grid: bool = True) -> None:
    """Every point ``(N, >=3)`` lies on the ray of a pixel of ``sensor`` in a predicted row (not ``0::factor``):
    its elevation, seen from its row's emitter, that row's, and its azimuth on the column grid (to 1e-4 degrees;
    float32 coordinates give 3e-6), from the sensor's own angles rather than flashsr's projection. With
    ``grid=False`` (placed at the measured azimuths, ``tests/test_placement.py``) the points are off the grid."""
    x, y, z = points[:, :3].astype(np.float64).T
    step = 360.0 / sensor.width
    u = (np.degrees(np.arctan2(y, x)) - np.degrees(column_azimuths(sensor)[0])) / step
    off_grid = np.abs(u - np.round(u)) * step
    assert off_grid.max() < 1e-4 if grid else np.median(off_grid) > 1e-3
    elev, heights, dist = sensor.row_elevations_deg(), sensor.row_heights_m(), np.hypot(x, y)
    for chunk in np.array_split(np.arange(len(x)), max(1, len(x) * sensor.beams // 2**22)):  # 32 MB at a time
        miss = np.abs(np.degrees(np.arctan2(z[chunk, None] - heights, dist[chunk, None])) - elev)
        row = miss.argmin(1)
        assert miss[np.arange(len(row)), row].max() < 1e-4 and (row % factor != 0).all()


@pytest.mark.parametrize("capture, reference, extra", CAPTURES, ids=[c[0] for c in CAPTURES])
def test_every_capture_upsamples_to_full_rotations_that_keep_the_decoded_points(real_data, tmp_path, capsys,
                                                                                 capture, reference, extra):
    out = tmp_path / "out"
    args = ["upsample", str(real_data / "pcap" / capture), "-o", str(out), "--model", "bilinear_skip",
            "--format", "npy", "--keep", "all", *extra]
    assert main(args) == 0
    stem = capture[: -len(".pcap")]
    files = sorted(out.glob(f"{stem}_r*.npy"))
    assert files and files[0].name == f"{stem}_r000000.npy"
    ref = np.fromfile(real_data / reference, dtype=np.float32).reshape(-1, 5)
    dense = np.load(files[0])  # x, y, z, intensity, ring, then the confidence
    assert len(dense) > 1.5 * len(ref)  # the predicted rows were added ...
    np.testing.assert_array_equal(dense[: len(ref), :5], ref)  # ... after the rotation's own points, bit for bit
    assert (dense[: len(ref), 5] == 1).all() and ((dense[len(ref):, 5] > 0) & (dense[len(ref):, 5] <= 1)).all()
    # every value written is that of the Python API on the independently decoded rotation, rows from its rings
    with warnings.catch_warnings():  # velodyne_vlp16.pcap: HDL-32E's product id, decoded as a VLP-16 as asked
        warnings.simplefilter("ignore", UserWarning)
        sensor = open_capture(real_data / "pcap" / capture, sensor=extra[1] if extra else None).sensor
    up = Upsampler.from_name("bilinear_skip")
    target = target_sensor(up, sensor)
    np.testing.assert_array_equal(dense, up.upsample(ref, sensor=target, keep="all", rows=ref[:, 4].astype(int)))
    assert_on_rays_of_predicted_rows(dense[len(ref):], target)
    text = capsys.readouterr().out
    assert f"written {len(files)} rotation(s), skipped 0 existing" in text and "partial rotations dropped" in text
    assert main(args) == 0  # a rerun resumes: every finished rotation is kept
    assert f"written 0 rotation(s), skipped {len(files)} existing" in capsys.readouterr().out


def test_a_model_of_another_sensor_is_refused_naming_the_one_that_fits(real_data, tmp_path, capsys):
    rc = main(["upsample", str(real_data / "pcap" / "ouster_example.pcap"), "-o", str(tmp_path / "o"),
               "--model", "flash_small"])
    err = capsys.readouterr().err
    assert rc == 2 and "flash_small was trained for sensor kitti-tulip" in err
    assert "os1-64-1024 is the high-res sensor of tulip_tiny_os1-64: add --drop-beams 4" in err
    assert not (tmp_path / "o").exists()


def test_prepare_writes_the_projected_images_of_a_capture(real_data, tmp_path):
    """The independently decoded first rotation, projected on the rows of its rings (not the destaggered image)."""
    from flashsr.projection import project

    capture = real_data / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
    assert main(["prepare", str(capture), "--out", str(tmp_path / "p")]) == 0
    images = sorted((tmp_path / "p" / "OS-1-128_v2.3.0_1024x10_lb_n3").glob("*.npy"))
    assert len(images) == 3
    ref = np.fromfile(real_data / "ouster-os1-128" / "OS-1-128_v2.3.0_1024x10_lb_n3_frame0.bin",
                      np.float32).reshape(-1, 5)
    want = project(ref, open_capture(capture).sensor, rows=ref[:, 4].astype(np.int64)).range
    np.testing.assert_allclose(np.load(images[0]), want, rtol=0, atol=1e-5)
    assert json.loads((tmp_path / "p" / "prepare.json").read_text())["sensor"]["name"] == "os1-128-1024"


def test_figure_of_a_capture_rotation_that_is_not_there_is_refused(real_data, tmp_path, capsys):
    rc = main(["figure", str(real_data / "pcap" / "ouster_example.pcap"), "--rotation", "5", "--model",
               "bilinear_skip", "--out", str(tmp_path / "f.png")])
    assert rc == 2 and "has 1 complete rotation(s)" in capsys.readouterr().err
    assert not (tmp_path / "f.png").exists()


@pytest.mark.slow
@pytest.mark.parametrize("model, capture", [("tulip_tiny_os1-64", "ouster_example.pcap"),
                                            ("tulip_tiny_os1-128", "OS-1-128_v2.3.0_1024x10_lb_n3.pcap")])
def test_shipped_ouster_models_beat_linear_interpolation_on_real_frames(real_data, tmp_path, model, capture):
    """The acceptance bar of the per-sensor models: all four metrics against linear interpolation in metres, on
    the real frames of their sensor (rows 0::4 in, the full rotation projected on the rows of its rings as ground
    truth)."""
    out = tmp_path / "eval"
    assert main(["evaluate", "--model", model, "--compare", "bilinear", "--data", str(real_data / "pcap" / capture),
                 "--protocol", "tulip", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    ours, linear = (summary["results"][m]["tulip"]["mean"] for m in (model, "bilinear"))
    assert ours["mae"] < linear["mae"] and ours["cd"] < linear["cd"]
    assert ours["iou"] > linear["iou"] and ours["f1"] > linear["f1"]


def test_a_packet_bag_is_upsampled_onto_its_sensor_made_denser(real_data, tmp_path, capsys):
    src = real_data / "rosbag" / "nebula_vlp16"
    assert main(["upsample", str(src), "-o", str(tmp_path / "dense"), "--model", "bilinear_skip"]) == 0
    text = capsys.readouterr().out
    assert "4 messages copied, 4 clouds up-sampled onto /flashsr/points" in text
    from flashsr.sources import rosbag

    with AnyReader([tmp_path / "dense"]) as reader:  # decoded without flashsr
        conns = [c for c in reader.connections if c.topic == "/flashsr/points"]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    assert len(msgs) == 4 and all((m.point_step, m.is_bigendian) == (28, False) for m in msgs)
    up = Upsampler.from_name("bilinear_skip")
    for msg, sparse in zip(msgs, rosbag.iter_clouds(src)):
        assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "confidence", "ring", "time"]
        dense = np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 7)[:, :5]  # ring (uint16 + padding), time after
        assert len(dense) > 1.5 * len(sparse.points)
        np.testing.assert_array_equal(dense[: len(sparse.points), :4], sparse.points)  # the input, bit for bit
        assert (dense[: len(sparse.points), 4] == 1).all()
        target = target_sensor(up, sparse.sensor)
        np.testing.assert_array_equal(dense, up.upsample(sparse.points, sensor=target))
        assert_on_rays_of_predicted_rows(dense[len(sparse.points):], target, grid=False)  # the default placement
