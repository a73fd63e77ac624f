"""ROS bags in and out, without a ROS installation (``rosbags``; ``mcap`` for writing ROS 2 MCAP bags).

Formats: ROS 1 ``.bag`` files, ROS 2 bag folders (``metadata.yaml`` plus ``.db3`` sqlite3 or ``.mcap`` storage; a
path to the ``.db3``/``.mcap``/``metadata.yaml`` inside one means its folder; rosbags 0.9.23 opens no bare ``.mcap``
without its ``metadata.yaml``). Readable topics, one cloud per message (Ouster: per frame):

- ``sensor_msgs/PointCloud2``: any field layout (x/y/z float32 or float64, intensity of any numeric type, also
  ``reflectivity``/``i``; ``ring``/``channel``; per-point time, see :func:`_point_times`), organised or not,
  either byte order, padding inside ``point_step`` and after each row. Points with a NaN/Inf coordinate are dropped.
- ``velodyne_msgs/VelodyneScan``: **one message is one rotation**, decoded with ``velodyne_decoder`` directly
  (model from the packets' factory bytes; ``sensor`` from :data:`flashsr.sources.velodyne.MODELS`). The driver that
  recorded the bag chose the scan boundaries (nebula's VLP-32C scans start near 270 degrees), while
  :func:`flashsr.sources.velodyne.decode_packets` re-cuts a stream at its own boundaries and drops the partial
  rotation at the end of its input: fed one message it would return nothing or another cut, and the output cloud
  must keep its message's header stamp.
- ``ouster_ros/PacketMsg`` (also ``ouster_sensor_msgs/PacketMsg``) lidar packets, decoded by
  :func:`flashsr.sources.ouster.decode_packets` with the metadata JSON of the bag's ``std_msgs/String`` topic whose
  name ends in ``metadata`` (the one beside the packet topic first). PacketMsg has no header: a frame's cloud gets
  the bag time of the packet after which the decoder returned it, as stamp and bag time, and frame ``os_sensor``
  (ouster-ros' sensor frame: the decoder's ``XYZLut`` applies the metadata's lidar-to-sensor transform, so the
  points are in that frame, not in ``os_lidar``; tested against ouster-sdk on the shared bag). Topics with ``imu`` in the name are IMU packets and not offered.

ROS 2 bags from before Iron carry no message definitions; the ``velodyne_msgs`` and Ouster packet types are
registered on top of the Humble types here, so they decode without ROS.

Writing (:func:`write_upsampled_bag`): a new bag of the input's format (ROS 1 -> ROS 1, sqlite3 -> sqlite3, MCAP ->
MCAP) holding every original connection and message unchanged (raw bytes, bag timestamps, QoS/caller id/latching;
ROS 1 chunk and ROS 2 message compression kept; ROS 2 metadata written as version 8; MCAP ``publish_time`` = bag
time), plus one ``sensor_msgs/PointCloud2`` per cloud (fields x, y, z, intensity, confidence float32, then
``ring`` uint16 and ``time`` float32 s from the rotation's start where the up-sampler gives them
(:mod:`flashsr.sources.driver_fields`); unorganised, or organised with ``organised=True``; little-endian) with the
source message's header stamp and frame_id, right after its source message (same bag
time). ``upsample_fn`` gets each :class:`BagCloud`. Output topic: ``<topic>_upsampled``
for PointCloud2 topics; for packet topics ``<namespace>/flashsr/points`` (``/velodyne_packets`` ->
``/flashsr/points``, ``/os_node0/lidar_packets`` -> ``/os_node0/flashsr/points``), so that two lidars in one bag get
two topics. The bag is written under a temporary name beside ``dst`` and renamed at the end: an error or Ctrl-C
leaves no partial bag. The input is never written; ``dst`` must not be, contain or lie inside ``src``.

Sensors without rows (decision): a PointCloud2 without a ``ring``/``channel`` field (the Luminar bag: forward-facing,
two lasers, unorganised) is read as points like any other, but flashsr has no beam table for it, so no row layout to
up-sample; :func:`beam_layout_known` says so and ``flashsr upsample`` then refuses it unless ``--sensor FILE.yaml``
describes the high-res layout to project onto. There is no silent fallback (a guessed layout gives wrong points).

rosbags versions: every one from 0.9.23 (ouster-sdk 1.0's pin) to 0.11 reads and writes the same bags; where their
interfaces differ the feature is detected, not the version ("rosbags 0.9 to 0.11" below).

Problems raise :class:`BagError` (a ``ValueError``) naming the bag and the problem: no such topic (the topics are
listed), an ambiguous topic, a ROS 2 bag folder whose ``metadata.yaml`` is missing (naming its ``.db3`` and
``ros2 bag reindex FOLDER``, which rebuilds it), a truncated or corrupt bag, a PointCloud2 without x/y/z, an
unsupported message type.
"""
from __future__ import annotations

