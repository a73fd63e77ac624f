"""One pcap reader per capture (issue 22): ``stream --pcap`` and ``upsample X.pcap`` open the capture once, and no
other reader (velodyne_decoder's, ouster-sdk's) touches it."""
import builtins
import io
import os
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from flashsr.cli import main
from flashsr.sources import open_capture, pcap

CAPTURES = [("velodyne_example.pcap", None), ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json")]


@pytest.fixture
def count_opens(monkeypatch):
    """``count_opens(path)`` -> a list that gets one entry per open of ``path`` (builtins/io/os ``open``); the other
    pcap readers fail the test if called (dpkt, the third one before, is no longer a dependency)."""
    import velodyne_decoder as vd
    from ouster.sdk import pcap as ouster_pcap

    pcap._read.cache_clear()

    def refuse(name):
        def reader(*args, **kwargs):
            raise AssertionError(f"{name} read the capture")
        return reader

    monkeypatch.setattr(vd.util, "iter_pcap", refuse("velodyne_decoder.util.iter_pcap"))
    monkeypatch.setattr(vd, "read_pcap", refuse("velodyne_decoder.read_pcap"))
    monkeypatch.setattr(ouster_pcap, "PcapPacketSource", refuse("ouster.sdk.pcap.PcapPacketSource"))
    monkeypatch.setattr(ouster_pcap.pcap, "_packet_info_stream", refuse("ouster-sdk's packet info stream"))

    def counting(path):
        opens, target = [], os.path.realpath(path)

        def wrap(real):
            def opener(file, *args, **kwargs):
                if isinstance(file, (str, bytes, os.PathLike)) and os.path.realpath(os.fsdecode(file)) == target:
                    opens.append(file)
                return real(file, *args, **kwargs)
            return opener

        for module, name in ((builtins, "open"), (io, "open"), (os, "open")):
            monkeypatch.setattr(module, name, wrap(getattr(module, name)))
        return opens

    return counting


def _copy(real_data: Path, tmp_path: Path, name: str, metadata: str | None) -> Path:
    src = real_data / "pcap" / name
    shutil.copy(src, tmp_path / name)
    if metadata:
        shutil.copy(real_data / "pcap" / metadata, (tmp_path / name).with_suffix(".json"))
    return tmp_path / name


@pytest.mark.parametrize("name, metadata", CAPTURES, ids=[c[0] for c in CAPTURES])
def test_stream_pcap_opens_the_capture_once(real_data, tmp_path, count_opens, name, metadata):
    capture = _copy(real_data, tmp_path, name, metadata)
    opens = count_opens(capture)
    assert main(["stream", "--pcap", str(capture), "--rate", "max", "--model", "bilinear_skip",
                 "--mcap", str(tmp_path / "out.mcap")]) == 0
    assert len(opens) == 1


@pytest.mark.parametrize("name, metadata", CAPTURES, ids=[c[0] for c in CAPTURES])
def test_upsample_pcap_opens_the_capture_once(real_data, tmp_path, count_opens, name, metadata):
    capture = _copy(real_data, tmp_path, name, metadata)
    opens = count_opens(capture)
    assert main(["upsample", str(capture), "-o", str(tmp_path / "out"), "--model", "bilinear_skip"]) == 0
    assert len(opens) == 1


def _pcap(records: list[bytes], linktype: int = 1) -> bytes:
    head = struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, linktype)
    return head + b"".join(struct.pack("<4I", 1_700_000_000 + i, 0, len(r), len(r)) + r
                           for i, r in enumerate(records))


def _fragments(payload: bytes, port: int, ident: int, mtu: int = 1500) -> list[bytes]:
    """An Ethernet frame per IPv4 fragment of one UDP datagram, the fragments in reverse order."""
    udp = struct.pack("!HHHH", 7000, port, 8 + len(payload), 0) + payload
    step = (mtu - 20) // 8 * 8
    frames = []
    for at in range(0, len(udp), step):
        piece = udp[at:at + step]
        more = 0x2000 if at + step < len(udp) else 0
        ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(piece), ident, more | at // 8, 64, 17, 0,
                         bytes([10, 0, 0, 1]), bytes([10, 0, 0, 2])) + piece
        frames.append(b"\xff" * 12 + b"\x08\x00" + ip)
    return frames[::-1]


def test_ip_fragments_are_reassembled_into_the_sensor_packets(real_data, tmp_path):
    """A capture whose Ouster lidar packets were fragmented on the wire (8448-byte payloads over a 1500-byte MTU)
    decodes to the same rotations as the capture of whole datagrams."""
    whole = real_data / "pcap" / "OS-1-32-G_v2.1.1_1024x10.pcap"
    datagrams = list(pcap.read(whole).datagrams())
    frames = [f for i, d in enumerate(datagrams) for f in _fragments(d.payload, d.port, i)]
    split = tmp_path / "fragmented.pcap"
    split.write_bytes(_pcap(frames))
    assert [d.payload for d in pcap.read(split).datagrams()] == [d.payload for d in datagrams]
    meta = real_data / "pcap" / "OS-1-32-G_v2.1.1_1024x10.json"
    got, want = (list(open_capture(p, metadata=meta)) for p in (split, whole))
    assert len(got) == len(want) == 1
    np.testing.assert_array_equal(got[0].points, want[0].points)


@pytest.mark.parametrize("linktype, header", [(113, b"\x00" * 14 + b"\x08\x00"), (101, b""), (0, b"\x02\x00\x00\x00")])
def test_other_link_layers(tmp_path, linktype, header):
    """Linux cooked, raw IP and BSD loopback captures give their UDP payloads too."""
    frame = _fragments(b"x" * 100, 2368, 1)[0][14:]
    path = tmp_path / "link.pcap"
    path.write_bytes(_pcap([header + frame], linktype))
    assert [(d.port, d.payload) for d in pcap.read(path).datagrams()] == [(2368, b"x" * 100)]
