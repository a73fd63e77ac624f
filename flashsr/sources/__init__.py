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
from pathlib import Path

import numpy as np

from flashsr.sensors import Sensor
from flashsr.sources import pcap
from flashsr.sources.capture import Capture, CaptureError, DecodeStats, Rotation
from flashsr.sources.pcap import PcapLayout

CAPTURE_SUFFIXES = (".pcap",)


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


def pcap_layout(path: "str | Path") -> PcapLayout:
    """Walk the record headers of the classic pcap ``path`` up to the first that is not one (lengths or a
    sub-second field no pcap writer produces: garbage written into the file) or a record cut off by the end of
    the file (:mod:`flashsr.sources.pcap`, the run's one reader of the file). Raises :class:`CaptureError` for a
    missing file, pcapng, any other format and a pcap without packets."""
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
