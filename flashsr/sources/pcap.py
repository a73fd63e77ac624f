"""The one pcap reader of a run: a classic pcap opened once, mapped into memory, its records walked once.

Every part of a run that reads a capture takes its UDP payloads from here: the checks of ``flashsr upsample`` and
``flashsr stream`` (:func:`flashsr.sources.check_pcap`), the Velodyne detection and decoding (``velodyne_decoder``
gets the packets, never the file), the Ouster metadata check and decoding (``ouster.sdk`` gets ``LidarPacket``
buffers filled from the payloads) and the replay of ``flashsr stream --pcap`` (:func:`flashsr.live.udp.read_pcap`).
:func:`read` keeps the few files opened last (keyed by path, inode, size and modification time), so a run that
names one capture to several of them opens the file once.

Link layers: Ethernet (with 802.1Q tags), Linux cooked (SLL, SLL2), raw IP and BSD loopback. UDP over IPv4 only;
IPv4 fragments are reassembled (an Ouster lidar packet is larger than an Ethernet frame), as ouster-sdk's reader
does. pcapng is refused (``editcap -F pcap`` converts it).
"""
from __future__ import annotations

import mmap
import os
import struct
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Iterator, NamedTuple

from flashsr.sources.capture import CaptureError

_PCAP_MAGICS = {b"\xd4\xc3\xb2\xa1": "<", b"\xa1\xb2\xc3\xd4": ">", b"\x4d\x3c\xb2\xa1": "<", b"\xa1\xb2\x3c\x4d": ">"}
_NANOSECOND_MAGICS = (b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d")
_PCAPNG_MAGIC = b"\x0a\x0d\x0d\x0a"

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

#: Byte offset of the IP header after each link layer's header, and where that header says it is IPv4.
_ETHERNET, _SLL, _SLL2, _NULL, _LOOP = 1, 113, 276, 0, 108
_RAW = (12, 14, 101)
#: IPv4 datagrams whose fragments are waiting for the rest; the oldest is given up beyond this.
_MAX_PENDING = 256


class Datagram(NamedTuple):
    """One UDP/IPv4 datagram of a capture: destination ``port``, capture ``time_s`` (s since the epoch; a
    reassembled one the time of its last fragment) and its ``payload``."""

    port: int
    time_s: float
    payload: bytes


class PcapFile:
    """A classic pcap, opened and mapped once (:func:`read`; raises :class:`~flashsr.sources.CaptureError` for a
    missing file, pcapng, any other format and a pcap without packets).

    Attributes:
        path: the file.
        layout: its :class:`~flashsr.sources.PcapLayout` (whole records, then corruption or truncation).
        linktype: the pcap link type.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.is_file():
            raise CaptureError(path, "no such file")
        with open(path, "rb") as f:
            head = f.read(24)
            if head[:4] == _PCAPNG_MAGIC:
                raise CaptureError(path, "pcapng is not supported; convert it with `editcap -F pcap IN.pcapng "
                                         "OUT.pcap`")
            if len(head) < 24 or head[:4] not in _PCAP_MAGICS:
                raise CaptureError(path, f"not a pcap file (starts with {head[:4].hex() or 'nothing'}, "
                                         "expected the pcap magic a1b2c3d4 or a1b23c4d)")
            size = os.fstat(f.fileno()).st_size
            if size == 24:
                raise CaptureError(path, "pcap holds no packets")
            self._buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        self._order = _PCAP_MAGICS[head[:4]]
        self._scale = 1e-9 if head[:4] in _NANOSECOND_MAGICS else 1e-6
        self.linktype = struct.unpack_from(self._order + "I", head, 20)[0] & 0x0FFFFFFF
        self._offsets: list[int] = []
        self.layout = self._walk(size)

    def _walk(self, size: int) -> PcapLayout:
        """Record offsets up to the first header no pcap writer produces or a record cut off by the end."""
        buf, unpack, order = self._buf, struct.unpack_from, self._order + "4I"
        subsecond = round(1 / self._scale)
        offset = 24
        while offset < size:
            records = len(self._offsets)
            if offset + 16 > size:
                return PcapLayout(records, size, truncated=f"truncated: packet record {records} header ends past "
                                  f"the end of the file ({size} bytes); the capture was cut off")
            _, fraction, incl, orig = unpack(order, buf, offset)
            if not (0 < incl <= min(orig, _MAX_RECORD) and fraction < subsecond):
                return PcapLayout(records, size, corrupt_at=offset)
            if offset + 16 + incl > size:
                return PcapLayout(records, size, truncated=f"truncated: packet record {records} ends at byte "
                                  f"{offset + 16 + incl}, past the end of the file ({size} bytes); the capture was "
                                  "cut off")
            self._offsets.append(offset)
            offset += 16 + incl
        return PcapLayout(len(self._offsets), size)

    def records(self) -> Iterator[tuple[float, memoryview]]:
        """``(capture time s, frame bytes)`` of every whole record, in file order (none past a corruption)."""
        view, unpack, order = memoryview(self._buf), struct.unpack_from, self._order + "3I"
        for offset in self._offsets:
            sec, fraction, incl = unpack(order, self._buf, offset)
            yield sec + fraction * self._scale, view[offset + 16:offset + 16 + incl]

    def datagrams(self) -> Iterator[Datagram]:
        """Every UDP/IPv4 datagram, in capture order, fragments reassembled; other frames are skipped."""
        ip_at = _ip_offset(self.linktype)
        if ip_at is None:
            raise CaptureError(self.path, f"unsupported link type {self.linktype}")
        pending: OrderedDict = OrderedDict()
        for stamp, frame in self.records():
            start = ip_at(frame)
            if start is None or len(frame) < start + 20 or frame[start] >> 4 != 4 or frame[start + 9] != 17:
                continue
            ihl = (frame[start] & 0x0F) * 4
            total, ident, flags = struct.unpack_from("!HHH", frame, start + 2)
            ip = bytes(frame[start:start + min(total, len(frame) - start)])
            body = ip[ihl:]
            if flags & 0x3FFF:  # a fragment: more to come, or not the first
                body = _reassemble(pending, (ip[12:20], ident), (flags & 0x1FFF) * 8, not flags & 0x2000, body)
                if body is None:
                    continue
            if len(body) >= 8:
                port, length = struct.unpack_from("!2xHH", body)
                yield Datagram(port, stamp, body[8:max(8, min(length, len(body)))])


def _ip_offset(linktype: int):
    """``offset(frame)``: where the IPv4 header of a frame of ``linktype`` starts (None: not IPv4); None for a link
    type this reader does not know."""
    def ethernet(frame: memoryview) -> int | None:
        at, kind = 12, None
        while len(frame) >= at + 2:
            kind = struct.unpack_from("!H", frame, at)[0]
            if kind not in (0x8100, 0x88A8):  # 802.1Q / 802.1ad tags
                break
            at += 4
        return at + 2 if kind == 0x0800 else None

    if linktype == _ETHERNET:
        return ethernet
    if linktype == _SLL:
        return lambda frame: 16 if len(frame) >= 16 and struct.unpack_from("!H", frame, 14)[0] == 0x0800 else None
    if linktype == _SLL2:
        return lambda frame: 20 if len(frame) >= 20 and struct.unpack_from("!H", frame, 0)[0] == 0x0800 else None
    if linktype in _RAW:
        return lambda frame: 0
    if linktype in (_NULL, _LOOP):
        return lambda frame: 4  # the address family (2: IPv4) is checked by the IP version nibble
    return None


def _reassemble(pending: OrderedDict, key: tuple, offset: int, last: bool, body: bytes) -> bytes | None:
    """Add one fragment (``offset`` bytes into the datagram, ``last`` without more-fragments) to ``pending``; the
    whole datagram (UDP header first) once every byte up to its end arrived, else None."""
    parts = pending.pop(key, None) or {"pieces": {}, "end": None}
    parts["pieces"][offset] = body
    if last:
        parts["end"] = offset + len(body)
    pieces, at = parts["pieces"], 0
    while at in pieces and (parts["end"] is None or at < parts["end"]):
        at += len(pieces[at])
    if parts["end"] is not None and at >= parts["end"]:
        return b"".join(pieces[o] for o in sorted(pieces))[:parts["end"]]
    pending[key] = parts
    if len(pending) > _MAX_PENDING:
        pending.popitem(last=False)
    return None


@lru_cache(maxsize=4)
def _read(path: str, _identity: tuple[int, int, int]) -> PcapFile:
    return PcapFile(Path(path))


def read(path: "str | Path") -> PcapFile:
    """The :class:`PcapFile` of ``path``, opened once for as long as the file is unchanged (same inode, size and
    modification time; one of the last four files read)."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return PcapFile(path)  # raises: no such file
    return _read(str(path.resolve()), (st.st_ino, st.st_size, st.st_mtime_ns))
