"""Real-time streaming: up-sample a sequence of scans that arrive at a fixed rate, dropping frames when late.

Timing model: frame ``i`` of the source *arrives* at ``t0 + i / rate_hz`` (``t0``: the first ``clock()`` reading;
frame 0 is there at once), as from a LiDAR spinning at ``rate_hz``. The source is pulled lazily: a folder's files
are read only when their frame is processed, a generator is advanced as far as the frame being fetched (frames
it yields but that are dropped are discarded unprocessed).

Policies, applied whenever the up-sampler becomes free:

- ``"drop-oldest"``: process the newest frame that has arrived; all older unprocessed frames are dropped and
  counted in that result's ``dropped_before``. If nothing new has arrived, wait for the next frame. Latency stays
  bounded by about one processing time plus one frame period; throughput is whatever the model sustains.
- ``"block"``: process every frame in order, never drop (``dropped_before`` is 0); when processing is slower than
  ``rate_hz`` the backlog and thus the latency grow without bound (an offline replay).

``latency_s`` is the time from a frame's arrival to its result (queueing included); ``compute_s`` is the
up-sampling time alone. Reading a frame's file counts as processing. Errors from reading or up-sampling propagate.

The policies themselves live in :func:`apply_policy`, which takes the arrival times from any :class:`Arrivals`:
:func:`stream` uses the fixed-rate schedule above, :mod:`flashsr.live` the real arrival of rotations from a
sensor.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Literal, Protocol

import numpy as np

from flashsr.data.layouts import find_scans
from flashsr.io import read_scan

Policy = Literal["drop-oldest", "block"]
_END = object()


@dataclass
class StreamResult:
    """One processed frame.

    Attributes:
        points: the up-sampled scan, ``(N, C)`` float32 (what ``upsampler.upsample`` returns).
        latency_s: seconds from the frame's arrival to this result.
        frame_id: index of the frame in the source (0-based).
        dropped_before: frames skipped since the previous result (always 0 with ``"block"``).
        compute_s: seconds spent reading and up-sampling this frame.
    """

    points: np.ndarray
    latency_s: float
    frame_id: int
    dropped_before: int
    compute_s: float


def _frames(source: "str | Path | Iterable[np.ndarray]") -> Iterator["np.ndarray | Path"]:
    if isinstance(source, (str, Path)):
        return iter(find_scans(source))
    return iter(source)


def stream(source: "str | Path | Iterable[np.ndarray]", upsampler: Any, rate_hz: float = 10.0,
           policy: Policy = "drop-oldest", *, clock: Callable[[], float] = time.monotonic,
           sleep: Callable[[float], None] = time.sleep, columns: int | None = None,
           **upsample_kwargs) -> Iterator[StreamResult]:
    """Yield up-sampled frames of ``source`` in real time (see module docstring for the timing and policies).

    Args:
        source: a folder of scans (walked sorted, :func:`flashsr.data.layouts.find_scans`) or an iterable of
            ``(N, C)`` point arrays.
        upsampler: anything with ``upsample(points, **upsample_kwargs) -> points``, e.g. a
            :class:`~flashsr.infer.Upsampler`.
        rate_hz: frame rate of the source (> 0).
        policy: ``"drop-oldest"`` or ``"block"``.
        clock, sleep: time source (seconds) and wait function; inject fakes for deterministic tests.
        columns: float32 values per point for raw ``.bin`` files.
        upsample_kwargs: passed to ``upsampler.upsample`` (``sensor``, ``drop_beams``, ``mc_samples``, ...).
    """
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    yield from apply_policy(_frames(source), _Schedule(rate_hz, clock, sleep), upsampler, policy, clock=clock,
                            columns=columns, **upsample_kwargs)


class Arrivals(Protocol):
    """When the frames of a source arrive (frame ``i`` is the ``i``-th item of the source)."""

    def wait(self, index: int) -> int:
        """Block until frame ``index`` has arrived or the source has ended; return the newest frame arrived by
        then (``>= index``; ``index`` itself when the source ended before it, which the frames then show)."""

    def time(self, index: int) -> float:
        """The arrival time of frame ``index``, in seconds of the ``clock`` given to :func:`apply_policy`."""


class _Schedule:
    """Frame ``i`` arrives at ``t0 + i / rate_hz``, ``t0`` the first ``clock()`` reading."""

    def __init__(self, rate_hz: float, clock: Callable[[], float], sleep: Callable[[float], None]) -> None:
        self.rate_hz, self.clock, self.sleep = rate_hz, clock, sleep
        self.t0 = clock()

    def wait(self, index: int) -> int:
        now = self.clock()
        arrived = math.floor((now - self.t0) * self.rate_hz + 1e-9)  # newest frame that has arrived by now
        if arrived < index:  # up to date: wait for the next frame
            self.sleep(max(self.time(index) - now, 0.0))
            arrived = index
        return arrived

    def time(self, index: int) -> float:
        return self.t0 + index / self.rate_hz


def apply_policy(frames: Iterator[Any], arrivals: Arrivals, upsampler: Any, policy: Policy = "drop-oldest", *,
                 clock: Callable[[], float] = time.monotonic, columns: int | None = None,
                 **upsample_kwargs) -> Iterator[StreamResult]:
    """The policies of the module docstring over ``frames`` (pulled lazily; a :class:`~pathlib.Path` is read
    with :func:`flashsr.io.read_scan`, anything else goes to ``upsampler.upsample`` as it is), which arrive as
    ``arrivals`` says; arguments as in :func:`stream`."""
    if policy not in ("drop-oldest", "block"):
        raise ValueError(f"policy must be 'drop-oldest' or 'block', got {policy!r}")
    next_id = 0  # first frame not yet processed or dropped
    while True:
        arrived = arrivals.wait(next_id)
        target = arrived if policy == "drop-oldest" else next_id
        skipped = list(itertools.islice(frames, target - next_id))
        item = next(frames, _END)
        if item is _END:  # source exhausted: the newest frame there is may be one of the skipped ones
            if not skipped:
                return
            item, target = skipped.pop(), next_id + len(skipped)
        start = clock()
        points = read_scan(item, columns=columns) if isinstance(item, Path) else item
        out = upsampler.upsample(points, **upsample_kwargs)
        done = clock()
        yield StreamResult(out, done - arrivals.time(target), target, target - next_id, done - start)
        next_id = target + 1
