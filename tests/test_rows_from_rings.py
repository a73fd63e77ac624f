"""Rows from rings (issue 22): where a scan comes with the lasers that measured it (capture rotations, bag packets,
a PointCloud2 ring field), those choose its rows, in upsample, stream, evaluate and prepare alike; elevations
only for scans without rings."""
import numpy as np
import pytest

from flashsr.infer import Upsampler, low_res_input
from flashsr.projection import point_rows, project
from flashsr.sources import open_capture

CAPTURES = [("hdl32_example.pcap", None), ("velodyne_example.pcap", None), ("velodyne_vlp16.pcap", "vlp16"),
            ("OS-1-32-G_v2.1.1_1024x10.pcap", None), ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", None),
            ("ouster_example.pcap", None)]
OUSTER_BAG = "rosbag/ouster_sdk_os0-128_512x10_raw.bag"


@pytest.mark.parametrize("name, sensor", CAPTURES, ids=[c[0] for c in CAPTURES])
def test_rings_are_the_elevation_rows_on_the_real_captures(real_data, name, sensor):
    """The rings are the sensor's rows: on the outdoor captures the elevation-derived rows agree for every Velodyne
    point and all but 29 of the 322,536 OS1-128 points (0.009 %, near ones)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # velodyne_vlp16.pcap: the product id the packets carry is overridden
        capture = open_capture(real_data / "pcap" / name, sensor=sensor)
        rotations = list(capture)
    rings = np.concatenate([r.rows for r in rotations])
    elevation = np.concatenate([point_rows(r.points, r.sensor) for r in rotations])
    assert rings.min() >= 0 and rings.max() == capture.sensor.beams - 1
    differ = int((rings != elevation).sum())
    assert differ == 0 if capture.kind == "velodyne" else differ <= 1e-4 * len(rings)


@pytest.fixture(scope="module")
def bag_cloud(real_data):
    """The first cloud of the indoor Ouster packet bag (median range 0.42 m)."""
    from flashsr.sources import rosbag

    return next(iter(rosbag.iter_clouds(real_data / OUSTER_BAG)))


def test_the_indoor_bag_rings_are_not_its_elevation_rows(bag_cloud):
    """Why elevations cannot stand in for rings: near points seen from the beams' origins sit on other rows."""
    differ = float(np.mean(bag_cloud.ring != point_rows(bag_cloud.points, bag_cloud.sensor)))
    assert differ > 0.4


def test_drop_beams_keeps_the_lasers_of_rows_0_mod_4_by_ring(bag_cloud):
    """``--drop-beams 4`` on a bag's packets keeps exactly the points of rings 0::4, at the rows of their rings."""
    up = Upsampler.from_name("bilinear_skip")
    sensor = bag_cloud.sensor
    rows = bag_cloud.rows(sensor, up.factor, up.offset, drop_beams=4)
    np.testing.assert_array_equal(rows, bag_cloud.ring)
    dense = up.upsample(bag_cloud.points, sensor=sensor, drop_beams=4, rows=rows)
    measured = dense[dense[:, -1] == 1.0, :4]
    np.testing.assert_array_equal(measured, bag_cloud.points[bag_cloud.ring % 4 == 0])
    points, image = low_res_input(bag_cloud.points, sensor, 4, 0, drop_beams=4, rows=rows)
    want = project(points, sensor.low_res(4), rows=bag_cloud.ring[bag_cloud.ring % 4 == 0] // 4).range
    np.testing.assert_array_equal(image.range, want)


def test_a_pointcloud2_ring_field_gives_rows_in_either_order(bag_cloud):
    """A driver's ring field (no decoded sensor) numbers lasers bottom first or top first: either gives the rows."""
    from dataclasses import replace

    sensor = bag_cloud.sensor
    top_first = replace(bag_cloud, sensor=None)
    bottom_first = replace(bag_cloud, sensor=None, ring=sensor.beams - 1 - bag_cloud.ring)
    for cloud in (top_first, bottom_first):
        np.testing.assert_array_equal(cloud.rows(sensor, 4, 0, drop_beams=4), bag_cloud.ring)
    assert replace(bag_cloud, sensor=None, ring=bag_cloud.ring + 1000).rows(sensor, 4, 0, 4) is None


def test_stream_and_upsample_keep_the_rings_0_mod_4_of_a_capture(real_data):
    """stream (``live``'s rotation up-sampler) and upsample (``upsample_batch`` with the rotation's rows) measure
    the same points: those of rings 0::4."""
    from flashsr.live import _RotationUpsampler

    rot = next(iter(open_capture(real_data / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap")))
    up = Upsampler.from_name("bilinear_skip")
    want = rot.points[rot.rows % 4 == 0]
    _, cloud = _RotationUpsampler(up, drop_beams=4).upsample(rot)
    measured = cloud.points[:, -1] == 1.0
    np.testing.assert_array_equal(cloud.points[measured, :4], want[:, :4])
    np.testing.assert_array_equal(cloud.ring[measured], want[:, 4])
    dense = up.upsample_batch([rot.points], sensor=rot.sensor, drop_beams=4, rows=[rot.rows])[0]
    np.testing.assert_array_equal(dense[dense[:, -1] == 1.0, :5], want)
