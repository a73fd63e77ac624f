"""Ouster UDP lidar packets + metadata JSON -> full rotations, decoded with ``ouster.sdk`` (1.0).

Packets are checked before use: the packet's ``init_id`` and serial number those of the metadata (the SDK's
``LidarPacket.validate``; legacy packets carry neither), its columns' measurement ids consecutive and below the
metadata's columns per frame, and (legacy) every column of the same frame id; others are dropped and counted
(``invalid_packets``). Frames are cut by :class:`flashsr.sources.assembly.Assembler` on the frame id: a packet of
the frame before the newest still joins it (a reordered pair at the frame boundary); a frame id going back by more
than one is a sensor restart, which ends the frame in progress (dropped as partial unless already complete); a
duplicate column is dropped; a frame is published only if its azimuth coverage (columns received) passes the
assembler's test, so a frame may miss a few scattered packets (their columns hold no points) but never a sector.
The frame's packets, in column order, are batched by the SDK's ``FrameBatcher``.
Points are the staggered frame's pixels with range > 0, in row-major order, in the sensor frame (``XYZLut``), with
reflectivity as intensity and the row (0 = top beam) as ring. Only the first return is read.
"""
from __future__ import annotations

from itertools import islice
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from flashsr.errors import first_line
from flashsr.sensors import Sensor
from flashsr.sources.capture import Capture, CaptureError, DecodeStats, Rotation
from flashsr.sources.assembly import Assembler

#: Range the flashsr sensor of a product line keeps, metres: above the datasheet maximum range (OS0 100 m,
#: OS1 200 m, OS2 400 m) so that no return the sensor reports is blanked by a projection.
MAX_RANGE_M = {"OS-0": 120.0, "OS-1": 250.0, "OS-2": 450.0}
#: Packets of other sizes before the first lidar packet after which the metadata is taken to be another sensor's
#: (an Ouster sends IMU packets at 100 Hz beside 640-2560 lidar packets per second, on their own port).
MISMATCH_PACKETS = 100


class MetadataMismatch(ValueError):
    """Packets that the metadata does not describe: the metadata of another sensor (or sensor session)."""


def _core():
    try:
        from ouster.sdk import core
    except ImportError as e:
        raise ImportError("reading Ouster packets needs ouster-sdk: pip install 'flashsr[sensors]'") from e
    return core


def sensor_info(metadata: str):
    """``ouster.sdk.core.SensorInfo`` from metadata JSON text; ``ValueError`` when the SDK cannot parse it."""
    try:
        return _core().SensorInfo(metadata)
    except RuntimeError as e:
        raise ValueError(f"not valid Ouster metadata ({first_line(e)})") from None


def sensor_from_ouster_metadata(metadata: str, name: str | None = None, *, width: int | None = None,
                                description: str | None = None) -> Sensor:
    """The :class:`~flashsr.sensors.Sensor` of an Ouster sensor from its metadata JSON text.

    Rows are the beams at their ``beam_altitude_angles`` (row 0 = top beam), ``width`` the metadata's columns per
    frame unless given, the beam height the ``lidar_to_sensor_transform``'s z offset (the radial
    ``lidar_origin_to_beam_origin_mm`` has no place in a Sensor and is left out). Columns use the ``"rangenet"``
    azimuth, which turns the way the SDK's destaggered image does: projecting a rotation's points gives that image
    rolled by the beams' mean azimuth offset (about 12 of 1024 columns on the OS1s). ``name`` defaults to
    ``<product line>-<width>`` (``os1-128-1024``; ``ouster-<beams>-<width>`` without a product line).
    """
    info = sensor_info(metadata)
    elev = np.asarray(info.beam_altitude_angles, dtype=np.float64)
    if len(elev) != info.h or not (np.diff(elev) < 0).all():
        raise ValueError(f"Ouster metadata: beam_altitude_angles must hold {info.h} strictly decreasing angles "
                         "(top beam first)")
    width = width or info.format.columns_per_frame
    line = info.prod_line or ""
    family = line[:4]
    name = name or (f"{line.lower().replace('os-', 'os', 1)}-{width}" if line else f"ouster-{info.h}-{width}")
    height = float(np.asarray(info.lidar_to_sensor_transform)[2, 3]) / 1000.0
    return Sensor(name, info.h, width, elevations_deg=tuple(round(float(e), 4) for e in elev), row0="top",
                  azimuth="rangenet", max_range=MAX_RANGE_M.get(family, 250.0),
                  beam_heights_m=(round(height, 5),) * info.h if height else None,
                  description=description or f"Ouster {line or 'sensor'} {info.h}x{width} from its metadata "
                                             "(beam_altitude_angles), destaggered, row 0 top")


