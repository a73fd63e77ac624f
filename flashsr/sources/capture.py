"""What every source of rotations yields and raises: :class:`Rotation`, :class:`Capture`, :class:`DecodeStats` and
:class:`CaptureError` (imported from :mod:`flashsr.sources`, the front door). In a module of their own so that the
decoders (:mod:`flashsr.sources.velodyne`, :mod:`flashsr.sources.ouster`), which the front door opens, import them
without importing it: no circle.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from flashsr.io import ScanFileError
from flashsr.sensors import Sensor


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
