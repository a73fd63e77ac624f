"""Velodyne UDP packets -> full rotations, decoded with ``velodyne_decoder`` and its built-in calibrations.

Packets are checked before use: every block flag ``0xFF 0xEE`` (HDL-64E also ``0xDD``, VLS-128 its four banks),
every block azimuth 0-35999, the device time under an hour, and the factory bytes (return mode, product id) those
of the stream's first packets (not checked on an HDL-64E, which sends status bytes there); others are dropped and
counted (``invalid_packets``). Rotations are cut by :class:`flashsr.sources.assembly.Assembler`: the azimuth of
each packet's last block is unwrapped packet to packet; a rotation starts at the first packet of the stream and
ends with the packet whose azimuth completes 360 degrees (as velodyne_decoder's ``read_pcap`` cuts them, so the
first rotation of a capture is already complete), the next one starts after it. A packet behind the newest one
(reordered) joins the rotation its azimuth falls in; a duplicate azimuth is dropped; a rotation is published only
if its azimuth coverage passes the assembler's test. The device clock (microseconds past the hour) going back by
more than :data:`JUMP_US` is a sensor restart: the rotation in progress ends there (dropped as partial unless
already complete) and a new one starts at the next packet; a silence longer than that (a burst loss, a pause) ends
it the same way but counts its hole as a gap.

The model comes from the packets' product id byte (HDL-64E: from its varying status bytes, with the calibration
the packets carry), checked against the packet timing: a product id that disagrees with it (``velodyne_vlp16.pcap``
in the real data carries HDL-32E bytes but VLP-16 timing) is refused with a message saying what to pass. A named
model overrides the packets' product id.
"""
from __future__ import annotations

import struct
import warnings
from collections import Counter
from dataclasses import dataclass
from itertools import chain, islice
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from flashsr.sensors import Sensor, get_sensor
from flashsr.sources.capture import Capture, DecodeStats, Rotation
from flashsr.sources.assembly import Assembler

PACKET_SIZE = 1206
_AZIMUTH_AT = 1102  # azimuth of the last block, hundredths of a degree (uint16)
_STAMP_AT = 1200  # device time, microseconds past the hour (uint32)
_RETURN_MODE_AT, _PRODUCT_AT = 1204, 1205
_DUAL_RETURN = 0x39
_AZIMUTHS = struct.Struct("<" + "2xH96x" * 12)  # the 12 block azimuths, hundredths of a degree
_HOUR_US = 3_600_000_000
#: Device-clock step (microseconds) beyond which the stream is broken: back, a sensor restart; forward, a silence.
#: At the slowest rotation (5 Hz) 20 ms is 36 degrees, so a rotation spanning it fails the gap test anyway.
JUMP_US = 20_000
_PROBE = 64  # packets used to detect the model and check its timing
_HDL64E_PROBE = 20000  # packets searched for the HDL-64E calibration in its status bytes


@dataclass(frozen=True)
class Model:
    """A Velodyne model: flashsr ``name``, packet ``product_id`` (None: HDL-64E), velodyne_decoder model name,
    flashsr built-in ``sensor`` (None: built from the packets' calibration), single-return packet period in
    microseconds (None: not checked) and the vendor's ``title``."""

    name: str
    product_id: int | None
    decoder_model: str
    sensor: str | None
    packet_us: float | None
    title: str
    banks: bytes = b"\xee"  # second bytes of the block flags (0xFF then one of these)


MODELS: dict[str, Model] = {m.name: m for m in (
    Model("hdl32e", 0x21, "HDL32E", "hdl32e-calib", 552.96, "HDL-32E"),
    Model("vlp16", 0x22, "VLP16", "vlp16-calib", 1327.104, "VLP-16"),
    Model("vlp16-hires", 0x24, "PuckHiRes", "vlp16-hires-calib", 1327.104, "Puck Hi-Res"),
    Model("vlp32c", 0x28, "VLP32C", "vlp32c-calib", 663.552, "VLP-32C"),
    Model("vls128", 0xA1, "VLS128", "vls128-calib", None, "VLS-128", b"\xee\xdd\xcc\xbb"),
    Model("hdl64e", None, "HDL64E_S3", None, None, "HDL-64E", b"\xee\xdd"),
)}
_BY_PRODUCT = {m.product_id: m for m in MODELS.values() if m.product_id is not None}
_BY_SENSOR = {m.sensor: m for m in MODELS.values() if m.sensor}


def _vd():
    try:
        import velodyne_decoder
    except ImportError as e:
        raise ImportError("reading Velodyne packets needs velodyne_decoder: pip install 'flashsr[sensors]'") from e
    return velodyne_decoder