import inspect
import os
import shutil
import sqlite3
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Literal

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection, ConnectionExtRosbag1
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from flashsr.errors import first_line as _reason
from flashsr.io import ScanFileError, point_records, same_path
from flashsr.sources.driver_fields import DenseCloud, organise
from flashsr.sensors import Sensor, get_sensor
from flashsr.sources import bag_root, ros2_storage

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
OUSTER_PACKETS = ("ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg")
STRING = "std_msgs/msg/String"
SUPPORTED_TYPES = (POINTCLOUD2, VELODYNE_SCAN, *OUSTER_PACKETS)
BagFormat = Literal["ros1", "sqlite3", "mcap"]

_EXTRA_TYPES = {
    VELODYNE_SCAN: "std_msgs/Header header\nVelodynePacket[] packets\n",
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    **{name: "uint8[] buf\n" for name in OUSTER_PACKETS},
}
_OUSTER_FRAME = "os_sensor"
_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # sensor_msgs/PointField
_INTENSITY = ("intensity", "reflectivity", "i")
_RING = ("ring", "channel")
_TIME = ("t", "time", "time_stamp", "timestamp", "time_offset")
_READ_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, sqlite3.Error, struct.error, EOFError, OSError,
                KeyError, IndexError, AssertionError)


class BagError(ScanFileError):
    """A bag that cannot be used; the message names the bag and the problem (``BagError(path, problem)``)."""


@dataclass(frozen=True)
class BagCloud:
    """One cloud read from a bag.

    Attributes:
        points: ``(N, 4)`` float32 x, y, z metres (sensor frame), intensity (the sensor's unit; 0 when absent).
        ring: ``(N,)`` int32 laser index, or None when the message has none (Luminar).
        time_s: ``(N,)`` float64 absolute point times in seconds, or None.
        stamp_ns: header stamp of the source message (ns since the epoch; for Ouster packets the bag time).
        frame_id: header frame of the source message.
        timestamp_ns: bag (receive) time of the source message, ns.
        index: 0-based cloud number on the topic.
        msgtype: the source message type, e.g. ``"sensor_msgs/msg/PointCloud2"``.
        sensor: the flashsr sensor of decoded packets where one is built in, else None.
        seq: ROS 1 header sequence number of the source (its cloud index where it has none).
    """

    points: np.ndarray
    ring: np.ndarray | None
    time_s: np.ndarray | None
    stamp_ns: int
    frame_id: str
    timestamp_ns: int
    index: int
    msgtype: str
    sensor: Sensor | None = None
    seq: int = 0

    def rows(self, target: Sensor, factor: int, offset: int = 0, drop_beams: int | None = None
             ) -> np.ndarray | None:
        """``(N,)`` int64 row of each point on the cloud's own sensor (with ``drop_beams`` the high-res
        ``target``, else ``target.low_res(factor, offset)``) from its rings, for
        :meth:`flashsr.infer.Upsampler.upsample`; None where rows must come from elevations (no ring field).

        Decoded packets number their rings as the rows of :attr:`sensor` (:attr:`flashsr.sources.Rotation.rows`).
        A PointCloud2's rings are the driver's laser numbers in elevation order, bottom first (velodyne_pointcloud)
        or top first (ouster-ros): the order is read from the cloud (the mean elevation of its lowest and highest
        ring); rings numbering more lasers than the sensor has are not its rows (None)."""
        if self.ring is None or not len(self.ring):
            return None
        ring = self.ring.astype(np.int64)
        if self.sensor is not None:
            return ring
        beams = target.beams if drop_beams else target.low_res(factor, offset).beams
        top, bottom = int(ring.max()), int(ring.min())
        if top >= beams or bottom < 0:
            return None
        z, dist = self.points[:, 2].astype(np.float64), np.hypot(self.points[:, 0], self.points[:, 1])
        elev = np.arctan2(z, dist)
        bottom_first = elev[ring == top].mean() > elev[ring == bottom].mean()
        return ring if bottom_first == (target.row0 == "bottom") else beams - 1 - ring


@dataclass
class BagReport:
    """Outcome of :func:`write_upsampled_bag`: the bag written, messages copied, clouds added and their sizes."""

    path: Path
    out_topic: str
    messages: int = 0
    clouds: int = 0
    points_in: int = 0
    points_out: int = 0


# --- opening ------------------------------------------------------------------------------------------------------

