"""ROS bags in and out (flashsr.sources.rosbag): the real bags under ``<real data>/rosbag`` go in and come out with
every original message intact plus the up-sampled topic; Velodyne packets decode to nebula's reference clouds;
PointCloud2 layouts and the error cases come from small synthetic bags written in tmp_path."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree

from flashsr.infer import Upsampler, target_sensor
from flashsr.io import read_scan
from flashsr.projection import point_rows
from flashsr.sensors import get_sensor
from flashsr.sources import is_bag
from flashsr.sources import rosbag as rb

REAL_BAGS = {  # name: (cloud topic, clouds, default output topic)
    "embag_luminar_test.bag": ("/luminar_pointcloud", 5, "/luminar_pointcloud_upsampled"),
    "ouster_sdk_os0-128_512x10_raw.bag": ("/os_node0/lidar_packets", 1, "/os_node0/flashsr/points"),
    "nebula_vlp16": ("/velodyne_packets", 4, "/flashsr/points"),
    "nebula_vlp32": ("/sensing/lidar/front/velodyne_packets", 5, "/sensing/lidar/front/flashsr/points"),
}
#: VLP-16 rows (-15..15 deg, 2 deg apart) are rows 0::4 of this 64-row sensor: a cheap, real up-sampling setup.
VLP16_X4 = get_sensor("vlp16-x4")  # 16 real lasers as rows 0::4


@pytest.fixture(scope="module")
def bags(real_data: Path) -> Path:
    return real_data / "rosbag"


def _messages(path: Path) -> list[tuple[str, str, int, bytes]]:
    """Every message of a bag as (topic, type, bag time ns, raw bytes), in bag order."""
    with AnyReader([rb.bag_root(path)], default_typestore=rb._typestore()) as reader:
        return [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]


def _decoded(path: Path, topic: str) -> list:
    with AnyReader([rb.bag_root(path)], default_typestore=rb._typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]


# --- real bags ----------------------------------------------------------------------------------------------------

def _measured_rows_geometry(cloud, out: np.ndarray, factor: int = 4) -> None:
    """``out`` (x, y, z, intensity, confidence) is ``cloud`` with beams dropped to rows ``0::factor`` and
    up-sampled back: first the input points of the measured rows, bit-exactly, in their order and complete
    (their count per row is the input's; per ring too, where rings are the rows), confidence 1; then predicted
    points only, confidence in [0, 1], on the other rows, at most one per pixel."""
    sensor = cloud.sensor
    rows = point_rows(cloud.points, sensor)
    measured = cloud.points[(rows >= 0) & (rows % factor == 0)]
    n = len(measured)
    np.testing.assert_array_equal(out[:n, :4], measured)
    assert (out[:n, 4] == 1).all() and ((out[n:, 4] >= 0) & (out[n:, 4] < 1)).all() and len(out) > n
    per_row = np.bincount(point_rows(out[:n], sensor), minlength=sensor.beams)
    want = np.bincount(rows[rows % factor == 0], minlength=sensor.beams)
    np.testing.assert_array_equal(per_row, want)
    if (rows == cloud.ring).all():  # Velodyne: ring = row
        np.testing.assert_array_equal(np.bincount(cloud.ring[(rows % factor == 0)], minlength=sensor.beams), want)
    new_rows = point_rows(out[n:], sensor)
    assert (new_rows % factor != 0).mean() > 0.99  # the predicted rows, up to rounding at the emitters
    assert np.bincount(new_rows[new_rows >= 0], minlength=sensor.beams).max() <= sensor.width


@pytest.mark.real
@pytest.mark.parametrize("name", sorted(REAL_BAGS))
def test_real_bag_copied_intact_plus_upsampled_topic(bags: Path, tmp_path: Path, name: str):
    """Every message copied intact, plus one cloud per cloud up-sampled as ``flashsr upsample --drop-beams 4``
    does (rows 0::4 kept, bilinear_skip on the cloud's own sensor); Luminar has no beam layout and goes through
    unchanged (with confidence 1)."""
    topic, count, out_topic = REAL_BAGS[name]
    src, dst = bags / name, tmp_path / f"out_{name}"
    clouds = list(rb.iter_clouds(src))  # the only supported topic is found without topic=
    assert len(clouds) == count and all(len(c.points) > 1000 for c in clouds)

    def upsample(c):
        if c.sensor is None:
            return np.concatenate([c.points, np.ones((len(c.points), 1), np.float32)], 1)
        up = Upsampler.from_name("bilinear_skip", sensor=c.sensor)
        return up.upsample(c.points, sensor=target_sensor(up, c.sensor, drop_beams=4), drop_beams=4)

    report = rb.write_upsampled_bag(src, dst, topic, upsample)
    assert (report.clouds, report.out_topic, report.messages) == (count, out_topic, len(_messages(src)))
    assert rb.bag_format(dst) == rb.bag_format(src)
    out = _messages(dst)
    assert [m for m in out if m[0] != out_topic] == _messages(src)  # topic, type, time and bytes, in order
    added = [m for m in out if m[0] == out_topic]
    assert [m[1] for m in added] == [rb.POINTCLOUD2] * count
    assert [m[2] for m in added] == [c.timestamp_ns for c in clouds]
    for cloud, msg in zip(clouds, _decoded(dst, out_topic)):
        assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "confidence"]
        assert (rb._stamp_ns(msg.header), msg.header.frame_id) == (cloud.stamp_ns, cloud.frame_id)
        back = np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 5)  # independent of flashsr's decoder
        assert (msg.point_step, msg.width * msg.height, msg.is_bigendian) == (20, len(back), False)
        np.testing.assert_array_equal(rb._cloud_from_pointcloud2(msg, "out", 0, 0).points, back[:, :4])
        if cloud.sensor is None:
            np.testing.assert_array_equal(back, upsample(cloud))
        else:
            _measured_rows_geometry(cloud, back)


@pytest.mark.real
def test_real_header_stamps_and_frames(bags: Path):
    luminar = next(rb.iter_clouds(bags / "embag_luminar_test.bag"))
    assert (len(luminar.points), luminar.frame_id, luminar.ring) == (35707, "luminar_lidar", None)
    assert 0.0 < luminar.time_s.max() - luminar.time_s.min() < 0.1  # time_sec + time_nsec: one 88 ms sweep
    vlp16 = list(rb.iter_clouds(bags / "nebula_vlp16"))
    scans = _decoded(bags / "nebula_vlp16", "/velodyne_packets")
    assert [c.stamp_ns for c in vlp16] == [rb._stamp_ns(m.header) for m in scans]
    assert {c.frame_id for c in vlp16} == {"velodyne"} and vlp16[0].sensor.name == "vlp16-calib"
    assert set(np.unique(vlp16[0].ring)) <= set(range(16))


@pytest.mark.real
def test_ouster_packets_decode_to_one_frame(bags: Path):
    (cloud,) = rb.iter_clouds(bags / "ouster_sdk_os0-128_512x10_raw.bag")
    assert cloud.frame_id == "os_sensor" and cloud.ring.max() < 128
    assert 10_000 < len(cloud.points) <= 128 * 512
    assert np.isfinite(cloud.points).all() and np.linalg.norm(cloud.points[:, :3], axis=1).min() > 0


@pytest.mark.real
@pytest.mark.parametrize("name, median_m, p99_m", [("nebula_vlp16", 0.008, 0.04), ("nebula_vlp32", 0.010, 0.05)])
def test_velodyne_scans_match_nebula_reference(bags: Path, name: str, median_m: float, p99_m: float):
    """Nebula's own decoding of the scan whose bag time names the .pcd, against ours (velodyne_decoder).

    Measured (nearest-neighbour distances, both ways): VLP-16 14,816 points vs nebula's 14,831, median 5.2 mm, p99
    2.2 cm, max 6.6 cm, none of ours farther than 10 cm; VLP-32C 26,330 vs 26,216, median 6.5 mm, p99 2.8 cm, and 161
    of ours (0.6 %) farther than 10 cm: the points between -104.6 and -94.3 degrees azimuth, where nebula's cloud
    ends (its own cut/FOV setting) and the VelodyneScan message goes on. The rest is calibration (velodyne_decoder's
    bundled tables vs nebula's YAML: up to 2 cm in z near the sensor on the VLP-32C), range filters (nebula keeps
    0.5 m and up on the VLP-16, velodyne_decoder 0.1 m) and which of two equal dual returns each keeps, so points
    are compared by nearest neighbour with bounds just above the measured ones, not one by one.
    """
    pcd = next((bags / name).glob("*.pcd"))
    ref = read_scan(pcd)[:, :3].astype(np.float64)
    (cloud,) = [c for c in rb.iter_clouds(bags / name) if c.timestamp_ns == int(pcd.stem)]
    ours = cloud.points[:, :3].astype(np.float64)
    assert abs(len(ours) - len(ref)) < 0.01 * len(ref)
    dist, _ = cKDTree(ours).query(ref)
    assert np.median(dist) < median_m and np.percentile(dist, 99) < p99_m
    back, _ = cKDTree(ref).query(ours)
    assert np.median(back) < median_m and (back > 0.1).mean() < 0.01


@pytest.mark.real
def test_vlp16_bag_upsampled_by_an_interpolation(bags: Path, tmp_path: Path):
    up = Upsampler.from_name("bilinear_skip", sensor=VLP16_X4)
    report = rb.write_upsampled_bag(bags / "nebula_vlp16", tmp_path / "dense", "/velodyne_packets",
                                    lambda c: up.upsample(c.points))
    assert report.clouds == 4 and report.points_out > 1.5 * report.points_in
    sparse = [len(c.points) for c in rb.iter_clouds(bags / "nebula_vlp16")]
    dense = [m.width for m in _decoded(tmp_path / "dense", "/flashsr/points")]
    assert all(d > 1.5 * s for d, s in zip(dense, sparse)) and len(dense) == 4


@pytest.mark.real
def test_real_bag_to_mcap_and_back(bags: Path, tmp_path: Path):
    """No real MCAP bag exists: copy the VLP-16 bag into one, then run the MCAP path on it."""
    mcap_bag = tmp_path / "vlp16_mcap"
    with AnyReader([bags / "nebula_vlp16"], default_typestore=rb._typestore()) as reader:
        out = rb._McapOut(mcap_bag, reader)
        conns = {c.id: out.copy(c) for c in reader.connections}
        for conn, t, raw in reader.messages():
            out.write(conns[conn.id], t, raw)
        out.close()
    assert rb.bag_format(mcap_bag) == "mcap" and _messages(mcap_bag) == _messages(bags / "nebula_vlp16")
    rb.write_upsampled_bag(mcap_bag, tmp_path / "dense_mcap", None, lambda c: c.points)
    assert rb.bag_format(tmp_path / "dense_mcap") == "mcap"
    out_msgs = _messages(tmp_path / "dense_mcap")
    assert [m for m in out_msgs if m[0] != "/flashsr/points"] == _messages(mcap_bag)
    assert sum(m[0] == "/flashsr/points" for m in out_msgs) == 4


@pytest.mark.real
def test_luminar_has_no_beam_layout(bags: Path):
    assert not rb.beam_layout_known(bags / "embag_luminar_test.bag")
    assert rb.beam_layout_known(bags / "nebula_vlp16")


# --- synthetic PointCloud2 bags -----------------------------------------------------------------------------------

def _cloud_msg(store, table: np.ndarray, *, height: int = 1, bigendian: bool = False, point_step: int | None = None,
               row_pad: int = 0, frame: str = "lidar", stamp_ns: int = 1_700_000_000_123_456_789):
    """A PointCloud2 of ``store``'s flavour holding the structured array ``table`` (height x width points), with
    ``point_step`` bytes per point (padding after the fields) and ``row_pad`` bytes after each row."""
    kinds = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    names = table.dtype.names
    step = point_step or table.dtype.itemsize
    order = ">" if bigendian else "<"
    dtype = np.dtype({"names": names, "formats": [order + table.dtype[n].str[1:] for n in names],
                      "offsets": [table.dtype.fields[n][1] for n in names], "itemsize": step})
    packed = np.zeros(table.shape, dtype=dtype)
    for n in names:
        packed[n] = table[n]
    width = table.size // height
    rows = packed.view(np.uint8).reshape(height, width * step)
    data = np.concatenate([rows, np.full((height, row_pad), 0xAB, np.uint8)], axis=1).reshape(-1)
    types = store.types
    fields = [types["sensor_msgs/msg/PointField"](name=n, offset=table.dtype.fields[n][1],
                                                  datatype=kinds[table.dtype[n].str[1:]], count=1) for n in names]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header_type = types["std_msgs/msg/Header"]
    extra = {"seq": 7} if "seq" in header_type.__dataclass_fields__ else {}
    return types[rb.POINTCLOUD2](header=header_type(stamp=stamp, frame_id=frame, **extra), height=height,
                                 width=width, fields=fields, is_bigendian=bigendian, point_step=step,
                                 row_step=width * step + row_pad, data=data, is_dense=False)


def _write_bag(fmt: str, path: Path, messages: dict[str, list]) -> Path:
    """A bag of format ``fmt`` with PointCloud2 ``messages`` per topic (built by ``_cloud_msg`` with the store of
    :func:`_store`), one message every 100 ms, plus a std_msgs/String topic ``/chatter``."""
    store = _store(fmt)
    string = store.types["std_msgs/msg/String"](data="hello")
    items = [(t, rb.POINTCLOUD2, m) for t, msgs in messages.items() for m in msgs] + [("/chatter", rb.STRING, string)]
    ser = store.serialize_ros1 if fmt == "ros1" else store.serialize_cdr
    topics = {t: typ for t, typ, _ in items}
    if fmt == "mcap":
        writer = rb._McapOut(path, None)
        conns = {t: writer._channel(t, typ, store.generate_msgdef(typ, ros_version=2)[0], "")
                 for t, typ in topics.items()}
    else:
        writer = Ros1Writer(path) if fmt == "ros1" else rb._ros2_writer(path)
        writer.open()
        conns = {t: writer.add_connection(t, typ, typestore=store) for t, typ in topics.items()}
    write = writer.write
    for i, (topic, typ, msg) in enumerate(items):
        write(conns[topic], 1_000_000_000 + i * 100_000_000, bytes(ser(msg, typ)))
    writer.close()
    return path


def _store(fmt: str):
    return get_typestore(Stores.ROS1_NOETIC) if fmt == "ros1" else get_typestore(Stores.ROS2_HUMBLE)


def _bag_path(tmp_path: Path, fmt: str, name: str = "in") -> Path:
    return tmp_path / (f"{name}.bag" if fmt == "ros1" else name)


def _xyz(n: int, dtype: str = "f4") -> np.ndarray:
    rng = np.random.default_rng(n)
    table = np.zeros(n, dtype=[("x", dtype), ("y", dtype), ("z", dtype)])
    for c in "xyz":
        table[c] = rng.uniform(-20, 20, n)
    return table


FORMATS = ["ros1", "sqlite3", "mcap"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_synthetic_roundtrip_every_format(tmp_path: Path, fmt: str):
    store = _store(fmt)
    table = _xyz(50)
    src = _write_bag(fmt, _bag_path(tmp_path, fmt), {"/points": [_cloud_msg(store, table)] * 3})
    assert rb.bag_format(src) == fmt and rb.list_topics(src)["/points"] == rb.POINTCLOUD2
    dst = _bag_path(tmp_path, fmt, "out")
    report = rb.write_upsampled_bag(src, dst, None, lambda c: np.concatenate([c.points, c.points + 1]))
    assert (report.clouds, report.points_in, report.points_out) == (3, 150, 300)
    out = _messages(dst)
    assert [m for m in out if m[0] != "/points_upsampled"] == _messages(src)
    (first, *_) = _decoded(dst, "/points_upsampled")
    assert first.header.frame_id == "lidar" and rb._stamp_ns(first.header) == 1_700_000_000_123_456_789
    assert getattr(first.header, "seq", 7) == 7
    got = rb._cloud_from_pointcloud2(first, "out", 0, 0).points
    np.testing.assert_array_equal(got[:50, :3], np.stack([table[c] for c in "xyz"], 1))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


@pytest.mark.parametrize("bigendian", [False, True])
def test_float64_xyz_int_intensity_padding_and_byte_order(tmp_path: Path, bigendian: bool):
    table = np.zeros(20, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "u2"), ("ring", "u1"),
                                ("t", "u4")])
    table["x"], table["y"], table["z"] = np.arange(20) + 0.1, -np.arange(20.0), 1e-3 * np.arange(20)
    table["intensity"], table["ring"], table["t"] = np.arange(20) * 1000, np.arange(20) % 16, np.arange(20) * 1000
    msg = _cloud_msg(_store("sqlite3"), table, bigendian=bigendian, point_step=48, row_pad=5)
    src = _write_bag("sqlite3", tmp_path / "in", {"/points": [msg]})
    (cloud,) = rb.iter_clouds(src, "/points")
    np.testing.assert_allclose(cloud.points[:, 0], table["x"], rtol=1e-6)
    np.testing.assert_array_equal(cloud.points[:, 3], table["intensity"].astype(np.float32))
    np.testing.assert_array_equal(cloud.ring, table["ring"])
    np.testing.assert_allclose(cloud.time_s - cloud.stamp_ns * 1e-9, table["t"] * 1e-9, atol=1e-6)


def test_organised_cloud_with_nans_is_flattened_and_nans_dropped(tmp_path: Path):
    table = _xyz(12).reshape(3, 4)
    table["x"][1, 2] = np.nan
    table["z"][2, 0] = np.inf
    msg = _cloud_msg(_store("ros1"), table.reshape(-1), height=3, point_step=16, row_pad=8)
    src = _write_bag("ros1", tmp_path / "in.bag", {"/points": [msg]})
    (cloud,) = rb.iter_clouds(src)
    keep = np.ones(12, bool)
    keep[[6, 8]] = False
    np.testing.assert_array_equal(cloud.points[:, 1], table["y"].reshape(-1)[keep])
    assert cloud.ring is None and cloud.time_s is None and (cloud.points[:, 3] == 0).all()


# --- errors -------------------------------------------------------------------------------------------------------

def test_missing_topic_lists_the_topics(tmp_path: Path):
    src = _write_bag("ros1", tmp_path / "in.bag", {"/points": [_cloud_msg(_store("ros1"), _xyz(5))]})
    with pytest.raises(rb.BagError, match=r"in\.bag: no topic '/velodyne_points' \(topics: /chatter .*/points"):
        list(rb.iter_clouds(src, "/velodyne_points"))
    with pytest.raises(rb.BagError, match="unsupported type std_msgs/msg/String"):
        list(rb.iter_clouds(src, "/chatter"))


def test_ambiguous_and_absent_cloud_topics(tmp_path: Path):
    msg = _cloud_msg(_store("ros1"), _xyz(5))
    two = _write_bag("ros1", tmp_path / "two.bag", {"/a": [msg], "/b": [msg]})
    with pytest.raises(rb.BagError, match=r"2 cloud topics \(/a, /b\); choose one"):
        list(rb.iter_clouds(two))
    none = _write_bag("ros1", tmp_path / "none.bag", {})
    with pytest.raises(rb.BagError, match="no supported cloud topic"):
        rb.write_upsampled_bag(none, tmp_path / "out.bag", None, lambda c: c.points)


def test_missing_xyz_fields(tmp_path: Path):
    table = np.zeros(5, dtype=[("x", "f4"), ("y", "f4"), ("intensity", "f4")])
    src = _write_bag("sqlite3", tmp_path / "in", {"/points": [_cloud_msg(_store("sqlite3"), table)]})
    with pytest.raises(rb.BagError, match=r"/points message 0: PointCloud2 has no z field \(fields: x, y, intensity"):
        list(rb.iter_clouds(src))


@pytest.mark.real
def test_truncated_and_corrupt_bags(bags: Path, tmp_path: Path):
    cut = tmp_path / "cut.bag"
    cut.write_bytes((bags / "embag_luminar_test.bag").read_bytes()[:2_000_000])
    with pytest.raises(rb.BagError, match=r"cut\.bag: unreadable or corrupt bag"):
        list(rb.iter_clouds(cut))
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(rb.BagError, match="not a ROS 1 bag"):
        rb.list_topics(junk)
    folder = tmp_path / "cut_vlp16"
    folder.mkdir()
    (folder / "metadata.yaml").write_bytes((bags / "nebula_vlp16" / "metadata.yaml").read_bytes())
    db3 = next((bags / "nebula_vlp16").glob("*.db3"))
    (folder / db3.name).write_bytes(db3.read_bytes()[:300_000])
    with pytest.raises(rb.BagError, match="cut_vlp16: .*corrupt"):
        list(rb.iter_clouds(folder))
    with pytest.raises(rb.BagError, match="cut_vlp16: .*corrupt"):
        rb.write_upsampled_bag(folder, tmp_path / "out", None, lambda c: c.points)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.bag", "cut_vlp16", "junk.bag"]


@pytest.mark.real
def test_ros2_bag_without_metadata_is_an_error_naming_the_db3(bags: Path, tmp_path: Path):
    """A bag folder whose metadata.yaml is lost is a bag that cannot be opened, not a folder of scans (its stray
    .pcd would be up-sampled instead): the error names the .db3 and the command that rebuilds the metadata."""
    folder = tmp_path / "vlp16"
    folder.mkdir()
    for f in (bags / "nebula_vlp16").iterdir():
        if f.name != "metadata.yaml":
            shutil.copyfile(f, folder / f.name)
    db3 = next(folder.glob("*.db3"))
    for path in (folder, db3):
        assert rb.bag_root(path) == folder and is_bag(path)
        with pytest.raises(rb.BagError, match=rf"{db3}: a ROS 2 bag without its metadata.yaml.*"
                                              rf"ros2 bag reindex {folder}"):
            rb.list_topics(path)
    assert sorted(p.name for p in folder.iterdir()) == sorted(p.name for p in (bags / "nebula_vlp16").iterdir()
                                                              if p.name != "metadata.yaml")


def test_refuses_input_as_output_existing_output_and_nesting(tmp_path: Path):
    src = _write_bag("ros1", tmp_path / "in.bag", {"/points": [_cloud_msg(_store("ros1"), _xyz(5))]})
    (tmp_path / "link.bag").symlink_to(src)
    before = src.read_bytes()
    for dst in (src, tmp_path / "link.bag"):
        with pytest.raises(rb.BagError, match="would replace the input"):
            rb.write_upsampled_bag(src, dst, None, lambda c: c.points, overwrite=True)
    (tmp_path / "out.bag").write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="out.bag: exists"):
        rb.write_upsampled_bag(src, tmp_path / "out.bag", None, lambda c: c.points)
    assert (tmp_path / "out.bag").read_bytes() == b"keep me"
    rb.write_upsampled_bag(src, tmp_path / "out.bag", None, lambda c: c.points, overwrite=True)
    assert rb.bag_format(tmp_path / "out.bag") == "ros1"
    folder = _write_bag("sqlite3", tmp_path / "ros2", {"/points": [_cloud_msg(_store("sqlite3"), _xyz(5))]})
    with pytest.raises(rb.BagError, match="must not contain or lie inside"):
        rb.write_upsampled_bag(folder, folder / "out", None, lambda c: c.points)
    rb.write_upsampled_bag(folder, tmp_path / "ros2_out", None, lambda c: c.points)
    rb.write_upsampled_bag(folder, tmp_path / "ros2_out", None, lambda c: c.points[:2], overwrite=True)  # folder replaced
    assert [m.width for m in _decoded(tmp_path / "ros2_out", "/points_upsampled")] == [2]
    assert src.read_bytes() == before


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failure_midway_leaves_no_partial_bag(tmp_path: Path, error: type[BaseException]):
    msg = _cloud_msg(_store("sqlite3"), _xyz(5))
    src = _write_bag("sqlite3", tmp_path / "in", {"/points": [msg] * 3})
    calls = []

    def fail_on_second(cloud: rb.BagCloud) -> np.ndarray:
        calls.append(1)
        if len(calls) == 2:
            raise error("stop")
        return cloud.points

    with pytest.raises(error):
        rb.write_upsampled_bag(src, tmp_path / "out", None, fail_on_second)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def test_out_topic_option_and_clash(tmp_path: Path):
    src = _write_bag("ros1", tmp_path / "in.bag", {"/points": [_cloud_msg(_store("ros1"), _xyz(5))]})
    rb.write_upsampled_bag(src, tmp_path / "a.bag", "/points", lambda c: c.points, out_topic="/dense")
    assert rb.list_topics(tmp_path / "a.bag")["/dense"] == rb.POINTCLOUD2
    with pytest.raises(rb.BagError, match="output topic '/chatter' exists"):
        rb.write_upsampled_bag(src, tmp_path / "b.bag", "/points", lambda c: c.points, out_topic="/chatter")


def test_definitions_and_qos_of_every_rosbags_version():
    """rosbags 0.9 gives a connection's definition and QoS as text; 0.10 and later as a MessageDefinition (format,
    data) and a list of Qos: both come out as the text a bag stores."""
    from types import SimpleNamespace

    text = "std_msgs/Header header\n"
    assert rb._msgdef_text(SimpleNamespace(msgdef=text)) == text
    assert rb._msgdef_text(SimpleNamespace(msgdef=SimpleNamespace(format=1, data=text))) == text
    assert rb._msgdef_text(SimpleNamespace(msgdef=None)) == ""
    assert rb._qos_text("- history: 1\n  depth: 10") == "- history: 1\n  depth: 10"
    assert rb._qos_text([]) == ""


# --- CLI and LAS --------------------------------------------------------------------------------------------------

@pytest.mark.real
def test_cli_bag_in_bag_out(bags: Path, tmp_path: Path, capsys):
    from flashsr.cli import main

    sensor = tmp_path / "vlp16_x4.yaml"
    sensor.write_text(yaml.safe_dump(VLP16_X4.to_dict()))
    out = tmp_path / "dense"
    args = ["upsample", str(bags / "nebula_vlp16"), "--topic", "/velodyne_packets", "-o", str(out),
            "--model", "bilinear_skip", "--sensor", str(sensor), "--out-topic", "/dense"]
    assert main(args) == 0
    assert "4 messages copied, 4 clouds up-sampled onto /dense" in capsys.readouterr().out
    assert rb.list_topics(out) == {"/velodyne_packets": rb.VELODYNE_SCAN, "/dense": rb.POINTCLOUD2}
    assert main(args) == 2 and "exists" in capsys.readouterr().err  # no --overwrite


@pytest.mark.real
def test_cli_refuses_luminar_without_sensor(bags: Path, tmp_path: Path, capsys):
    from flashsr.cli import main

    out = tmp_path / "dense.bag"
    assert main(["upsample", str(bags / "embag_luminar_test.bag"), "-o", str(out), "--model", "bilinear_skip"]) == 2
    err = capsys.readouterr().err
    assert "without a ring field" in err and "--sensor FILE.yaml" in err and not out.exists()
    assert main(["upsample", str(bags / "embag_luminar_test.bag"), "--topic", "/base_scan", "-o", str(out),
                 "--model", "bilinear_skip", "--sensor", "kitti-tulip"]) == 2
    assert "unsupported type sensor_msgs/msg/LaserScan" in capsys.readouterr().err


def test_write_scan_las(tmp_path: Path):
    import laspy
    from flashsr.io import write_scan

    pts = np.random.default_rng(1).uniform(-60, 60, (500, 5)).astype(np.float32)
    pts[:, 3] = np.abs(pts[:, 3])
    las = laspy.read(write_scan(tmp_path / "a.las", pts))
    np.testing.assert_allclose(np.stack([las.x, las.y, las.z], 1), pts[:, :3], atol=1e-4)
    np.testing.assert_array_equal(las.intensity, np.round(pts[:, 3]).astype(np.uint16))
    np.testing.assert_array_equal(np.asarray(las.extra0), pts[:, 4])
    if not laspy.LazBackend.detect_available():
        with pytest.raises(ValueError, match="laz"):
            write_scan(tmp_path / "a.laz", pts)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.las"]
