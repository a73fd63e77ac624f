"""Output bags as ROS drivers publish clouds (``flashsr.sources.driver_fields``, ``flashsr upsample BAG``): the
Ouster cloud labelled with the frame its points are in (checked against ouster-sdk's ``XYZLut``), ``ring`` and
``time`` fields on every point, the organised option, and the sensor-fit check of PointCloud2 inputs."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Ros1Writer

from flashsr.cli import main
from flashsr.projection import point_rows
from flashsr.sensors import get_sensor
from flashsr.sources import rosbag as rb
from flashsr.sources.driver_fields import dense_fields, organise

pytestmark = pytest.mark.real
OUSTER_BAG = "ouster_sdk_os0-128_512x10_raw.bag"


@pytest.fixture(scope="module")
def bags(real_data: Path) -> Path:
    return real_data / "rosbag"


def _out_messages(path: Path, suffix: str = "flashsr/points") -> list:
    with AnyReader([rb.bag_root(path)], default_typestore=rb._typestore()) as reader:
        conns = [c for c in reader.connections if c.topic.endswith(suffix)]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]


def _sdk_points(bag: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ouster-sdk alone: the bag's one frame as (points (N, 3) in the sensor frame, row (N,), lidar_to_sensor)."""
    from ouster.sdk import core

    with AnyReader([bag]) as reader:
        meta = next(reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()
                    if c.topic.endswith("metadata"))
        conns = [c for c in reader.connections if c.topic.endswith("lidar_packets")]
        payloads = [reader.deserialize(raw, c.msgtype).buf.tobytes() for c, _, raw in reader.messages(conns)]
    info = core.SensorInfo(meta)
    fmt, batcher, frame = core.PacketFormat(info), core.FrameBatcher(info), core.LidarFrame(info)
    for data in payloads:
        packet = core.LidarPacket(fmt)
        packet.buf[:] = np.frombuffer(data, np.uint8)
        if batcher.batch(packet, frame):
            break
    rng = frame.field(core.ChanField.RANGE)
    rows, _ = np.nonzero(rng > 0)
    return core.XYZLut(info)(rng)[rng > 0], rows, np.asarray(info.lidar_to_sensor_transform)


def test_ouster_output_is_in_the_frame_it_is_labelled(bags, tmp_path):
    out = tmp_path / "dense.bag"
    assert main(["upsample", str(bags / OUSTER_BAG), "-o", str(out), "--model", "bilinear_skip",
                 "--drop-beams", "4"]) == 0
    (msg,) = _out_messages(out)
    assert msg.header.frame_id == "os_sensor"
    (cloud,) = rb.iter_clouds(out, "/os_node0/flashsr/points")
    sdk_xyz, sdk_rows, lidar_to_sensor = _sdk_points(bags / OUSTER_BAG)
    assert not np.allclose(lidar_to_sensor, np.eye(4))  # the two frames differ: the label matters
    measured = cloud.points[:, -1] == 1.0
    got = cloud.points[measured, :3].astype(np.float64)
    index = {tuple(p): r for p, r in zip(np.round(sdk_xyz, 3), sdk_rows)}
    rows = [index.get(tuple(p)) for p in np.round(got, 3)]
    assert None not in rows  # every measured output point is one of the SDK's sensor-frame points
    assert np.array_equal(cloud.ring[measured], rows)  # ...on its laser


def test_vlp16_output_carries_ring_and_time(bags, tmp_path):
    out = tmp_path / "dense"
    assert main(["upsample", str(bags / "nebula_vlp16"), "-o", str(out), "--model", "tulip_tiny_vlp16"]) == 0
    sources = list(rb.iter_clouds(bags / "nebula_vlp16"))
    dense = list(rb.iter_clouds(out, "/flashsr/points"))
    msg = _out_messages(out)[0]
    assert [(f.name, f.datatype) for f in msg.fields][-2:] == [("ring", 4), ("time", 7)]  # uint16, float32
    for src, got in zip(sources, dense, strict=True):
        n, sensor = len(src.points), src.sensor.high_res(4)
        np.testing.assert_array_equal(got.points[:n], src.points)
        np.testing.assert_array_equal(got.ring[:n], src.ring * 4)
        assert np.array_equal(got.ring[n:], point_rows(got.points[n:], sensor)) and (got.ring[n:] % 4 != 0).all()
        rel = got.time_s - got.stamp_ns * 1e-9
        np.testing.assert_allclose(rel[:n], src.time_s - src.time_s.min(), atol=2e-6)
        assert 0.0 <= rel.min() and rel.max() <= rel[:n].max() + 1e-6 <= 0.11  # a 10 Hz rotation


