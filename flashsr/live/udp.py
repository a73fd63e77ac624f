"""UDP transport of LiDAR packets: a receiver bound to a port, pcap captures read with the run's one reader of
the file (:mod:`flashsr.sources.pcap`), and their replay to a loopback port (so that a replay goes through the same socket path as a live sensor).

A replay ends with one empty datagram: a receiver made with ``end_on_empty=True`` stops there once it has read
every packet before it (loopback UDP keeps the order), so the end of a replay needs no timeout.

Receipt times are the kernel's (``SO_TIMESTAMPNS``, Linux): when a datagram reached the socket, not when this
process got round to reading it, so a busy process neither hides the time packets wait in the socket buffer
from the latency nor makes a burst of them look like a gap in the sensor's stream. Elsewhere they are read with
``time.time()`` after ``recv``.
"""
from __future__ import annotations

import collections
import errno
import itertools
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator, NamedTuple

#: ``SO_TIMESTAMPNS`` (= ``SCM_TIMESTAMPNS``) on Linux; the socket module does not export it.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None

#: Most bytes a ``--rate max`` replay sends ahead of the receiver: well inside a default socket buffer
#: (``net.core.rmem_default``: 208 KiB), so none are lost.
MAX_AHEAD_BYTES = 128 << 10


class PortInUseError(ValueError):
    """The UDP port is taken (another driver or receiver is bound to it)."""


class PcapError(ValueError):
    """A capture that cannot be read (missing, not a classic pcap, unknown link type, corrupt, no UDP packets)."""


class Packet(NamedTuple):
    """One received datagram and its receipt time, s: ``wall_s`` since the epoch, ``mono_s`` the same instant on
    the ``time.monotonic`` clock."""

    mono_s: float
    wall_s: float
    data: bytes


def _kernel_time(ancillary: list[tuple[int, int, bytes]]) -> float | None:
    """The ``SCM_TIMESTAMPNS`` receipt time (s since the epoch) among a ``recvmsg``'s ancillary data, else None."""
    for level, kind, raw in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
            sec, nsec = struct.unpack("qq", raw[:16])
            return sec + nsec * 1e-9
    return None


class UdpReceiver:
    """A UDP socket bound to ``host:port`` (port 0: a free one, see :attr:`port`).

    Args:
        port: UDP port; raises :class:`PortInUseError` when it is taken, ``ValueError`` for other bind errors
            (a port below 1024 without the privilege, an address not on this host).
        host: address to bind (``"0.0.0.0"``: every interface, where a sensor's packets arrive).
        end_on_empty: stop at an empty datagram (the end mark of :func:`replay`).
        rcvbuf: requested socket receive buffer, bytes (the kernel caps it at ``net.core.rmem_max``).
    """

    def __init__(self, port: int, host: str = "0.0.0.0", *, end_on_empty: bool = False,
                 rcvbuf: int = 8 << 20) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            if e.errno == errno.EADDRINUSE:
                raise PortInUseError(f"UDP port {port} on {host} is in use (another driver or flashsr stream is "
                                     f"bound to it)") from None
            raise ValueError(f"UDP port {port} on {host}: cannot bind ({e.strerror})") from None
        if _SO_TIMESTAMPNS is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self.sock.settimeout(0.2)
        self.port: int = self.sock.getsockname()[1]
        self.end_on_empty = end_on_empty
        self.received = self.received_bytes = 0  # datagrams and payload bytes read so far (not the end mark)
        self._stop = threading.Event()

    def packets(self) -> Iterator[Packet]:
        """Datagrams as they arrive, until :meth:`stop` (checked every 0.2 s) or the end mark of a replay."""
        while not self._stop.is_set():
            try:
                data, ancillary, _, _ = self.sock.recvmsg(65535, socket.CMSG_SPACE(16))
            except socket.timeout:
                continue
            now_wall, now_mono = time.time(), time.monotonic()
            if not data and self.end_on_empty:
                return
            self.received += 1
            self.received_bytes += len(data)
            wall = _kernel_time(ancillary) or now_wall
            yield Packet(now_mono - (now_wall - wall), wall, data)

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.sock.close()


