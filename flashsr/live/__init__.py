"""Live streaming: rotations assembled from UDP packets as they arrive, up-sampled under the frame-dropping
policy of :mod:`flashsr.stream`, published to Foxglove and/or MCAP (:mod:`flashsr.live.publish`).

Threads: a receiver thread reads the socket (:class:`~flashsr.live.udp.UdpReceiver`) and decodes the packets
into rotations (:mod:`flashsr.sources`: packets checked, reordered ones put back in place, duplicates dropped,
rotations without full azimuth coverage dropped, each counted by cause; :mod:`flashsr.sources.assembly`) and
stamps each with the receipt time (the kernel's, :mod:`flashsr.live.udp`) of the last packet the decoder read
before yielding it: the packet that released the rotation, :data:`~flashsr.sources.assembly.HOLD_PACKETS` packets
after its last one (a late packet of it may still come until then). The calling thread up-samples and publishes
them through :func:`flashsr.stream.apply_policy`
(``"drop-oldest"``: always the newest complete rotation, older waiting ones dropped; ``"block"``: every one).
A pcap replay runs in a third thread and sends the capture to the receiver over loopback
(:func:`~flashsr.live.udp.replay`).

Latency of a frame: from that arrival time to the return of the publish call (WebSocket queue and MCAP write
included).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from flashsr.errors import Stopped
from flashsr.live.publish import Publisher
from flashsr.live.udp import Packet, UdpReceiver, replay
from flashsr.sensors import Sensor
from flashsr.sources import DecodeStats, Rotation
from flashsr.sources.driver_fields import DenseCloud
from flashsr.stream import Policy, StreamResult, apply_policy

#: ``decode(packets, stats) -> complete rotations``: a packet decoder of :mod:`flashsr.sources` over received
#: datagrams, counting rotations, and the rotations and packets it dropped by cause, in ``stats``.
Decoder = Callable[[Iterator[Packet], DecodeStats], Iterator[Rotation]]


def velodyne_decoder(model: str | None = None) -> Decoder:
    """Velodyne packets (host receipt time as the packet stamp) -> rotations; ``model`` a
    :data:`flashsr.sources.velodyne.MODELS` name, None: detected from the packets. Its clouds' frame
    (``frame_id``): velodyne_pointcloud's ``velodyne``."""
    from flashsr.sources import velodyne

    def decode(packets: Iterator[Packet], stats: DecodeStats) -> Iterator[Rotation]:
        return velodyne.decode_packets(((p.wall_s, p.data) for p in packets), model=model, stats=stats)
    decode.frame_id = "velodyne"
    return decode


def ouster_decoder(metadata: str) -> Decoder:
    """Ouster lidar packets -> rotations, ``metadata`` the sensor's metadata JSON text. Its clouds' frame
    (``frame_id``): ouster-ros' ``os_sensor``, the frame the decoded points are in (the metadata's
    lidar-to-sensor transform applied)."""
    from flashsr.sources import ouster

    def decode(packets: Iterator[Packet], stats: DecodeStats) -> Iterator[Rotation]:
        return ouster.decode_packets((p.data for p in packets), metadata, stats=stats)
    decode.frame_id = "os_sensor"
    return decode


class _RotationUpsampler:
    """``upsample(rotation) -> (rotation, DenseCloud)``, for :func:`flashsr.stream.apply_policy`: the dense cloud
    with the driver fields ``ring`` and ``time`` (:mod:`flashsr.sources.driver_fields`). Each rotation goes onto
    its sensor made denser, or with ``drop_beams`` (a full-resolution sensor thinned first) onto the sensor itself;
    a learned model trained for another sensor than the stream's is refused at the first rotation
    (:func:`flashsr.infer.target_sensor`)."""

    def __init__(self, upsampler: Any, drop_beams: int | None = None) -> None:
        self.upsampler, self.drop_beams = upsampler, drop_beams
        self.targets: dict[Sensor, Sensor] = {}

    def warm_up(self, sensor: Sensor | None) -> None:
        """Up-sample an empty scan onto ``sensor``'s target (None: the up-sampler's default sensor), so the first
        rotation pays no set-up (a compiled model compiles here, for that shape)."""
        target = None if sensor is None else self._target(sensor)
        self.upsampler.upsample(np.zeros((0, 4), np.float32), sensor=target)

    def _target(self, sensor: Sensor) -> Sensor:
        from flashsr.infer import target_sensor

        if sensor not in self.targets:
            self.targets[sensor] = target_sensor(self.upsampler, sensor, self.drop_beams)
        return self.targets[sensor]

    def upsample(self, rotation: Rotation) -> tuple[Rotation, DenseCloud]:
        from flashsr.infer import upsample_fields

        return rotation, upsample_fields(self.upsampler, rotation.points[:, :4], rotation.rows, rotation.time_s,
                                         sensor=self._target(rotation.sensor), drop_beams=self.drop_beams,
                                         rows=rotation.rows)