def resolve_model(name: str) -> Model:
    """The :class:`Model` for a model name (``"vlp16"``) or its flashsr sensor (``"vlp16-calib"``), any case."""
    key = name.lower().replace("_", "-")
    model = MODELS.get(key) or _BY_SENSOR.get(key) or MODELS.get(key.replace("-", ""))
    if model is None:
        raise ValueError(f"unknown Velodyne model {name!r}; pass sensor= one of {', '.join(MODELS)}")
    return model


def detect_model(payloads: list[bytes]) -> Model:
    """The model that the first packets of a stream (1206-byte payloads, ``_PROBE`` or more) say they come from;
    payloads that are no Velodyne data packet (:func:`checker`) are left out.

    Raises ``ValueError`` for an unknown product id, and for one whose packet timing belongs to another model.
    """
    payloads = _plausible(payloads)
    if not payloads:
        raise ValueError("no Velodyne data packets (1206-byte UDP payloads)")
    tails = {p[_RETURN_MODE_AT:] for p in payloads[:5]}
    if len(payloads) >= 5 and len(tails) > 1:
        return MODELS["hdl64e"]  # the HDL-64E sends status bytes there
    product = payloads[0][_PRODUCT_AT]
    model = _BY_PRODUCT.get(product)
    if model is None:
        raise ValueError(f"unknown Velodyne product id 0x{product:02x} in the packets; name the model: sensor= one "
                         f"of {', '.join(MODELS)}")
    period = _packet_period_us(payloads)
    if model.packet_us and period:
        expected = model.packet_us / (2 if payloads[0][_RETURN_MODE_AT] == _DUAL_RETURN else 1)
        if abs(period / expected - 1) > 0.2:
            like = [m.name for m in MODELS.values() if m.packet_us and abs(period / m.packet_us - 1) <= 0.2]
            guess = f"--sensor {like[0]} (sensor={like[0]!r})" if like else "--sensor MODEL"
            raise ValueError(
                f"the packets carry the product id of a {model.title} (0x{product:02x}), but arrive every "
                f"{period:.0f} us where a {model.title} sends one every {expected:.0f} us"
                + (f", as a {' or '.join(MODELS[n].title for n in like)} does" if like else "")
                + f"; name the sensor: {guess}, or --sensor {model.name} to decode them as their product id says")
    return model


def _packet_period_us(payloads: list[bytes]) -> float | None:
    """Median step of the packets' device clock in microseconds (None with fewer than 3 packets)."""
    stamps = np.array([int.from_bytes(p[_STAMP_AT:_STAMP_AT + 4], "little") for p in payloads], dtype=np.int64)
    steps = np.diff(stamps)
    steps = steps[steps > 0]  # the clock wraps every hour
    return float(np.median(steps)) if len(steps) >= 2 else None


def sensor_from_calibration(calibration, name: str, *, max_range: float = 200.0, description: str = "") -> Sensor:
    """A :class:`~flashsr.sensors.Sensor` from a ``velodyne_decoder.Calibration``: one row per laser at its
    ``vert_correction`` (degrees), row 0 bottom (as velodyne_decoder numbers rings), 1024 columns.

    The decoder offsets each point by ``vert_offset_correction`` ``v`` perpendicular to its beam, so the beam's line
    meets the z axis at ``v / cos(elevation)``: that is the emitter height (metres) given to the Sensor.
    """
    import yaml

    lasers = yaml.safe_load(calibration.to_string())["lasers"]
    rad = np.array([laser["vert_correction"] for laser in lasers], dtype=np.float64)
    elev = [round(float(e), 4) for e in np.degrees(rad)]
    offsets = np.array([laser.get("vert_offset_correction", 0.0) for laser in lasers], dtype=np.float64)
    heights = [round(float(h), 5) for h in offsets / np.cos(rad)]
    return Sensor(name, len(lasers), 1024, elevations_deg=tuple(elev), max_range=max_range,
                  beam_heights_m=tuple(heights) if any(heights) else None, description=description)


def looks_like_velodyne(path: "str | Path") -> bool:
    """True when most of the first UDP payloads of the pcap at ``path`` are Velodyne data packets (read with the
    run's one reader of the file, :mod:`flashsr.sources.pcap`)."""
    from flashsr.sources import pcap

    sizes = [len(d.payload) for d in islice(pcap.read(path).datagrams(), _PROBE)]
    return bool(sizes) and sum(s == PACKET_SIZE for s in sizes) * 2 > len(sizes)