def test_dense_fields_time_of_predicted_points_follows_their_column():
    sensor = get_sensor("vlp16").high_res(4)
    az = np.radians([10.0, 10.0, 100.0])
    el = np.radians([-15.0, -13.0, -15.0])  # rows 0, 4, 0
    xyz = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1) * 10
    predicted_el = np.radians(-14.5)  # row 1, at the first column
    p = np.array([[np.cos(predicted_el) * np.cos(az[0]), np.cos(predicted_el) * np.sin(az[0]), np.sin(predicted_el)]])
    dense = np.concatenate([np.c_[xyz, np.zeros(3), np.ones(3)], np.c_[p * 10, [[0, 0.8]]]]).astype(np.float32)
    fields = dense_fields(dense, 3, np.array([0, 1, 0]), np.array([5.0, 5.002, 5.03]), sensor, 4)
    assert fields.ring.tolist() == [0, 4, 0, 1]
    np.testing.assert_allclose(fields.time_s, [0.0, 0.002, 0.03, 0.001], atol=1e-6)  # the column's mean
    points, times, ring = organise(fields)
    assert points.shape == (64 * sensor.width, 5) and np.isnan(points[:, 0]).sum() == 64 * sensor.width - 4
    assert ring.reshape(64, -1)[:, 0].tolist() == list(range(64))
    with pytest.raises(ValueError, match="3 measured points but 2 rings"):
        dense_fields(dense, 3, np.array([0, 1]), None, sensor, 4)


def test_organised_output(bags, tmp_path):
    out = tmp_path / "organised"
    assert main(["upsample", str(bags / "nebula_vlp16"), "-o", str(out), "--model", "tulip_tiny_vlp16",
                 "--organized"]) == 0
    msg = _out_messages(out)[0]
    sensor = get_sensor("vlp16-calib").high_res(4)
    assert (msg.height, msg.width, msg.is_dense) == (64, sensor.width, False)
    assert msg.row_step == msg.point_step * msg.width and len(msg.data) == msg.row_step * msg.height
    flat = next(rb.iter_clouds(out, "/flashsr/points"))  # the reader drops the NaN pixels
    ring = flat.ring
    assert ring.min() >= 0 and ring.max() < 64 and len(flat.points) > 14_000


def test_organised_needs_a_bag(tmp_path, capsys):
    assert main(["upsample", "scan.bin", "-o", str(tmp_path / "o"), "--model", "bilinear_skip", "--organized"]) == 2
    assert "--organized applies to ROS bag inputs only" in capsys.readouterr().err


def test_pointcloud2_of_another_sensor_is_refused(bags, tmp_path, capsys):
    """A VLP-16's clouds as PointCloud2 with a ring field, up-sampled with the KITTI model: refused, as the same
    points in a scan file are (the model's sensor is not the cloud's)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    src = next(rb.iter_clouds(bags / "nebula_vlp16"))
    msg = rb.points_to_pointcloud2(store, src.points, src.stamp_ns, "velodyne", ring=src.ring.astype(np.uint16))
    path = tmp_path / "vlp16_points.bag"
    with Ros1Writer(path) as writer:
        conn = writer.add_connection("/velodyne_points", rb.POINTCLOUD2, typestore=store)
        writer.write(conn, src.stamp_ns, bytes(store.serialize_ros1(msg, rb.POINTCLOUD2)))
    assert main(["upsample", str(path), "-o", str(tmp_path / "out.bag"), "--model", "tulip_tiny"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: cloud 0 of its cloud topic: 67% of its points lie outside the vertical "
                          "field of view of sensor kitti-tulip/4") and err.count("\n") == 1, err
    assert not (tmp_path / "out.bag").exists()
