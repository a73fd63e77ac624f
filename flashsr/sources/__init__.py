"""Real sensor captures: Velodyne and Ouster ``.pcap`` files decoded into full rotations.

A capture is read lazily, one :class:`Rotation` (one full 360-degree sweep) at a time. Velodyne packets are decoded
with ``velodyne_decoder`` (:mod:`flashsr.sources.velodyne`), Ouster packets with ``ouster.sdk`` and the sensor's
metadata JSON (:mod:`flashsr.sources.ouster`); both need the ``sensors`` extra (``pip install 'flashsr[sensors]'``).

Rotations that do not cover a full sweep (a capture that starts or ends mid-rotation, lost packets) are dropped,
never mixed in, and counted by cause (:mod:`flashsr.sources.assembly`): :attr:`Capture.stats` after a pass,
``DecodeStats`` for the packet level decoders. Point conventions follow the decoded scans in ``shared/data/real``
(its README):

- points ``(N, 5)`` float32: x, y, z metres in the sensor frame, intensity (Velodyne 0-255; Ouster reflectivity),
  ring (Velodyne: velodyne_decoder's ring, 0 = lowest laser; Ouster: image row, 0 = top beam): in both the point's
  row on the rotation's sensor (:attr:`Rotation.rows`), which every range image of a rotation uses;
- Ouster rotations keep only returns with range > 0.

Problems with a file raise :class:`CaptureError` (a ``ValueError``) naming the file and the problem.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import numpy as np

from flashsr.io import ScanFileError
from flashsr.sensors import Sensor

CAPTURE_SUFFIXES = (".pcap",)
_PCAP_MAGICS = {b"\xd4\xc3\xb2\xa1": "<", b"\xa1\xb2\xc3\xd4": ">", b"\x4d\x3c\xb2\xa1": "<", b"\xa1\xb2\x3c\x4d": ">"}
_NANOSECOND_MAGICS = (b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d")
_PCAPNG_MAGIC = b"\x0a\x0d\x0d\x0a"


class CaptureError(ScanFileError):
    """A capture that cannot be used; the message names the file and the problem (``CaptureError(path,
    problem)``)."""


@dataclass(frozen=True)
class Rotation:
    """One full rotation of a spinning LiDAR.

    Attributes:
        points: ``(N, 5)`` float32: x, y, z metres in the sensor frame, intensity, ring (a float holding an int).
        time_s: ``(N,)`` float64 time of each point in seconds: Velodyne the capture (host) time plus the firing
            offset; Ouster the column timestamps of the packets, in the sensor's clock (see its timestamp mode).
        stamp_s: the rotation's time in seconds: Velodyne the host time of its last packet (velodyne_decoder's
            stamp); Ouster the timestamp of its first column.
        sensor: full-resolution layout of this sensor (per-laser elevation table).
        index: 0-based index among the complete rotations of the source.
    """

    points: np.ndarray
    time_s: np.ndarray
    stamp_s: float
    sensor: Sensor
    index: int

    @property
    def rows(self) -> np.ndarray:
        """``(N,)`` int64 row of each point on :attr:`sensor`: its ring (both decoders number the lasers as the
        sensor's rows), so the laser that measured a point chooses its row, never its elevation."""
        return self.points[:, 4].astype(np.int64)


@dataclass
class DecodeStats:
    """Counts kept by the packet decoders while they run (:mod:`flashsr.sources.assembly`): complete ``rotations``
    yielded; rotations dropped: ``partial_dropped`` (cut by the start or end of the packets or a sensor restart),
    ``incomplete_dropped`` (azimuth coverage under 95%), ``gap_dropped`` (a hole over 10 degrees); packets dropped:
    ``invalid_packets`` (not the sensor's: garbage, wrong header or factory bytes), ``duplicate_packets``,
    ``late_packets`` (arrived after their rotation was judged); sensor ``restarts`` (its clock or frame id went
    back)."""

    rotations: int = 0
    partial_dropped: int = 0
    incomplete_dropped: int = 0
    gap_dropped: int = 0
    invalid_packets: int = 0
    duplicate_packets: int = 0
    late_packets: int = 0
    restarts: int = 0

    @property
    def dropped(self) -> int:
        """Rotations dropped, every cause."""
        return self.partial_dropped + self.incomplete_dropped + self.gap_dropped

    def __iadd__(self, other: "DecodeStats") -> "DecodeStats":
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        return self

    def summary(self) -> str:
        """``partial rotations dropped N``, then each other cause that occurred with its count."""
        from flashsr.sources.assembly import MAX_GAP_DEG, MIN_COVERAGE

        causes = ((f"incomplete rotations (coverage < {MIN_COVERAGE:.0%}) dropped", self.incomplete_dropped),
                  (f"rotations with a gap > {MAX_GAP_DEG:g}\N{DEGREE SIGN} dropped", self.gap_dropped),
                  ("invalid packets", self.invalid_packets), ("duplicate packets", self.duplicate_packets),
                  ("late packets", self.late_packets), ("sensor restarts", self.restarts))
        return ", ".join([f"partial rotations dropped {self.partial_dropped}"]
                         + [f"{label} {n}" for label, n in causes if n])


class Capture:
    """A capture file as an iterable of :class:`Rotation` (each pass decodes the file again).

    Attributes:
        path: the capture file.
        sensor: the sensor's full-resolution layout (known on opening).
        kind: ``"velodyne"`` or ``"ouster"``.
        partial_dropped: partial rotations dropped by the last complete pass (None before one).
        corruption: where the file stops being a pcap (:meth:`PcapLayout.corruption`), None for a whole file: a
            pass yields the rotations before it, then raises :class:`CaptureError` naming it.
        stats: the :class:`DecodeStats` of the last complete pass, every cause (None before one).
    """

    def __init__(self, path: Path, sensor: Sensor, kind: str,
                 decode: Callable[[DecodeStats], Iterator[Rotation]]):
        self.path, self.sensor, self.kind = path, sensor, kind
        self.partial_dropped: int | None = None
        self.corruption: str | None = None
        self.stats: DecodeStats | None = None
        self._total: int | None = None
        self._decode = decode

    def __iter__(self) -> Iterator[Rotation]:
        stats = DecodeStats()
        try:
            yield from self._decode(stats)
        except ValueError as e:
            raise CaptureError(self.path, str(e)) from None
        if self.corruption is not None:
            raise CaptureError(self.path, self.corruption)
        self.partial_dropped, self._total, self.stats = stats.partial_dropped, stats.rotations, stats

    @property
    def rotations_total(self) -> int:
        """Number of complete rotations (decodes the capture once if no pass has finished yet)."""
        if self._total is None:
            for _ in self:
                pass
        return self._total

    def __repr__(self) -> str:
        return f"Capture({str(self.path)!r}, sensor={self.sensor.name!r}, kind={self.kind!r})"


def is_capture(path: "str | Path") -> bool:
    """True for a sensor capture file (``.pcap``, any case)."""
    return Path(path).suffix.lower() in CAPTURE_SUFFIXES


def find_metadata(path: "str | Path") -> Path | None:
    """The Ouster metadata JSON of capture ``path``: ``X.json`` beside ``X.pcap``, else the ``.json`` in its folder
    whose name (without suffix) is the longest prefix of the capture's (``A_1024x10_lb.pcap`` -> ``A_1024x10.json``);
    None when there is none."""
    path = Path(path)
    exact = path.with_suffix(".json")
    if exact.is_file():
        return exact
    stem = path.stem
    found = [p for p in path.parent.glob("*.json") if p.is_file() and stem.startswith(p.stem) and p.stem]
    return max(found, key=lambda p: len(p.stem)) if found else None


#: Largest record a pcap writer produces (libpcap's ``MAXIMUM_SNAPLEN``), bytes; a header saying more is corrupt.
_MAX_RECORD = 262144


class PcapLayout(NamedTuple):
    """What :func:`pcap_layout` found in a pcap of ``size`` bytes: ``records`` whole packet records, then
    ``corrupt_at`` (the byte offset of the first record header that is not one) or ``truncated`` (why the last
    record is cut off), or neither for a whole file."""

    records: int
    size: int
    corrupt_at: int | None = None
    truncated: str | None = None

    def corruption(self) -> str | None:
        """The problem to report for a capture read up to :attr:`corrupt_at` (None where there is none)."""
        if self.corrupt_at is None:
            return None
        return (f"corrupt record at byte offset {self.corrupt_at} (not a pcap record header; the "
                f"{self.size - self.corrupt_at} bytes from there were not read)")


def pcap_layout(path: "str | Path") -> PcapLayout:
    """Walk the record headers of the classic pcap ``path`` up to the first that is not one (lengths or a
    sub-second field no pcap writer produces: garbage written into the file) or a record cut off by the end of
    the file (:mod:`flashsr.sources.pcap`, the run's one reader of the file). Raises :class:`CaptureError` for a
    missing file, pcapng, any other format and a pcap without packets."""
    from flashsr.sources import pcap

    return pcap.read(path).layout


def check_pcap(path: "str | Path") -> PcapLayout:
    """:func:`pcap_layout`, also refusing (:class:`CaptureError`) a file cut off inside its last record and
    corrupt bytes before the first packet.

    Corrupt bytes after some packets are returned as :attr:`PcapLayout.corrupt_at`. Decision: the capture is read
    up to there and then fails (:class:`Capture` raises after the rotations before it; ``flashsr upsample`` writes
    those and exits 1, ``flashsr stream`` publishes them and exits 1); there is no resynchronisation past the
    garbage: a record header found by searching the bytes after it could be garbage too, and a capture that holds
    garbage is reported rather than read in part without a word.
    """
    layout = pcap_layout(path)
    if layout.truncated:
        raise CaptureError(path, layout.truncated)
    if layout.corrupt_at is not None and not layout.records:
        raise CaptureError(path, f"{layout.corruption()}: no packet before it")
    return layout


def open_capture(path: "str | Path", *, sensor: str | None = None,
                 metadata: "str | Path | None" = None) -> Capture:
    """Open a Velodyne or Ouster ``.pcap`` as a :class:`Capture` of full rotations.

    Args:
        path: the ``.pcap`` file.
        sensor: Velodyne model to decode as (``"vlp16"``, ``"hdl32e"``, ``"vlp32c"``, ...; see
            :data:`flashsr.sources.velodyne.MODELS`) where the packets do not say it or say it wrongly; it overrides
            the packets' product id. Ouster captures take their sensor from the metadata.
        metadata: Ouster metadata JSON; by default found beside the capture (:func:`find_metadata`). Giving it
            means the capture is an Ouster one.

    The sensor is detected when opening: Velodyne from the packets' product id (checked against their timing),
    Ouster from the metadata. Errors (:class:`CaptureError`) name the file and what to pass.
    """
    path = Path(path)
    if not is_capture(path):
        raise CaptureError(path, f"not a capture file (expected {', '.join(CAPTURE_SUFFIXES)})")
    corruption = check_pcap(path).corruption()
    capture = _open_decoder(path, sensor, metadata)
    capture.corruption = corruption
    return capture


def _open_decoder(path: Path, sensor: str | None, metadata: "str | Path | None") -> Capture:
    """The :class:`Capture` of a checked pcap: Velodyne from its packets, else Ouster with its metadata."""
    from flashsr.sources import ouster, velodyne

    meta = Path(metadata) if metadata is not None else None
    if meta is None and not velodyne.looks_like_velodyne(path):
        meta = find_metadata(path)
        if meta is None:
            raise CaptureError(path, "no Velodyne packets (1206-byte UDP payloads) in the capture and no Ouster "
                                     f"metadata JSON beside it ({path.with_suffix('.json').name} or a prefix of the "
                                     "name); pass metadata=PATH (--metadata) for an Ouster capture")
    if meta is not None:
        if sensor is not None:
            warnings.warn(f"{path}: an Ouster capture takes its sensor from the metadata; sensor={sensor!r} ignored")
        return ouster.open_pcap(path, meta)
    try:
        return velodyne.open_pcap(path, sensor)
    except ValueError as e:
        raise CaptureError(path, str(e)) from None


def rotation_name(path: "str | Path", rot: Rotation) -> str:
    """The name of a capture's rotation as a scan: ``<capture stem>_r<index, 6 digits>`` (``drive_r000012``)."""
    from flashsr.io import output_name

    return f"{output_name(path, '')}_r{rot.index:06d}"


def bag_root(path: "str | Path") -> Path:
    """The path rosbags opens: a ``.bag`` file, or the folder of a ROS 2 bag (given as it or a file inside it; a
    ``.db3`` means its folder even when the ``metadata.yaml`` beside it is missing)."""
    path = Path(path)
    if path.is_file() and path.suffix in (".db3", ".mcap", ".yaml") and (
            path.suffix == ".db3" or (path.parent / "metadata.yaml").is_file()):
        return path.parent
    return path


def ros2_storage(folder: "str | Path") -> list[Path]:
    """The sqlite3 storage files (``*.db3``) of a ROS 2 bag folder, sorted."""
    return sorted(p for p in Path(folder).glob("*.db3") if p.is_file())


def is_bag(path: "str | Path") -> bool:
    """True for a ROS 1 ``.bag`` path (existing or not, so that a missing one is reported as a bag) or a ROS 2
    bag folder (or a file inside one); decided without importing rosbags. A folder holding ``.db3`` files but no
    ``metadata.yaml`` is a bag too, one that cannot be opened (:func:`flashsr.sources.rosbag.bag_format` says how to
    rebuild it), never a folder of scans whose ``.db3`` is skipped and whose other files are read instead."""
    root = bag_root(path)
    return root.suffix == ".bag" or (root.is_dir() and ((root / "metadata.yaml").is_file() or bool(ros2_storage(root))))


def rotation_image(rot: Rotation, sensor: Sensor | None = None) -> np.ndarray:
    """``(H, W)`` float32 range image in metres of ``rot`` for ``sensor`` (default its own): its points projected
    (:func:`flashsr.projection.project`) on the rows of their rings (:attr:`Rotation.rows`) where ``sensor`` has
    the rotation's beams (rows counted from its ``row0``), else on rows from their elevations.

    Decision (issue 22, "one Ouster path"): an Ouster rotation is its points projected, as ``flashsr upsample`` and
    ``stream`` see it, not the SDK's destaggered image, whose pixels lie 0.48 m from the measured points on average
    where the projected ones lie 0.045 m away (OS1-128 capture; benchmarks/README.md, "One Ouster path")."""
    from flashsr.projection import project

    sensor = sensor or rot.sensor
    rows = None
    if sensor.beams == rot.sensor.beams:
        rows = rot.rows if sensor.row0 == rot.sensor.row0 else sensor.beams - 1 - rot.rows
    return project(rot.points, sensor, rows=rows).range