class _Rotations:
    """Complete rotations in arrival order: filled by the receiver thread, read as :class:`flashsr.stream.Arrivals`
    and as the frame iterator by :func:`flashsr.stream.apply_policy` (a frame is freed once pulled)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._items: dict[int, Rotation] = {}
        self._times: list[float] = []
        self._closed = False
        self._error: BaseException | None = None

    def put(self, rotation: Rotation, arrival_s: float) -> None:
        with self._cond:
            self._items[len(self._times)] = rotation
            self._times.append(arrival_s)
            self._cond.notify_all()

    def close(self, error: BaseException | None = None) -> None:
        with self._cond:
            self._closed, self._error = True, error
            self._cond.notify_all()

    def _wait_for(self, index: int) -> int:
        with self._cond:  # short timeouts keep the main thread responsive to Ctrl-C
            while len(self._times) <= index and not self._closed:
                self._cond.wait(0.25)
            if self._error is not None:
                raise self._error
            return len(self._times)

    def wait(self, index: int) -> int:
        return max(self._wait_for(index) - 1, index)

    def time(self, index: int) -> float:
        return self._times[index]

    def frames(self) -> Iterator[Rotation]:
        index = 0
        while self._wait_for(index) > index:
            with self._cond:
                rotation = self._items.pop(index)
            yield rotation
            index += 1


@dataclass
class FrameLog:
    """One published frame: ``index`` among complete rotations, ``stamp_s`` (s since the epoch), point counts,
    ``dropped_before`` (rotations skipped since the previous one), ``compute_s`` (up-sampling) and
    ``latency_s`` (last packet received -> published), seconds."""

    index: int
    stamp_s: float
    points_in: int
    points_out: int
    dropped_before: int
    compute_s: float
    latency_s: float

    def line(self) -> str:
        return (f"frame {self.index} stamp {self.stamp_s:.3f}: {self.points_in} -> {self.points_out} points, "
                f"compute {self.compute_s * 1e3:.1f} ms, latency {self.latency_s * 1e3:.1f} ms, "
                f"dropped before {self.dropped_before}")


@dataclass
class LiveStats:
    """Counts of a stream: complete rotations received (``frames_in``), ``upsampled`` (each also published),
    ``dropped`` by the policy, the decoder's counts (``decoded``: rotations it dropped, as partial, incomplete or
    with a gap, and packets it dropped, as invalid, duplicate or late; :class:`~flashsr.sources.DecodeStats`),
    datagrams received and, for a replay, sent; per-frame latencies (s); the interrupt that ended it, if one did
    (Ctrl-C's ``KeyboardInterrupt``, or :class:`flashsr.errors.Stopped` for SIGTERM/SIGHUP under
    :class:`flashsr.errors.stop_signals`)."""

    frames_in: int = 0
    upsampled: int = 0
    dropped: int = 0
    decoded: DecodeStats = field(default_factory=DecodeStats)
    packets: int = 0
    packets_sent: int | None = None
    latencies_s: list[float] = field(default_factory=list)
    interrupt: KeyboardInterrupt | None = None

    @property
    def interrupted(self) -> bool:
        """Whether Ctrl-C or a stop signal ended the stream."""
        return self.interrupt is not None

    def summary(self) -> str:
        lat = np.asarray(self.latencies_s) * 1e3
        latency = (f"latency median {np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms, max "
                   f"{lat.max():.1f} ms" if lat.size else "no latency (nothing published)")
        lost = (f", {self.packets_sent - self.packets} of {self.packets_sent} replayed packets lost"
                if self.packets_sent is not None and self.packets_sent > self.packets else "")
        return (f"frames in {self.frames_in}, up-sampled {self.upsampled}, dropped {self.dropped}, "
                f"{self.decoded.summary()}; {latency}; {self.packets} packets{lost}"
                + (f" ({_stopped_by(self.interrupt)})" if self.interrupted else ""))


def _stopped_by(interrupt: KeyboardInterrupt) -> str:
    return f"stopped by {interrupt.name}" if isinstance(interrupt, Stopped) else "interrupted"


def _receive(receiver: UdpReceiver, decode: Decoder, rotations: _Rotations, stats: LiveStats,
             capture_times: dict[bytes, float] | None = None) -> None:
    last = [0.0]  # receipt time of the newest packet handed to the decoder

    def packets() -> Iterator[Packet]:
        for packet in receiver.packets():
            last[0] = packet.mono_s
            stats.packets += 1
            if capture_times is not None:  # a replay: the packet's own time in the capture
                packet = packet._replace(wall_s=capture_times.pop(packet.data, packet.wall_s))
            yield packet

    try:
        for rotation in decode(packets(), stats.decoded):
            stats.frames_in += 1
            rotations.put(rotation, last[0])
    except BaseException as e:  # noqa: BLE001 - handed to the main thread, which raises it
        rotations.close(e)
    else:
        rotations.close()


def run(receiver: UdpReceiver, decode: Decoder, upsampler: Any, publisher: Publisher, *,
        policy: Policy = "drop-oldest", frame_id: str | None = None,
        replay_packets: Iterable[tuple[float, bytes]] | None = None, realtime: bool = True,
        drop_beams: int | None = None, sensor: Sensor | None = None,
        on_frame: Callable[[FrameLog], None] | None = None) -> LiveStats:
    """Receive, up-sample and publish until the receiver ends (the end of a replay, :meth:`UdpReceiver.stop`)
    or Ctrl-C, or another ``KeyboardInterrupt`` (``interrupted`` in the result; the caller still closes
    ``publisher``). Errors of the decoder, the replay or the up-sampler are raised here once the threads have
    stopped.

    Args:
        receiver: the bound socket; a replay needs one made with ``end_on_empty=True``.
        decode: :func:`velodyne_decoder` or :func:`ouster_decoder` (any ``packets -> rotations``).
        upsampler: an :class:`~flashsr.infer.Upsampler` (``factor``, ``offset``, ``upsample``); each rotation is
            up-sampled to its sensor made denser (:meth:`flashsr.sensors.Sensor.high_res`). An empty scan is
            up-sampled first, as a warm-up: of ``sensor`` (the stream's, where it is known before the first packet),
            so a compiled model is compiled for the stream's shape before the receiver starts.
        publisher: where the clouds go; ``frame_id`` is their frame (default: the decoder's ``frame_id``, the ROS
            driver's frame, else the rotation's sensor name).
        policy: ``"drop-oldest"`` or ``"block"`` (:mod:`flashsr.stream`).
        replay_packets: ``(capture time s, payload)`` to send to the receiver's port on 127.0.0.1 from a thread
            (:func:`~flashsr.live.udp.replay`), ``realtime`` or as fast as the receiver reads. The packets then
            carry their capture time, not their receipt time, so Velodyne rotations are stamped on the capture's
            clock (Ouster rotations always carry the sensor's own timestamps).
        drop_beams: the stream is a full-resolution sensor: keep rows ``offset::drop_beams`` of each rotation and
            up-sample them back onto the sensor's own layout (a model trained for it at 1/``drop_beams``).
        on_frame: called with each published frame's :class:`FrameLog`.
    """
    frames = _RotationUpsampler(upsampler, drop_beams)
    frames.warm_up(sensor)
    stats, rotations, stop = LiveStats(), _Rotations(), threading.Event()
    sender = None if replay_packets is None else _Replay(replay_packets, receiver, realtime, stats, stop)
    threads = [threading.Thread(target=_receive, name="flashsr-receive", daemon=True,
                                args=(receiver, decode, rotations, stats, sender.capture_times if sender else None))]
    if sender is not None:
        threads.append(threading.Thread(target=sender.send, name="flashsr-replay", daemon=True))
    for thread in threads:
        thread.start()
    try:
        results = apply_policy(rotations.frames(), rotations, frames, policy)
        _publish(results, rotations, publisher, frame_id or getattr(decode, "frame_id", None), stats, on_frame)
    except KeyboardInterrupt as e:  # Ctrl-C, or a stop signal under flashsr.errors.stop_signals
        stats.interrupt = e
    finally:
        stop.set()
        receiver.stop()
        for thread in threads:
            thread.join()
    if sender is not None and sender.error is not None:
        raise sender.error
    return stats


@dataclass
class _Replay:
    """The sender of a replay (:func:`run`'s ``replay_packets``, ``(capture time s, payload)``) to ``receiver``'s
    port, run in its own thread by :meth:`send`; it records each payload's capture time in ``capture_times`` (for
    :func:`_receive`), the packets sent in ``stats.packets_sent``, and keeps its error for the calling thread."""

    packets: Iterable[tuple[float, bytes]]
    receiver: UdpReceiver
    realtime: bool
    stats: LiveStats
    stop: threading.Event
    capture_times: dict[bytes, float] = field(default_factory=dict)
    error: Exception | None = None

    def _recorded(self) -> Iterator[tuple[float, bytes]]:
        for stamp, data in self.packets:
            self.capture_times[data] = stamp
            yield stamp, data

    def send(self) -> None:
        """Replay the packets (:func:`~flashsr.live.udp.replay`) until they end or ``stop`` is set."""
        try:
            self.stats.packets_sent = replay(self._recorded(), self.receiver.port, realtime=self.realtime,
                                             received_bytes=lambda: self.receiver.received_bytes, stop=self.stop)
        except Exception as e:  # noqa: BLE001 - raised in the calling thread once the stream has ended
            self.error = e


def _publish(results: Iterable[StreamResult], rotations: _Rotations, publisher: Publisher, frame_id: str | None,
             stats: LiveStats, on_frame: Callable[[FrameLog], None] | None) -> None:
    """Publish each up-sampled rotation of ``results`` (in ``frame_id``, else its sensor's name) with its input
    points, counting it, the rotations dropped before it and its latency (from its arrival) in ``stats``."""
    for result in results:
        rotation, dense = result.points
        publisher.publish(dense, rotation.points, frame_id or rotation.sensor.name, rotation.stamp_s)
        latency = time.monotonic() - rotations.time(result.frame_id)
        stats.upsampled += 1
        stats.dropped += result.dropped_before
        stats.latencies_s.append(latency)
        if on_frame is not None:
            on_frame(FrameLog(result.frame_id, rotation.stamp_s, len(rotation.points), len(dense.points),
                              result.dropped_before, result.compute_s, latency))
