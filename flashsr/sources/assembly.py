"""Rotation assembly: validated packets of a spinning LiDAR -> complete sweeps, judged by their azimuth coverage.

One assembler serves every sensor (Velodyne, Ouster) and both paths (capture files, the live stream). The sensor
module validates each packet and places it: ``index``, the sweep it belongs to (counting up; Velodyne from the
wraps of its azimuth, Ouster from its frame id), and ``position``, where its last firing is (the sensor's azimuth
units, ``circle`` of them per turn; a packet covers the step between packets up to it). The assembler:

- keeps the sweep before the newest open for ``hold`` more packets, so that a packet overtaken by the first
  packets of the next sweep (an adjacent pair swapped at the wrap) still joins its own sweep; a packet later than
  that is dropped and counted (``late_packets``), never joined to another sweep;
- drops a packet whose position its sweep already holds (``duplicate_packets``);
- judges every finished sweep on the turn it should cover, ``(lo, lo + circle]``: it must cover at least
  :data:`MIN_COVERAGE` of it, with no hole wider than :data:`MAX_GAP_DEG` (the holes at the two ends of the sweep
  make one hole in the cloud, so they are added). A sweep that fails is dropped and counted by cause, in this
  order: ``partial_dropped`` (the hole is where the start or end of the packets, or a sensor restart, cut it),
  ``incomplete_dropped`` (coverage), ``gap_dropped``.

The complete sweeps come out as their packets in position order: a reordered stream decodes as the ordered one.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from flashsr.sources.capture import DecodeStats

#: Least share of its turn a rotation must cover to be published.
MIN_COVERAGE = 0.95
#: Widest hole (degrees of azimuth without a packet) a published rotation may have.
MAX_GAP_DEG = 10.0
#: Packets of the next sweep that may still arrive before a late packet of the previous one.
HOLD_PACKETS = 4


@dataclass
class _Sweep:
    lo: float  # positions above it belong to the sweep
    first: bool  # the first sweep since the packets (re)started
    positions: list[float] = field(default_factory=list)
    items: list[Any] = field(default_factory=list)
    seen: set[float] = field(default_factory=set)


def holes(positions: np.ndarray, lo: float, circle: float) -> np.ndarray:
    """Uncovered azimuth (sensor units) before each packet of a sweep and after its last one.

    Args:
        positions: ``(N,)`` positions of the sweep's packets (their last firing), distinct, any order.
        lo: the sweep covers ``(lo, lo + circle]``.
        circle: positions per turn.

    Returns:
        ``(N + 1,)`` float64: entry 0 the hole between ``lo`` and the first packet's span, entry ``i`` the hole
        between packets ``i - 1`` and ``i`` (sorted), the last the rest of the turn after the last packet. A
        packet's span is the median step between the sweep's packets; steps within half a span of it leave no
        hole (the sensor's step varies by a few units).
    """
    p = np.sort(np.asarray(positions, dtype=np.float64))
    steps = np.diff(p)
    span = float(np.median(steps)) if len(steps) else 0.0
    out = np.diff(np.concatenate(([lo], p, [lo + circle + span]))) - span
    out[out <= span / 2] = 0.0
    return out


class Assembler:
    """Sweeps from placed packets (see the module doc); drops are counted in ``stats``
    (:class:`~flashsr.sources.DecodeStats`).

    Args:
        circle: sensor positions per turn (Velodyne 36000 hundredths of a degree; Ouster columns per frame).
        stats: where the drops are counted.
        hold: packets of the newest sweep after which the one before it is judged.
    """

    def __init__(self, circle: int, stats: DecodeStats, *, hold: int = HOLD_PACKETS) -> None:
        self.circle, self.stats, self.hold = circle, stats, hold
        self._open: dict[int, _Sweep] = {}  # the newest sweep and, for `hold` packets, the one before it
        self._newest: int | None = None
        self._wait = 0

    def add(self, index: int, position: float, item: Any, lo: float) -> list[list[Any]]:
        """Place one valid packet (``item``) at ``position`` of sweep ``index``; ``lo`` is the lower bound of the
        sweep, used when this packet opens it (the first sweep of a Velodyne stream: just below its first packet).
        Returns the sweeps judged complete by it: lists of items in position order."""
        done: list[list[Any]] = []
        if self._newest is None or index > self._newest:
            for k in [k for k in self._open if k < index - 1]:  # a sweep skipped: nothing waits for late packets
                done += self._judge(k, cut=False)
            self._open[index] = _Sweep(lo, self._newest is None)
            self._newest, self._wait = index, self.hold
        elif index < self._newest and index not in self._open:
            self.stats.late_packets += 1
            return done
        sweep = self._open[index]
        if position in sweep.seen:
            self.stats.duplicate_packets += 1
            return done
        sweep.seen.add(position)
        sweep.positions.append(position)
        sweep.items.append(item)
        if index == self._newest and self._wait > 0:
            self._wait -= 1
            if self._wait == 0 and index - 1 in self._open:
                done += self._judge(index - 1, cut=False)
        return done

    def flush(self, *, cut: bool) -> list[list[Any]]:
        """Judge every open sweep and start over: at the end of the packets, a sensor restart (``cut``: the newest
        sweep's missing end is the cut's) or a pause in the packets (``cut=False``: a loss)."""
        done: list[list[Any]] = []
        for k in sorted(self._open):
            done += self._judge(k, cut=cut and k == self._newest)
        self._newest = None
        return done

    def _judge(self, index: int, *, cut: bool) -> list[list[Any]]:
        sweep = self._open.pop(index)
        hole = holes(np.asarray(sweep.positions), sweep.lo, self.circle)
        covered = 1.0 - float(hole.sum()) / self.circle
        wide = max(float(hole[1:-1].max(initial=0.0)), float(hole[0] + hole[-1])) * 360.0 / self.circle
        if covered >= MIN_COVERAGE and wide <= MAX_GAP_DEG:
            return [[sweep.items[i] for i in np.argsort(sweep.positions, kind="stable")]]
        if (cut and hole[-1] > 0) or (sweep.first and hole[0] > 0):
            self.stats.partial_dropped += 1
        elif covered < MIN_COVERAGE:
            self.stats.incomplete_dropped += 1
        else:
            self.stats.gap_dropped += 1
        return []