def bag_format(path: "str | Path") -> BagFormat:
    """``"ros1"``, ``"sqlite3"`` or ``"mcap"``; raises :class:`BagError` for a path that is no bag."""
    root = bag_root(path)
    meta = root / "metadata.yaml"
    if root.is_dir():
        if not meta.is_file():
            storage = ros2_storage(root)
            if storage:
                more = f" (and {len(storage) - 1} more .db3)" if len(storage) > 1 else ""
                raise BagError(storage[0], f"a ROS 2 bag without its metadata.yaml{more}: {root} has none, and it is "
                                           f"needed to open the bag; rebuild it with ROS 2's 'ros2 bag reindex {root}' "
                                           "or put the bag's original metadata.yaml back beside the .db3")
            raise BagError(root, "not a ROS 2 bag folder (no metadata.yaml)")
        text = meta.read_text(errors="replace")
        return "mcap" if "storage_identifier: mcap" in text else "sqlite3"
    if not root.is_file():
        raise BagError(root, "no such bag")
    with root.open("rb") as f:
        if f.read(13) != b"#ROSBAG V2.0\n":
            raise BagError(root, "not a ROS 1 bag (no '#ROSBAG V2.0' signature)")
    return "ros1"


# --- rosbags 0.9 to 0.11 -------------------------------------------------------------------------------------------
# ouster-sdk pins rosbags 0.9.23; without it pip installs the newest. Where the two differ, the feature is detected
# (not the version string): 0.10 made a connection's definition a MessageDefinition (format, data) and its ROS 2 QoS
# a list of Qos (0.9: both text), and its ROS 2 writer asks for the metadata version it writes.

def _msgdef_text(conn) -> str:
    """The message definition of connection ``conn`` as the text a bag stores (``""`` when the bag has none)."""
    return getattr(conn.msgdef, "data", conn.msgdef) or ""


def _qos_text(qos) -> str:
    """Offered QoS profiles (text, or rosbags >= 0.10's list of ``Qos``) as rosbag2 metadata version 8 text."""
    if isinstance(qos, str):
        return qos
    if not qos:
        return ""
    from rosbags.rosbag2.metadata import dump_qos_v8

    return dump_qos_v8(list(qos))


def _ros2_writer(path: Path) -> Ros2Writer:
    """rosbags' sqlite3 ROS 2 writer for ``path``, writing metadata version 8 (what rosbag2 since Humble reads):
    rosbags >= 0.10 is told the version, 0.9 writes 8 and takes no such argument."""
    if "version" in inspect.signature(Ros2Writer).parameters:
        return Ros2Writer(path, version=8)
    return Ros2Writer(path)


def _typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, definition in _EXTRA_TYPES.items():
        store.register(get_types_from_msg(definition, name))
    return store


def _open(path: "str | Path") -> AnyReader:
    root = bag_root(path)
    bag_format(root)
    try:
        reader = AnyReader([root], default_typestore=_typestore())
        reader.open()
    except _READ_ERRORS as e:
        raise BagError(root, f"unreadable or corrupt bag ({_reason(e)})") from None
    return reader


def _read(root: Path, items: Iterator) -> Iterator:
    """``items`` (messages or clouds from a reader of ``root``) with read errors turned into :class:`BagError`."""
    try:
        yield from items
    except _READ_ERRORS as e:
        raise BagError(root, f"corrupt or truncated bag ({_reason(e)})") from None


def list_topics(path: "str | Path") -> dict[str, str]:
    """``{topic: message type}`` of a bag (types as rosbags spells them, ``pkg/msg/Name``)."""
    reader = _open(path)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def message_count(path: "str | Path") -> int:
    """Number of messages in a bag, all topics."""
    reader = _open(path)
    try:
        return reader.message_count
    finally:
        reader.close()


def _candidates(topics: dict[str, str]) -> list[str]:
    return sorted(t for t, typ in topics.items()
                  if typ in SUPPORTED_TYPES and not (typ in OUSTER_PACKETS and "imu" in t.lower()))