def _layout(metadata: str) -> Sensor:
    """The sensor of ``metadata``: the built-in one with the same layout where there is one (stable names)."""
    from flashsr.sensors import SENSORS

    layout = sensor_from_ouster_metadata(metadata)
    same = dict(layout.to_dict(), name="", description="")
    return next((s for s in SENSORS.values() if dict(s.to_dict(), name="", description="") == same), layout)


def open_pcap(path: Path, metadata: Path) -> Capture:
    """An Ouster capture with its metadata JSON file."""
    if not metadata.is_file():
        raise CaptureError(path, f"Ouster metadata {metadata} does not exist")
    try:
        text = metadata.read_text()
        info = sensor_info(text)
        layout = _layout(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise CaptureError(path, f"metadata {metadata.name}: {e}") from None
    _check_packet_size(path, metadata, info)

    def decode(stats: DecodeStats) -> Iterator[Rotation]:
        from flashsr.sources import pcap

        payloads = (d.payload for d in pcap.read(path).datagrams())
        yield from _rotations(_lidar_packets(payloads, info), info, layout, stats, path.name)

    return Capture(path, layout, "ouster", decode)


def _check_packet_size(path: Path, metadata: Path, info, probe: int = 1000) -> None:
    """Refuse metadata whose lidar packet size is not among the UDP payload sizes of the first ``probe`` datagrams
    of the capture (IP fragments reassembled, :mod:`flashsr.sources.pcap`): another sensor's or another profile's
    metadata."""
    from flashsr.sources import pcap

    want = _core().PacketFormat(info).lidar_packet_size
    sizes = sorted({len(d.payload) for d in islice(pcap.read(path).datagrams(), probe)})
    if want not in sizes:
        raise CaptureError(path, f"metadata {metadata.name} does not fit the capture: it describes lidar packets of "
                                 f"{want} bytes ({info.format.udp_profile_lidar} profile, {info.format.pixels_per_column}"
                                 f" x {info.format.columns_per_frame}); the capture's UDP payloads are of "
                                 f"{', '.join(map(str, sizes)) or 'no'} bytes; pass --metadata the JSON of the sensor "
                                 "that recorded it")


def decode_packets(packets: Iterable[bytes], metadata: str, *, stats: DecodeStats | None = None
                   ) -> Iterator[Rotation]:
    """Full rotations from Ouster UDP payloads.

    Args:
        packets: UDP payloads in arrival order; those not of the metadata's lidar packet size (IMU packets) are
            skipped.
        metadata: the sensor's metadata JSON text.
        stats: optional :class:`~flashsr.sources.DecodeStats`, updated as rotations are yielded or dropped.

    Yields:
        :class:`~flashsr.sources.Rotation` per complete frame; partial frames are counted.
    """
    info = sensor_info(metadata)
    yield from _rotations(_lidar_packets(packets, info), info, _layout(metadata), stats or DecodeStats(),
                          "the packets")


def _lidar_packets(payloads: Iterable[bytes], info) -> Iterator:
    """``ouster.sdk`` ``LidarPacket`` of each payload of the metadata's lidar packet size (IMU packets skipped);
    :class:`MetadataMismatch` after :data:`MISMATCH_PACKETS` payloads of other sizes before the first of that size."""
    core = _core()
    fmt = core.PacketFormat(info)
    size = fmt.lidar_packet_size
    other: dict[int, int] | None = {}  # payload size -> count, until a packet of the lidar size comes
    for data in payloads:
        if len(data) == size:
            other = None
            packet = core.LidarPacket(fmt)
            packet.buf[:] = np.frombuffer(data, dtype=np.uint8)
            yield packet
        elif other is not None:
            other[len(data)] = other.get(len(data), 0) + 1
            if sum(other.values()) >= MISMATCH_PACKETS:
                raise MetadataMismatch(
                    f"the first {MISMATCH_PACKETS} packets are of {', '.join(map(str, sorted(other)))} bytes, "
                    f"none of the {size} bytes of the metadata's lidar packets ({info.format.udp_profile_lidar} "
                    "profile); is it the metadata of this sensor?")


def _rotations(packets: Iterable, info, sensor: Sensor, stats: DecodeStats, source: str) -> Iterator[Rotation]:
    """Assemble lidar packets into frames (:func:`assemble`); yield the complete ones as rotations."""
    core = _core()
    lut = core.XYZLut(info)
    seen = [0]

    def counted() -> Iterator:
        for packet in packets:
            seen[0] += 1
            yield packet

    for batch in assemble(counted(), info, stats):
        batcher, frame = core.FrameBatcher(info), core.LidarFrame(info)
        for packet in batch:
            batcher.batch(packet, frame)
        yield _finish(frame, info, lut, sensor, stats)
    size = core.PacketFormat(info).lidar_packet_size
    if not seen[0]:
        raise MetadataMismatch(f"no Ouster lidar packets of {size} bytes (the metadata's "
                               f"{info.format.udp_profile_lidar} profile) in {source}; is it the right metadata?")
    if stats.invalid_packets == seen[0]:
        raise MetadataMismatch(f"none of the {seen[0]} Ouster lidar packets of {size} bytes in {source} fits the "
                               "metadata (init_id, serial number or column ids differ); is it the metadata of this "
                               "sensor session?")


def assemble(packets: Iterable, info, stats: DecodeStats) -> Iterator[list]:
    """The complete frames of a stream of ``ouster.sdk`` ``LidarPacket`` (see the module doc), each as its packets
    in column order; the packets and frames dropped are counted in ``stats`` by cause."""
    core = _core()
    fmt = core.PacketFormat(info)
    width, per_packet = info.format.columns_per_frame, fmt.columns_per_packet
    legacy = info.format.udp_profile_lidar == core.UDPProfileLidar.LEGACY
    assembler, ids = Assembler(width, stats), np.arange(per_packet)
    newest = index = None  # frame id of the newest frame, its sweep index
    for packet in packets:
        column = fmt.packet_header(core.ColHeader.MEASUREMENT_ID, packet.buf)
        frame_id = fmt.frame_id(packet.buf)
        valid = (column[-1] < width and np.array_equal(column - column[0], ids)
                 and (bool((fmt.packet_header(core.ColHeader.FRAME_ID, packet.buf) == frame_id).all()) if legacy
                      else packet.validate(info, fmt) == core.PacketValidationFailure.NONE))
        if not valid:
            stats.invalid_packets += 1
            continue
        if newest is not None:
            step = (frame_id - newest + 32768) % 65536 - 32768
            if step < -1:  # the frame id went back: the sensor restarted
                stats.restarts += 1
                yield from assembler.flush(cut=True)
                newest = None
        if newest is None:
            newest, index, step = frame_id, 0, 0
        elif step > 0:
            newest, index = frame_id, index + step
        yield from assembler.add(index + min(step, 0), int(column[-1]), packet, -1)
    yield from assembler.flush(cut=True)


def _finish(frame, info, lut, sensor: Sensor, stats: DecodeStats) -> Rotation:
    core = _core()
    rng = frame.field(core.ChanField.RANGE)
    hit = rng > 0
    rows, cols = np.nonzero(hit)
    refl = (frame.field(core.ChanField.REFLECTIVITY)[hit] if frame.has_field(core.ChanField.REFLECTIVITY)
            else np.zeros(len(rows)))
    points = np.column_stack([lut(rng)[hit], refl, rows]).astype(np.float32)
    stamps = np.asarray(frame.timestamp, dtype=np.float64) * 1e-9
    rotation = Rotation(points, stamps[cols], float(stamps[frame.get_first_valid_column()]), sensor,
                        stats.rotations)
    stats.rotations += 1
    return rotation