def _datagrams(path: Path) -> Iterator[tuple[int, float, bytes]]:
    """``(destination port, capture time s, payload)`` of every UDP/IPv4 datagram of a capture (the run's one
    reader of the file, :mod:`flashsr.sources.pcap`), up to its corrupt bytes if any (then :class:`PcapError`)."""
    from flashsr.sources import CaptureError, pcap

    try:
        capture = pcap.read(path)
        yield from capture.datagrams()
    except CaptureError as e:
        raise PcapError(str(e)) from None
    corruption = capture.layout.corruption()
    if corruption is not None:
        raise PcapError(f"{path}: {corruption}")


def read_pcap(path: "str | Path", port: int) -> Iterator[tuple[float, bytes]]:
    """The UDP payloads sent to ``port`` in a capture, in order, with their capture time (s since the epoch).

    Raises :class:`PcapError` (at the first ``next``) when the file is missing, not a classic pcap (pcapng is
    refused, as :func:`flashsr.sources.check_pcap` does), or of a link type other than Ethernet, Linux cooked, raw
    IP or BSD loopback; a truncated capture ends at its last whole packet; a pcap with corrupt bytes inside raises
    :class:`PcapError` naming their offset after the packets before them. Frames that are not UDP over IPv4 are
    skipped; IPv4 fragments are reassembled.
    """
    return ((ts, data) for dport, ts, data in _datagrams(Path(path)) if dport == port)


def loop_pcap(path: "str | Path", port: int, loops: int = 1) -> Iterator[tuple[float, bytes]]:
    """:func:`read_pcap` ``loops`` times (0: forever), each pass shifted in time to start one packet interval after
    the previous one ended, so a real-time replay of the passes keeps the sensor's rate."""
    shift, passes = 0.0, itertools.count() if loops == 0 else range(loops)
    for _ in passes:
        first = last = interval = None
        for stamp, data in read_pcap(path, port):
            if last is not None:
                interval = stamp - last
            first, last = stamp if first is None else first, stamp
            yield stamp + shift, data
        if first is None:
            return
        shift += last - first + (interval or 0.0)


def lidar_port(path: "str | Path", probe: int = 1000) -> int:
    """The UDP destination port most of the first ``probe`` datagrams of a capture go to: the lidar data port
    (Velodyne 2368, Ouster 7502 by default; position, IMU packets go elsewhere and are fewer).

    Raises :class:`PcapError` as :func:`read_pcap` does (corrupt bytes only before any UDP packet: the ports of
    those before them count), and for a capture without UDP packets."""
    ports: collections.Counter = collections.Counter()
    try:
        ports.update(port for port, _, _ in itertools.islice(_datagrams(Path(path)), probe))
    except PcapError:
        if not ports:
            raise
    if not ports:
        raise PcapError(f"{path}: no UDP packets in the capture")
    return ports.most_common(1)[0][0]


def replay(packets: Iterable[tuple[float, bytes]], port: int, *, realtime: bool = True,
           received_bytes: Callable[[], int] | None = None, stop: threading.Event | None = None,
           host: str = "127.0.0.1") -> int:
    """Send ``(capture time s, payload)`` datagrams to ``host:port``, then the empty end mark; return how many
    were sent.

    ``realtime``: keep the recorded spacing (the first packet goes at once). Otherwise send as fast as the
    receiver reads: ``received_bytes()`` (payload bytes it has read) keeps the replay at most
    :data:`MAX_AHEAD_BYTES` ahead, waiting at most 1 s per datagram (a receiver that lost datagrams never
    catches up). ``stop`` ends the replay early; the end mark is sent however the replay ends (also when
    reading ``packets`` fails).
    """
    stop = stop or threading.Event()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = sent_bytes = 0
    offset = None
    try:
        for stamp, data in packets:
            if stop.is_set():
                break
            if realtime:
                offset = time.monotonic() - stamp if offset is None else offset
                delay = stamp + offset - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
            elif received_bytes is not None:
                deadline = time.monotonic() + 1.0
                while (sent_bytes - received_bytes() > MAX_AHEAD_BYTES and time.monotonic() < deadline
                       and not stop.is_set()):
                    time.sleep(0.0005)
            sock.sendto(data, (host, port))
            sent += 1
            sent_bytes += len(data)
    finally:
        sock.sendto(b"", (host, port))
        sock.close()
    return sent