def _listing(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({typ})" for t, typ in sorted(topics.items())) or "none"


def pick_topic(path: "str | Path", topics: dict[str, str], topic: str | None) -> str:
    """``topic`` checked against ``topics``, or the bag's only supported topic when None (else :class:`BagError`)."""
    if topic is None:
        found = _candidates(topics)
        if len(found) != 1:
            what = "no supported cloud topic" if not found else f"{len(found)} cloud topics ({', '.join(found)})"
            raise BagError(path, f"{what}; choose one with topic=/--topic (topics: {_listing(topics)})")
        return found[0]
    if topic not in topics:
        raise BagError(path, f"no topic {topic!r} (topics: {_listing(topics)})")
    if topics[topic] not in SUPPORTED_TYPES:
        raise BagError(path, f"topic {topic!r} has unsupported type {topics[topic]} (supported: "
                             f"{', '.join(SUPPORTED_TYPES)})")
    return topic


# --- PointCloud2 --------------------------------------------------------------------------------------------------

def pointcloud2_fields(msg, where: "str | Path" = "PointCloud2") -> dict[str, np.ndarray]:
    """The columns of a ``sensor_msgs/PointCloud2`` message as arrays ``(height * width,)`` in native dtypes.

    Only the fields flashsr uses are read: x, y, z, the first of intensity/reflectivity/i, ring/channel and the
    time fields (see :func:`_point_times`); a field with ``count > 1`` gives its first element. Raises
    :class:`BagError` (naming ``where``) for missing x/y/z, unknown datatypes or a data blob shorter than
    ``height * row_step``.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise BagError(where, f"PointCloud2 has no {', '.join(missing)} field (fields: {', '.join(fields) or 'none'})")
    wanted = [n for n in ("x", "y", "z", *_INTENSITY, *_RING, *_TIME, "time_sec", "time_nsec") if n in fields]
    bad = [n for n in wanted if fields[n].datatype not in _DTYPES]
    if bad:
        raise BagError(where, f"PointCloud2 field {bad[0]!r} has unknown datatype {fields[bad[0]].datatype}")
    over = [n for n in wanted if fields[n].offset + np.dtype(_DTYPES[fields[n].datatype]).itemsize > msg.point_step]
    if over:
        raise BagError(where, f"PointCloud2 field {over[0]!r} at offset {fields[over[0]].offset} does not fit "
                              f"point_step {msg.point_step}")
    order = ">" if msg.is_bigendian else "<"
    dtype = np.dtype({"names": wanted, "formats": [order + _DTYPES[fields[n].datatype] for n in wanted],
                      "offsets": [fields[n].offset for n in wanted], "itemsize": msg.point_step})
    height, width, row_step = msg.height, msg.width, msg.row_step
    data = np.asarray(msg.data, dtype=np.uint8)
    if row_step < width * msg.point_step or data.size < height * row_step:
        raise BagError(where, f"PointCloud2 data is {data.size} bytes, too short for {height} x {width} points "
                              f"(point_step {msg.point_step}, row_step {row_step})")
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * msg.point_step]
    table = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype)
    return {n: table[n] for n in wanted}


def _first(columns: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray | None:
    return next((columns[n] for n in names if n in columns), None)


def _point_times(columns: dict[str, np.ndarray], stamp_s: float) -> np.ndarray | None:
    """Absolute point times (s): ``time_sec + time_nsec``, else the first of t/time/time_stamp/timestamp/time_offset
    (integers are nanoseconds, floats seconds; values above 1e8 s are absolute, smaller ones relative to the stamp)."""
    if "time_sec" in columns and "time_nsec" in columns:
        return columns["time_sec"].astype(np.float64) + columns["time_nsec"].astype(np.float64) * 1e-9
    raw = _first(columns, _TIME)
    if raw is None:
        return None
    t = raw.astype(np.float64) * (1e-9 if raw.dtype.kind in "iu" else 1.0)
    return t if t.size and np.nanmax(t) > 1e8 else stamp_s + t


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _cloud_from_pointcloud2(msg, where: str, timestamp_ns: int, index: int) -> BagCloud:
    columns = pointcloud2_fields(msg, where)
    xyz = np.stack([columns[c].astype(np.float32) for c in "xyz"], axis=1)
    inten = _first(columns, _INTENSITY)
    ring = _first(columns, _RING)
    stamp = _stamp_ns(msg.header)
    times = _point_times(columns, stamp * 1e-9)
    keep = np.isfinite(xyz).all(axis=1)
    points = np.concatenate([xyz, (np.zeros(len(xyz)) if inten is None else inten)[:, None].astype(np.float32)], 1)
    return BagCloud(points[keep], None if ring is None else ring[keep].astype(np.int32),
                    None if times is None else times[keep], stamp, msg.header.frame_id, timestamp_ns, index,
                    POINTCLOUD2, None, getattr(msg.header, "seq", index))


def points_to_pointcloud2(store, points: np.ndarray, stamp_ns: int, frame_id: str, seq: int = 0, *,
                          confidence: bool = False, ring: np.ndarray | None = None, time_s: np.ndarray | None = None,
                          height: int = 1):
    """A ``sensor_msgs/msg/PointCloud2`` of ``store``'s flavour (ROS 1 headers get ``seq``): fields x, y, z,
    intensity float32 from ``points (M, >=3)`` (intensity 0 when absent), little-endian; with ``confidence`` (an
    up-sampled cloud) the last column of ``points`` as a fifth float32 field ``confidence``; then ``ring`` uint16
    and ``time`` float32 (s from the rotation's start) where given, as velodyne_pointcloud and ouster-ros publish
    them. ``height > 1``: organised, ``M = height * width`` points in row-major order, NaN where empty (not
    dense)."""
    types = store.types
    layout, record = point_records(points, confidence, ring, time_s)
    end = record.dtype.itemsize
    field = types["sensor_msgs/msg/PointField"]
    datatype = {"<f4": 7, "<u2": 4}
    fields = [field(name=n, offset=o, datatype=datatype[f], count=1) for n, f, o in layout]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    header_type = types["std_msgs/msg/Header"]
    extra = {"seq": seq} if "seq" in header_type.__dataclass_fields__ else {}
    header = header_type(stamp=stamp, frame_id=frame_id, **extra)
    if len(record) % height:
        raise ValueError(f"an organised cloud of height {height} needs a multiple of {height} points, got "
                         f"{len(record)}")
    width = len(record) // height
    return types[POINTCLOUD2](header=header, height=height, width=width, fields=fields, is_bigendian=False,
                              point_step=end, row_step=end * width, data=record.view(np.uint8).reshape(-1),
                              is_dense=height == 1)


def dense_message(store, dense: "np.ndarray | DenseCloud", cloud: "BagCloud", *, organised: bool = False):
    """The PointCloud2 of one up-sampled cloud: ``dense`` an array (x, y, z, intensity, ..., confidence) or a
    :class:`~flashsr.sources.driver_fields.DenseCloud` (adds ``ring`` and ``time``, and with ``organised`` the
    dense layout's rows as height); header stamp, frame and seq of the source ``cloud``."""
    if isinstance(dense, np.ndarray):
        if organised:
            raise ValueError("an organised cloud needs the dense layout (a DenseCloud)")
        return points_to_pointcloud2(store, dense, cloud.stamp_ns, cloud.frame_id, cloud.seq, confidence=True)
    if organised:
        points, times, ring = organise(dense)
        return points_to_pointcloud2(store, points, cloud.stamp_ns, cloud.frame_id, cloud.seq, confidence=True,
                                     ring=ring, time_s=times, height=dense.rows)
    return points_to_pointcloud2(store, dense.points, cloud.stamp_ns, cloud.frame_id, cloud.seq, confidence=True,
                                 ring=dense.ring, time_s=dense.time_s)


# --- packets ------------------------------------------------------------------------------------------------------

def _velodyne_clouds(reader: AnyReader, conns: list[Connection]) -> Iterator[BagCloud]:
    import velodyne_decoder as vd

    from flashsr.sources.velodyne import MODELS

    sensors = {m.decoder_model: m.sensor for m in MODELS.values() if m.sensor}  # HDL-64E: from its calibration
    decoder, f = vd.ScanDecoder(vd.Config()), vd.PointField
    for index, (conn, timestamp, raw) in enumerate(reader.messages(conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        packets = vd.PacketVector([vd.VelodynePacket(p.stamp.sec + p.stamp.nanosec * 1e-9, p.data)
                                   for p in msg.packets])
        stamp, pts = decoder.decode(packets)  # (N, 8) float32 columns named by vd.PointField; time: s from stamp
        model = decoder.model_id.name if decoder.model_id is not None else ""
        yield BagCloud(np.ascontiguousarray(pts[:, [f.x, f.y, f.z, f.intensity]], dtype=np.float32),
                       pts[:, f.ring].astype(np.int32), stamp.host + pts[:, f.time].astype(np.float64),
                       _stamp_ns(msg.header), msg.header.frame_id,
                       timestamp, index, conn.msgtype, get_sensor(sensors[model]) if model in sensors else None,
                       getattr(msg.header, "seq", index))


def _metadata_topic(path: Path, topics: dict[str, str], topic: str) -> str:
    found = [t for t, typ in topics.items() if typ == STRING and t.rstrip("/").endswith("metadata")]
    if not found:
        raise BagError(path, f"Ouster packets on {topic} but no std_msgs/String metadata topic to decode them with "
                             f"(topics: {_listing(topics)})")
    namespace = topic.rsplit("/", 1)[0] + "/"
    return min(found, key=lambda t: (not t.startswith(namespace), t))


def _ouster_clouds(path: Path, reader: AnyReader, conns: list[Connection], topics: dict[str, str],
                   topic: str) -> Iterator[BagCloud]:
    from flashsr.sources import ouster

    meta_topic = _metadata_topic(path, topics, topic)
    meta_conns = [c for c in reader.connections if c.topic == meta_topic]
    metadata = next((reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages(meta_conns)), None)
    if not metadata:
        raise BagError(path, f"metadata topic {meta_topic} holds no message")
    last_ns = [0]

    def packets() -> Iterator[bytes]:
        for conn, timestamp, raw in reader.messages(conns):
            last_ns[0] = timestamp
            yield reader.deserialize(raw, conn.msgtype).buf.tobytes()

    try:
        for index, rot in enumerate(ouster.decode_packets(packets(), metadata)):
            yield BagCloud(np.ascontiguousarray(rot.points[:, :4], dtype=np.float32),
                           rot.points[:, 4].astype(np.int32), rot.time_s, last_ns[0], _OUSTER_FRAME, last_ns[0], index,
                           conns[0].msgtype, rot.sensor, index)
    except BagError:
        raise
    except ValueError as e:  # the decoder's: metadata that does not parse or does not fit the packets
        raise BagError(path, f"{topic} with metadata from {meta_topic}: {e}") from None


# --- reading ------------------------------------------------------------------------------------------------------

def iter_clouds(path: "str | Path", topic: str | None = None) -> Iterator[BagCloud]:
    """Yield the clouds of ``topic`` (default: the bag's only supported topic) in bag order; see the module
    docstring for the message types. Raises :class:`BagError` for a missing/ambiguous/unsupported topic or a
    corrupt bag (also when the damage is found only while reading messages)."""
    root = bag_root(path)
    reader = _open(root)
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        topic = pick_topic(root, topics, topic)
        conns = [c for c in reader.connections if c.topic == topic]
        msgtype = topics[topic]
        if msgtype == POINTCLOUD2:
            clouds = (_cloud_from_pointcloud2(reader.deserialize(raw, conn.msgtype), f"{root} {topic} message {i}",
                                              timestamp, i)
                      for i, (conn, timestamp, raw) in enumerate(reader.messages(conns)))
        elif msgtype == VELODYNE_SCAN:
            clouds = _velodyne_clouds(reader, conns)
        else:
            clouds = _ouster_clouds(root, reader, conns, topics, topic)
        yield from _read(root, clouds)
    finally:
        reader.close()


def beam_layout_known(path: "str | Path", topic: str | None = None) -> bool:
    """False when ``topic`` holds PointCloud2 clouds without a ring/channel field (e.g. Luminar): flashsr then has
    no beam table and needs a sensor description to up-sample; True for rings and for decoded packets."""
    root = bag_root(path)
    cloud = next(iter_clouds(root, topic), None)
    return cloud is None or cloud.ring is not None


def default_out_topic(topic: str, msgtype: str) -> str:
    """``<topic>_upsampled`` for PointCloud2, ``<namespace>/flashsr/points`` for packet topics."""
    return f"{topic}_upsampled" if msgtype == POINTCLOUD2 else f"{topic.rsplit('/', 1)[0]}/flashsr/points"


# --- writing ------------------------------------------------------------------------------------------------------

def _ros1_compression(reader: AnyReader) -> str:
    """The compression of the first chunk of a ROS 1 bag: ``"none"``, ``"bz2"`` or ``"lz4"``."""
    from rosbags.rosbag1.reader import Header, RecordType

    bag = reader.readers[0]
    if not bag.chunk_infos:
        return "none"
    bag.bio.seek(bag.chunk_infos[0].pos)
    return Header.read(bag.bio, RecordType.CHUNK).get_string("compression")


class _RosbagsOut:
    """What the two rosbags writers share: clouds on a new connection, raw messages written as they are."""

    writer: "Ros1Writer | Ros2Writer"
    store: object

    def cloud(self, topic: str) -> Connection:
        return self.writer.add_connection(topic, POINTCLOUD2, typestore=self.store)

    def write(self, conn: Connection, timestamp: int, raw: bytes) -> None:
        self.writer.write(conn, timestamp, raw)

    def close(self) -> None:
        self.writer.close()


class _Ros1Out(_RosbagsOut):
    """ROS 1 bag writer copying connections as they are (definition, md5, caller id, latching) and the input's
    chunk compression."""

    def __init__(self, path: Path, reader: AnyReader):
        self.writer = Ros1Writer(path)
        compression = _ros1_compression(reader)
        if compression != "none":
            self.writer.set_compression(Ros1Writer.CompressionFormat[compression.upper()])
        self.writer.open()
        self.store = get_typestore(Stores.ROS1_NOETIC)
        self.added: dict[tuple, Connection] = {}

    def copy(self, conn: Connection) -> Connection:
        ext = conn.ext if isinstance(conn.ext, ConnectionExtRosbag1) else ConnectionExtRosbag1(None, None)
        msgdef = _msgdef_text(conn)
        key = (conn.topic, conn.msgtype, msgdef, conn.digest, ext)
        if key not in self.added:  # rosbags refuses a second identical connection; share the first
            self.added[key] = self.writer.add_connection(conn.topic, conn.msgtype, msgdef=msgdef,
                                                         md5sum=conn.digest, callerid=ext.callerid,
                                                         latching=ext.latching)
        return self.added[key]

    def serialize(self, msg) -> bytes:
        return bytes(self.store.serialize_ros1(msg, POINTCLOUD2))


def _ros2_definition(store, conn: Connection) -> tuple[str, str]:
    """The ROS 2 message definition and type hash of ``conn``: the bag's, or for bags before Iron (which carry
    none) the type store's, so that the copy describes its types (rosbags >= 0.10 reads an MCAP's types from it)."""
    try:
        msgdef = _msgdef_text(conn) or store.generate_msgdef(conn.msgtype, ros_version=2)[0]
        digest = conn.digest or store.hash_rihs01(conn.msgtype)
    except Exception as e:  # rosbags raises several types for a type it does not know
        raise BagError(f"topic {conn.topic}", f"cannot copy type {conn.msgtype}: no definition in the bag and "
                                              f"none known ({_reason(e)})") from None
    return msgdef, digest


class _SqliteOut(_RosbagsOut):
    """ROS 2 sqlite3 bag writer (rosbags, metadata v8), keeping QoS profiles and message compression."""

    def __init__(self, path: Path, reader: AnyReader):
        self.writer = _ros2_writer(path)
        mode = reader.readers[0].compression_mode
        if mode:
            self.writer.set_compression(Ros2Writer.CompressionMode[mode.upper()], Ros2Writer.CompressionFormat.ZSTD)
        self.writer.open()
        self.store = _typestore()

    def copy(self, conn: Connection) -> Connection:
        msgdef, digest = _ros2_definition(self.store, conn)
        return self.writer.add_connection(conn.topic, conn.msgtype, msgdef=msgdef, rihs01=digest,
                                          serialization_format=conn.ext.serialization_format,
                                          offered_qos_profiles=conn.ext.offered_qos_profiles)

    def serialize(self, msg) -> bytes:
        return bytes(self.store.serialize_cdr(msg, POINTCLOUD2))


class _McapOut:
    """ROS 2 MCAP bag writer (``mcap``: profile ros2, one schema per type, channel metadata with the QoS), plus the
    ``metadata.yaml`` that rosbag2 and rosbags need."""

    def __init__(self, path: Path, reader: AnyReader):
        from mcap.writer import Writer

        path.mkdir()
        self.path, self.file = path, (path / f"{path.name}.mcap").open("wb")
        self.writer = Writer(self.file)
        self.writer.start(profile="ros2", library="flashsr")
        self.store = _typestore()
        self.schemas: dict[str, int] = {}
        self.channels: dict[int, list] = {}  # id -> [topic, type, qos, type hash, message count]
        self.span = [2**63, 0, 0]  # first and last bag time (ns), message count

    def _channel(self, topic: str, msgtype: str, msgdef: str, qos: str, digest: str = "") -> int:
        if msgtype not in self.schemas:
            idl = msgdef.startswith("=" * 80 + "\nIDL: ")
            self.schemas[msgtype] = self.writer.register_schema(msgtype, "ros2idl" if idl else "ros2msg",
                                                                msgdef.encode())
        cid = self.writer.register_channel(topic, "cdr", self.schemas[msgtype], {"offered_qos_profiles": qos})
        self.channels[cid] = [topic, msgtype, qos, digest, 0]
        return cid

    def copy(self, conn: Connection) -> int:
        msgdef, digest = _ros2_definition(self.store, conn)
        return self._channel(conn.topic, conn.msgtype, msgdef, _qos_text(conn.ext.offered_qos_profiles), digest)

    def cloud(self, topic: str) -> int:
        return self._channel(topic, POINTCLOUD2, self.store.generate_msgdef(POINTCLOUD2, ros_version=2)[0], "",
                             self.store.hash_rihs01(POINTCLOUD2))

    def serialize(self, msg) -> bytes:
        return bytes(self.store.serialize_cdr(msg, POINTCLOUD2))

    def write(self, cid: int, timestamp: int, raw: bytes) -> None:
        channel = self.channels[cid]
        self.writer.add_message(cid, log_time=timestamp, data=raw, publish_time=timestamp, sequence=channel[4])
        channel[4] += 1
        self.span = [min(self.span[0], timestamp), max(self.span[1], timestamp), self.span[2] + 1]

    def close(self) -> None:
        import yaml

        self.writer.finish()
        self.file.close()
        start, end, count = self.span if self.span[2] else (0, 0, 0)
        name = f"{self.path.name}.mcap"
        span = {"starting_time": {"nanoseconds_since_epoch": start}, "duration": {"nanoseconds": end - start}}
        info = {"version": 8, "storage_identifier": "mcap", "relative_file_paths": [name], **span,
                "message_count": count, "compression_format": "", "compression_mode": "",
                "topics_with_message_count": [
                    {"topic_metadata": {"name": t, "type": typ, "serialization_format": "cdr",
                                        "offered_qos_profiles": qos, "type_description_hash": digest},
                     "message_count": n} for t, typ, qos, digest, n in self.channels.values()],
                "files": [{"path": name, **span, "message_count": count}],
                "custom_data": {}, "ros_distro": "flashsr"}
        (self.path / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info},
                                                                sort_keys=False))


_WRITERS = {"ros1": _Ros1Out, "sqlite3": _SqliteOut, "mcap": _McapOut}


def _check_paths(src: Path, dst: Path, overwrite: bool) -> None:
    if same_path(src, dst):
        raise BagError(dst, "output would replace the input bag; choose another output path")
    if dst.resolve().is_relative_to(src.resolve()) or src.resolve().is_relative_to(dst.resolve()):
        raise BagError(dst, f"output must not contain or lie inside the input bag {src}")
    if (dst.exists() or dst.is_symlink()) and not overwrite:
        raise FileExistsError(f"{dst}: exists; refusing to overwrite (pass overwrite=True / --overwrite)")


def _replace(stage: Path, dst: Path, tmpdir: Path) -> None:
    """Move the finished bag ``stage`` onto ``dst``; an old folder ``dst`` is moved aside first, then removed."""
    if dst.is_dir() and not dst.is_symlink():
        os.rename(dst, tmpdir / "replaced")
    os.replace(stage, dst)


def write_upsampled_bag(src: "str | Path", dst: "str | Path", topic: str | None,
                        upsample_fn: Callable[["BagCloud"], "np.ndarray | DenseCloud"], out_topic: str | None = None,
                        *, overwrite: bool = False, on_progress: Callable[[int], None] | None = None,
                        organised: bool = False) -> BagReport:
    """Copy bag ``src`` to ``dst`` (same format) with the up-sampled clouds of ``topic`` added as PointCloud2.

    Args:
        src: the input bag (see :func:`bag_root`); never written.
        dst: the output ``.bag`` file (ROS 1) or bag folder (ROS 2); refused when it is ``src`` (also through links),
            contains it or lies inside it, and when it exists without ``overwrite``.
        topic: the cloud topic (None: the bag's only supported one).
        upsample_fn: a :class:`BagCloud` (``points`` ``(N, 4)`` float32 x, y, z (m), intensity; ``sensor`` where
            the packets say it) -> ``(M, >=3)`` points (m; column 3 = intensity, the last the confidence), or a
            :class:`~flashsr.sources.driver_fields.DenseCloud` (adds ``ring`` and ``time`` fields).
        organised: write organised clouds (height = the dense layout's rows; needs DenseCloud results).
        out_topic: the topic of the new clouds (default :func:`default_out_topic`); must not exist in ``src``.
        on_progress: called with 1 after each message copied (a tqdm bar's ``update``).

    Returns:
        a :class:`BagReport`. Raises :class:`BagError` for bad bags/topics/paths, ``FileExistsError`` for an
        existing ``dst``; on any error or interrupt no output is left behind.
    """
    src, dst = bag_root(src), Path(dst)
    fmt = bag_format(src)
    _check_paths(src, dst, overwrite)
    reader = _open(src)
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        topic = pick_topic(src, topics, topic)
        out_topic = out_topic or default_out_topic(topic, topics[topic])
        if out_topic in topics:
            raise BagError(src, f"output topic {out_topic!r} exists in the bag already; pick another out_topic")
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent))
        try:
            report = _copy(src, reader, _WRITERS[fmt](tmpdir / dst.name, reader), topic, out_topic, upsample_fn,
                           on_progress, organised)
            _replace(tmpdir / dst.name, dst, tmpdir)
        finally:
            shutil.rmtree(tmpdir, ignore_errors=True)
    finally:
        reader.close()
    report.path = dst
    return report


def _copy(src: Path, reader: AnyReader, out, topic: str, out_topic: str,
          upsample_fn: Callable[["BagCloud"], "np.ndarray | DenseCloud"], on_progress: Callable[[int], None] | None,
          organised: bool) -> BagReport:
    """Copy every message of ``reader`` to ``out``, each up-sampled cloud right after the message it came from."""
    report = BagReport(src, out_topic)
    try:
        targets = {c.id: out.copy(c) for c in reader.connections}
        cloud_conn = out.cloud(out_topic)
        clouds = iter_clouds(src, topic)
        pending = next(clouds, None)

        def flush(before: int | None) -> BagCloud | None:
            cloud = pending
            while cloud is not None and (before is None or cloud.timestamp_ns < before):
                dense = upsample_fn(cloud)
                msg = dense_message(out.store, dense, cloud, organised=organised)
                out.write(cloud_conn, cloud.timestamp_ns, out.serialize(msg))
                count = len(dense.points if isinstance(dense, DenseCloud) else dense)
                report.clouds, report.points_in, report.points_out = (report.clouds + 1,
                                                                       report.points_in + len(cloud.points),
                                                                       report.points_out + count)
                cloud = next(clouds, None)
            return cloud

        for conn, timestamp, raw in _read(src, reader.messages()):
            pending = flush(timestamp)
            out.write(targets[conn.id], timestamp, raw)
            report.messages += 1
            if on_progress:
                on_progress(1)
        flush(None)
    finally:
        out.close()
    return report