def _payloads(path: Path) -> Iterator[tuple[float, bytes]]:
    """``(capture time s, payload)`` of the capture's 1206-byte UDP payloads, from :mod:`flashsr.sources.pcap`
    (velodyne_decoder gets the packets, not the file)."""
    from flashsr.sources import pcap

    return ((d.time_s, d.payload) for d in pcap.read(path).datagrams() if len(d.payload) == PACKET_SIZE)


def checker(banks: bytes = b"\xee\xdd\xcc\xbb", factory: bytes | None = None
            ) -> Callable[[bytes], tuple[int, int] | None]:
    """The check of one UDP payload as a Velodyne data packet.

    Args:
        banks: the second bytes a block flag may have (the first is 0xFF); default any model's.
        factory: the return mode and product id bytes (the last two) the packet must carry; None: any.

    Returns:
        ``check(payload)``: ``(azimuth of the last block in hundredths of a degree, device time in microseconds
        past the hour)`` for a 1206-byte packet with every block flag right, every block azimuth 0-35999 and its
        device time under an hour (and ``factory``); None for anything else.
    """
    flags, allowed = b"\xff" * 12, frozenset(banks)
    one = banks * 12 if len(banks) == 1 else None

    def check(data: bytes) -> tuple[int, int] | None:
        if len(data) != PACKET_SIZE or data[0:1200:100] != flags:
            return None
        if not (data[1:1200:100] == one if one else allowed.issuperset(data[1:1200:100])):
            return None
        if factory is not None and data[_RETURN_MODE_AT:] != factory:
            return None
        azimuths = _AZIMUTHS.unpack_from(data)
        clock = int.from_bytes(data[_STAMP_AT:_STAMP_AT + 4], "little")
        return (azimuths[-1], clock) if max(azimuths) < 36000 and clock < _HOUR_US else None

    return check


_ANY_PACKET = checker()


def _plausible(payloads: list[bytes]) -> list[bytes]:
    """The payloads that are Velodyne data packets of any model (before the model is known)."""
    return [p for p in payloads if _ANY_PACKET(p)]


def _factory(model: Model, head: list[bytes]) -> bytes | None:
    """The stream's return mode and product id bytes, the most common among the data packets of ``head``; None for
    an HDL-64E (status bytes there) or without a data packet."""
    tails = Counter(p[_RETURN_MODE_AT:] for p in _plausible(head))
    return tails.most_common(1)[0][0] if tails and model.product_id is not None else None


def open_pcap(path: Path, sensor: str | None) -> Capture:
    """A Velodyne capture (the model detected from the packets unless ``sensor`` names it; see the module doc)."""
    named = resolve_model(sensor) if sensor else None
    head = [data for _, data in islice(_payloads(path), _PROBE)]
    model = named or detect_model(head)
    if model.product_id is None and len(head) < _HDL64E_PROBE:
        head = [data for _, data in islice(_payloads(path), _HDL64E_PROBE)]
    factory = _factory(model, head)
    if sensor and factory and factory[1] != model.product_id:
        packets_say = _BY_PRODUCT.get(factory[1])
        warnings.warn(f"{path}: packets carry the product id of "
                      f"{packets_say.title if packets_say else f'0x{factory[1]:02x}'}; decoding them as a "
                      f"{model.title} as asked")
    config, layout = _setup(model, _plausible(head))
    return Capture(path, layout, "velodyne",
                   lambda stats: _rotations(_payloads(path), model, config, layout, factory, stats))


def decode_packets(packets: Iterable[tuple[float, bytes]], *, model: str | None = None,
                   stats: DecodeStats | None = None) -> Iterator[Rotation]:
    """Full rotations from a stream of Velodyne packets (see the module doc).

    Args:
        packets: ``(stamp seconds, 1206-byte UDP payload)`` pairs in arrival order; other payloads (position
            packets) are skipped.
        model: the model (:data:`MODELS` name, e.g. ``"vlp16"``), overriding the packets' product id; by default
            detected from the packets (:func:`detect_model`).
        stats: optional :class:`~flashsr.sources.DecodeStats`, updated as rotations are yielded or dropped.

    Yields:
        :class:`~flashsr.sources.Rotation` per complete rotation; the others, and the packets dropped, are counted
        in ``stats`` by cause.
    """
    stream = ((float(stamp), bytes(data)) for stamp, data in packets if len(data) == PACKET_SIZE)
    probe = _PROBE if model is None or resolve_model(model).product_id is not None else _HDL64E_PROBE
    head = list(islice(stream, probe))
    if not head:
        return
    spec = resolve_model(model) if model else detect_model([d for _, d in head])
    if spec.product_id is None and len(head) < _HDL64E_PROBE:
        head += list(islice(stream, _HDL64E_PROBE - len(head)))
    payloads = [d for _, d in head]
    config, layout = _setup(spec, _plausible(payloads))
    yield from _rotations(chain(head, stream), spec, config, layout, _factory(spec, payloads), stats or DecodeStats())


def _setup(model: Model, head: list[bytes]):
    """velodyne_decoder ``Config`` and the flashsr sensor for ``model`` (HDL-64E: calibration from ``head``)."""
    vd = _vd()
    if model.product_id is not None:
        return vd.Config(model=getattr(vd.Model, model.decoder_model)), get_sensor(model.sensor)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # velodyne_decoder warns on every failed checksum while it searches
        try:
            status = vd.hdl64e.read_status_info(head)
        except ValueError as e:
            raise ValueError(f"HDL-64E packets, but no calibration found in the first {len(head)} of them ({e})"
                             ) from None
    calib = vd.hdl64e.status_info_to_calib_dict(status)
    import yaml

    calibration = vd.Calibration.from_string(yaml.dump(calib))
    decoder_model = vd.Model.HDL64E_S2 if status["Model"] == "S2" else vd.Model.HDL64E_S3
    layout = sensor_from_calibration(calibration, f"hdl64e-{status['Model'].lower()}-stream",
                                     description="HDL-64E: per-laser calibration read from the packets' status bytes")
    return vd.Config(model=decoder_model, calibration=calibration), layout


def _rotations(packets: Iterable[tuple[float, bytes]], model: Model, config, sensor: Sensor,
               factory: bytes | None, stats: DecodeStats) -> Iterator[Rotation]:
    """Assemble ``packets`` into rotations (:func:`assemble`) and decode the complete ones; a named model's product
    id replaces the packets' own."""
    decoder = _vd().ScanDecoder(config)
    rewrite = model.product_id is not None and factory is not None and factory[1] != model.product_id
    for batch in assemble(packets, stats, banks=model.banks, factory=factory):
        if rewrite:
            batch = [(stamp, data[:_PRODUCT_AT] + bytes([model.product_id])) for stamp, data in batch]
        yield _decode(decoder, batch, sensor, stats)


def assemble(packets: Iterable[tuple[float, bytes]], stats: DecodeStats, *, banks: bytes = b"\xee",
             factory: bytes | None = None) -> Iterator[list[tuple[float, bytes]]]:
    """The complete rotations of a stream of Velodyne packets (see the module doc), each as its packets in azimuth
    order.

    Args:
        packets: ``(stamp, 1206-byte payload)`` pairs in arrival order.
        stats: :class:`~flashsr.sources.DecodeStats` where the packets and rotations dropped are counted.
        banks, factory: what a valid packet carries (:func:`checker`).
    """
    check, assembler = checker(banks, factory), Assembler(36000, stats)
    head = None  # unwrapped azimuth (hundredths of a degree) of the newest packet in order
    for stamp, data in packets:
        place = check(data)
        if place is None:
            stats.invalid_packets += 1
            continue
        azimuth, clock = place
        if head is not None:
            step = (clock - head_clock + _HOUR_US // 2) % _HOUR_US - _HOUR_US // 2
            if abs(step) > JUMP_US:
                stats.restarts += step < 0
                yield from assembler.flush(cut=step < 0)
                head = None
        if head is None:  # a rotation starts at this packet; `low`, `below`: lower bounds of sweeps index, index - 1
            head, index, wrap_at = azimuth - 1, 0, azimuth + 36000
            low = below = head
        u = head + (azimuth - head + 18000) % 36000 - 18000
        sweep, lo = index, low
        if u > head:
            head, head_clock = u, clock
            if u >= wrap_at:  # this packet completes the turn; the next rotation starts after it
                index, below, low, wrap_at = index + 1, low, u, u + 36000
        else:  # not past the newest (reordered, duplicated): the rotation its azimuth falls in
            sweep = index if u > low else index - 1 if u > below else index - 2
        yield from assembler.add(sweep, u, (stamp, data), lo)
    yield from assembler.flush(cut=True)


def _decode(decoder, batch: list[tuple[float, bytes]], sensor: Sensor, stats: DecodeStats) -> Rotation:
    vd = _vd()
    packets = vd.PacketVector()
    for stamp, data in batch:
        packets.append(vd.VelodynePacket(stamp, data))
    stamp, cloud = decoder.decode(packets)
    f = vd.PointField
    points = np.ascontiguousarray(cloud[:, [f.x, f.y, f.z, f.intensity, f.ring]], dtype=np.float32)
    rotation = Rotation(points, stamp.host + cloud[:, f.time].astype(np.float64), float(stamp.host), sensor,
                        stats.rotations)
    stats.rotations += 1
    return rotation
