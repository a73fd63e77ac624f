"""Rotation assembly under packet faults (issue 20): loss, burst loss, adjacent swaps, duplicates, garbage datagrams
of the packet's size and a sensor restart, for Velodyne and Ouster, on the capture path and the live UDP path.

Acceptance on every published rotation: at least 95% of the 1-degree azimuth bins hold points, no run of more than
10 empty bins, no duplicate point, and one sweep only (its points span at most one rotation period of time); every
rotation not published is counted by cause. The fault injection is seeded; most tests feed the decoders the
faulted packet list directly, two send it over loopback UDP through :func:`flashsr.live.run`.
"""
from __future__ import annotations

import struct

import numpy as np
import pytest

import torch

from flashsr import live
from flashsr.live.publish import Publisher
from flashsr.live.udp import UdpReceiver
from flashsr.sources import DecodeStats, ouster, velodyne
from flashsr.sources.assembly import Assembler, holes

# ------------------------------------------------------------------------------------ the assembler, synthetic


def _assemble(placed, circle: int = 1000, hold: int = 4):
    """Sweeps of ``placed`` ``(index, position, lo)`` packets (items: their positions), then the stats."""
    stats, out = DecodeStats(), []
    asm = Assembler(circle, stats, hold=hold)
    for index, position, lo in placed:
        out += asm.add(index, position, position, lo)
    return out + asm.flush(cut=True), stats


def _turns(n: int, step: int = 10, circle: int = 1000):
    """``n`` turns of packets every ``step`` positions, unwrapped: sweep k covers (k circle, (k + 1) circle]."""
    return [(k, k * circle + j, k * circle) for k in range(n) for j in range(step, circle + 1, step)]


def test_in_order_turns_are_complete_and_a_cut_one_is_partial():
    sweeps, stats = _assemble(_turns(3) + [(3, 3010, 3000), (3, 3020, 3000)])
    assert [s[0] for s in sweeps] == [10, 1010, 2010] and all(len(s) == 100 for s in sweeps)
    assert (stats.partial_dropped, stats.dropped) == (1, 1)


def test_swaps_inside_and_across_the_wrap_do_not_split_a_sweep():
    placed = _turns(3)
    for i in (20, 99, 199):  # 99/100 and 199/200: the last packet of a sweep overtaken by the next one's first
        placed[i], placed[i + 1] = placed[i + 1], placed[i]
    sweeps, stats = _assemble(placed)
    assert sweeps == [[p for k, p, _ in _turns(3) if k == n] for n in range(3)]
    assert stats.dropped == stats.late_packets == stats.duplicate_packets == 0


def test_a_packet_later_than_the_hold_is_dropped_not_joined_to_the_next_sweep():
    placed = _turns(2)
    late = placed.pop(99)  # sweep 0's last packet, arriving after 5 packets of sweep 1
    placed.insert(104, late)
    sweeps, stats = _assemble(placed)
    assert stats.late_packets == 1 and len(sweeps) == 2
    assert 1000 not in sweeps[0] + sweeps[1] and all(p > 1000 for p in sweeps[1])


def test_duplicates_are_dropped_and_counted():
    placed = _turns(2)
    placed = placed[:50] + [placed[49], placed[10]] + placed[50:101] + [placed[99]] + placed[101:]
    sweeps, stats = _assemble(placed)
    assert sweeps == [[p for k, p, _ in _turns(2) if k == n] for n in range(2)] and stats.duplicate_packets == 3


@pytest.mark.parametrize("lost,cause", [
    ([5], None),  # one packet of 100 (3.6 degrees): published without it
    ([40, 41], None),  # a 7.2-degree hole
    ([40, 41, 42], "gap_dropped"),  # 10.8 degrees, coverage 97%
    (list(range(3, 100, 14)), "incomplete_dropped"),  # 7 scattered: coverage 93%, no hole over 10 degrees
    (list(range(40, 68)), "incomplete_dropped"),  # a 100-degree sector: coverage counts first
    ([0, 99], None),  # the two ends make one 7.2-degree hole
    ([0, 1, 99], "gap_dropped"),  # ... or one of 10.8 degrees
], ids=["one", "two-adjacent", "three-adjacent", "scattered", "sector", "ends", "ends-wide"])
def test_coverage_and_gap(lost, cause):
    """Sweep 1 of three loses packets; sweep 2 is cut by the end (partial)."""
    turns = _turns(3)
    placed = turns[:100] + [p for i, p in enumerate(turns[100:200]) if i not in lost] + turns[200:201]
    sweeps, stats = _assemble(placed)
    assert stats.partial_dropped == 1 and len(sweeps[0]) == 100
    if cause is None:
        assert len(sweeps) == 2 and len(sweeps[1]) == 100 - len(lost) and stats.dropped == 1
    else:
        assert len(sweeps) == 1 and getattr(stats, cause) == 1 and stats.dropped == 2


def test_holes_join_the_two_ends_and_ignore_jitter():
    p = np.array([10, 21, 30, 39, 50, 60])  # steps 9-11 around 10: no hole
    assert holes(p, 0, 60).sum() == 0
    assert list(holes(np.array([20, 30, 40]), 0, 60)) == [10, 0, 0, 20]


# ----------------------------------------------------------------------------- Velodyne packets, synthetic

_STEP = 40  # hundredths of a degree between blocks: 4.8 degrees per packet, 75 packets per turn (a VLP-16)


def _vpacket(azimuth: int, clock_us: int, *, product: int = 0x22, mode: int = 0x37) -> bytes:
    """A VLP-16 data packet whose last block is at ``azimuth`` (hundredths of a degree), no returns."""
    blocks = b"".join(b"\xff\xee" + struct.pack("<H", (azimuth - (11 - i) * _STEP) % 36000) + bytes(96)
                      for i in range(12))
    return blocks + struct.pack("<I", clock_us) + bytes([mode, product])


def _vstream(n_packets: int, start_az: int = 1000, clock0: int = 0):
    return [(i * 1.3e-3, _vpacket((start_az + i * 12 * _STEP) % 36000, clock0 + i * 1327)) for i in range(n_packets)]


def _vsweeps(packets):
    stats = DecodeStats()
    sweeps = list(velodyne.assemble(packets, stats, factory=bytes([0x37, 0x22])))
    return [[velodyne._AZIMUTHS.unpack_from(d)[-1] for _, d in s] for s in sweeps], stats


def test_velodyne_turns_and_a_late_packet_after_the_wrap():
    packets = _vstream(75 * 3 + 30)
    sweeps, stats = _vsweeps(packets)
    assert [len(s) for s in sweeps] == [76, 75, 75] and stats.partial_dropped == 1  # the first holds both ends
    wrap = 76  # index of the first packet of the second rotation
    packets[wrap - 1], packets[wrap] = packets[wrap], packets[wrap - 1]  # the last of rotation 0 comes after it
    swapped, stats = _vsweeps(packets)  # the packet past 360 degrees that came first completes rotation 0
    assert [len(s) for s in swapped] == [77, 75, 75] and stats.late_packets == stats.invalid_packets == 0
    assert swapped[0] == sweeps[0] + [sweeps[1][0]] and all(np.all(np.diff(s) % 36000 == 480) for s in swapped)


def test_velodyne_invalid_packets_are_dropped_and_counted():
    packets = _vstream(75 * 2 + 10)
    good = packets[5][1]
    bad = [bytes(np.random.default_rng(1).integers(0, 256, 1206, dtype=np.uint8)),  # garbage of the size
           good[:-1] + b"\x21",  # another product id
           good[:-2] + b"\x39\x22",  # another return mode
           good[:2] + struct.pack("<H", 36000) + good[4:],  # an azimuth out of range
           good[:101] + b"\xdd" + good[102:],  # a block flag of another bank
           good[:1200] + struct.pack("<I", 3_600_000_000) + good[1204:]]  # a clock past the hour
    faulted = packets[:40] + [(0.0, b) for b in bad] + packets[40:]
    sweeps, stats = _vsweeps(faulted)
    assert sweeps == _vsweeps(packets)[0] and stats.invalid_packets == len(bad)


def test_velodyne_restart_and_silence_end_the_rotation():
    first = _vstream(100)
    restarted = _vstream(75 * 2 + 5, start_az=20000, clock0=50_000)  # the clock went back by 82 ms
    sweeps, stats = _vsweeps(first + restarted)
    assert stats.restarts == 1 and stats.partial_dropped == 2 and [len(s) for s in sweeps] == [76, 76, 75]
    assert sweeps[1][0] == 20000  # the rotation after the restart starts at its first packet
    silent = _vstream(75 * 3)
    silent = silent[:100] + silent[130:]  # 40 ms without packets (the sensor's clock goes on)
    sweeps, stats = _vsweeps(silent)
    assert stats.restarts == 0 and stats.incomplete_dropped == 1 and stats.partial_dropped == 1 and len(sweeps) == 2
    assert sweeps[1][0] == (1000 + 130 * 480) % 36000 and len(sweeps[1]) == 76  # from the first packet after it


# --------------------------------------------------------------------- real captures with injected faults

FAULTS = ["loss", "light-loss", "burst", "swap", "duplicate", "garbage", "restart"]


def _inject(packets: list, fault: str, seed: int, burst: int) -> tuple[list, int]:
    """``packets`` with ``fault`` injected (seeded): 20% random loss, 2% random loss, 30% burst loss (bursts of
    ``burst`` packets on average), 5% adjacent pairs swapped, 5% duplicated, 5% garbage datagrams of the packet's
    size inserted, or the stream sent twice (a sensor restart: its clock and frame ids go back). Returns the
    faulted list and the number of packets duplicated or garbage inserted."""
    rng = np.random.default_rng(seed)
    draw = rng.random(len(packets))
    if fault in ("loss", "light-loss"):
        return [p for p, r in zip(packets, draw) if r >= (0.2 if fault == "loss" else 0.02)], 0
    if fault == "burst":  # Gilbert model: mean burst `burst`, 30% lost in all
        lost, out = False, []
        for p, r in zip(packets, draw):
            lost = r >= 1 / burst if lost else r < 0.3 / 0.7 / burst
            out += [] if lost else [p]
        return out, 0
    if fault == "swap":
        out = list(packets)
        for i in np.flatnonzero(draw[:-1] < 0.05):
            out[i], out[i + 1] = out[i + 1], out[i]
        return out, 0
    if fault == "restart":
        return packets + packets, 0
    out, extra = [], 0
    for p, r in zip(packets, draw):
        out.append(p)
        if r < 0.05:
            stamp, data = p
            out.append(p if fault == "duplicate" else (stamp, rng.integers(0, 256, len(data), np.uint8).tobytes()))
            extra += 1
    return out, extra


def _duplicates(points: np.ndarray) -> int:
    return len(points) - len(np.unique(points, axis=0))


def _check_cloud(points: np.ndarray, duplicates: int) -> None:
    """>= 95% of the 1-degree azimuth bins hold points, no run of over 10 empty bins (across 0 too), no duplicate
    point beyond the ``duplicates`` of the clean stream. (A clean Velodyne rotation ends with the packet past 360
    degrees, so its two ends overlap by part of a packet: a laser reading the same range at the same encoder
    azimuth there gives a point twice; a duplicated packet gives hundreds.)"""
    full = np.zeros(360, bool)
    full[(np.degrees(np.arctan2(points[:, 1].astype(np.float64), points[:, 0])) % 360).astype(int) % 360] = True
    assert full.sum() >= 342, f"{full.sum()} of 360 degrees"
    runs = np.diff(np.flatnonzero(np.concatenate([full, full])))
    assert runs.max() - 1 <= 10, f"{runs.max() - 1} empty degrees in a row"
    assert _duplicates(points) <= duplicates, f"{_duplicates(points)} duplicate points"


def _check_published(rotations, period_s: float, duplicates: int) -> None:
    """The acceptance (:func:`_check_cloud`), and the points span at most one period of time: never two sweeps."""
    for rot in rotations:
        _check_cloud(rot.points, duplicates)
        assert np.ptp(rot.time_s) <= period_s, f"rotation {rot.index} spans {np.ptp(rot.time_s):.3f} s"


@pytest.fixture(scope="module")
def hdl32_loop(real_data):
    """15 turns of the HDL-32E capture: its first 5 turns sent 3 times, the device clock and capture time going
    on (a seamless stream); the rotations decoded from it and their longest time span."""
    import velodyne_decoder as vd

    packets = [(s, bytes(d)) for s, d in vd.util.iter_pcap(str(real_data / "pcap" / "hdl32_example.pcap"))
               if len(d) == 1206]
    az = np.array([velodyne._AZIMUTHS.unpack_from(d)[-1] for _, d in packets])
    turns = np.concatenate([[0], np.cumsum((np.diff(az) + 18000) % 36000 - 18000)])
    end = int(np.argmin(abs(turns - 5 * 36000)))
    clock = np.array([int.from_bytes(d[1200:1204], "little") for _, d in packets])
    loop = [(s + r * (packets[end][0] - packets[0][0]),
             d[:1200] + struct.pack("<I", int(c + r * (clock[end] - clock[0]))) + d[1204:])
            for r in range(3) for (s, d), c in zip(packets[:end], clock[:end])]
    stats = DecodeStats()
    clean = list(velodyne.decode_packets(loop, stats=stats))
    return loop, clean, stats, max(np.ptp(r.time_s) for r in clean), max(_duplicates(r.points) for r in clean)


@pytest.fixture(scope="module")
def os128_loop(real_data):
    """12 frames of the OS1-128 capture: its 3 frames sent 4 times with the frame ids and column times going on;
    the metadata, the rotations decoded from it and their longest time span."""
    from ouster.sdk import core, pcap

    meta = (real_data / "pcap" / "OS-1-128_v2.3.0_1024x10.json").read_text()
    info = ouster.sensor_info(meta)
    fmt = core.PacketFormat(info)
    packets = [p for _, p in pcap.PcapPacketSource(str(real_data / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"),
                                                   sensor_info=[info]) if isinstance(p, core.LidarPacket)]
    period = int(fmt.packet_header(core.ColHeader.TIMESTAMP, packets[64].buf)[0]
                 - fmt.packet_header(core.ColHeader.TIMESTAMP, packets[0].buf)[0])
    loop = []
    for r in range(4):
        for p in packets:
            q = core.LidarPacket(fmt)
            q.buf[:] = p.buf
            fmt.set_frame_id(q, fmt.frame_id(p.buf) + 3 * r)
            for col, t in enumerate(fmt.packet_header(core.ColHeader.TIMESTAMP, p.buf)):
                fmt.set_col_timestamp(q, col, int(t) + 3 * r * period)
            loop.append((0.0, bytes(q.buf)))
    stats = DecodeStats()
    clean = list(ouster.decode_packets([d for _, d in loop], meta, stats=stats))
    return loop, meta, clean, stats, max(np.ptp(r.time_s) for r in clean), max(_duplicates(r.points) for r in clean)


def _expect(fault: str, rots, stats: DecodeStats, clean, clean_stats: DecodeStats, extra: int) -> None:
    """What each fault must give, beyond the acceptance checks."""
    total = clean_stats.rotations + clean_stats.dropped
    assert stats.rotations == len(rots)
    if fault != "burst":  # (a burst long enough to break the stream starts a rotation at its end)
        assert stats.rotations + stats.dropped == total * (2 if fault == "restart" else 1)
    if fault == "loss":
        assert not rots and stats.incomplete_dropped >= clean_stats.rotations - 1
        assert f"incomplete rotations (coverage < 95%) dropped {stats.incomplete_dropped}" in stats.summary()
    elif fault == "light-loss":
        assert 0 < len(rots) < len(clean) or stats.dropped == clean_stats.dropped
    elif fault == "burst":
        assert rots and stats.dropped > clean_stats.dropped
    elif fault == "swap":
        assert len(rots) == len(clean) and stats.dropped == clean_stats.dropped and stats.late_packets == 0
    elif fault in ("duplicate", "garbage"):
        assert all(np.array_equal(r.points, c.points) for r, c in zip(rots, clean)) and len(rots) == len(clean)
        counted = stats.duplicate_packets if fault == "duplicate" else stats.invalid_packets
        assert counted == extra and f"{fault} packets {extra}".replace("garbage", "invalid") in stats.summary()
    else:
        assert stats.restarts == 1 and len(rots) == 2 * len(clean) and "sensor restarts 1" in stats.summary()
        assert all(np.array_equal(r.points, c.points) for r, c in zip(rots, clean + clean))


@pytest.mark.real
@pytest.mark.parametrize("fault", FAULTS)
def test_velodyne_faults(hdl32_loop, fault):
    loop, clean, clean_stats, period, duplicates = hdl32_loop
    assert len(clean) == 14 and clean_stats.dropped == clean_stats.partial_dropped == 1 and duplicates < 10
    faulted, extra = _inject(loop, fault, seed=20, burst=50)
    stats = DecodeStats()
    rots = list(velodyne.decode_packets(faulted, stats=stats))
    _check_published(rots, period + 1e-3, duplicates)
    _expect(fault, rots, stats, clean, clean_stats, extra)


@pytest.mark.real
@pytest.mark.parametrize("fault", FAULTS)
def test_ouster_faults(os128_loop, fault):
    loop, meta, clean, clean_stats, period, duplicates = os128_loop
    assert len(clean) == 12 and clean_stats.dropped == 0 and duplicates == 0
    faulted, extra = _inject(loop, fault, seed=20, burst=20)
    stats = DecodeStats()
    rots = list(ouster.decode_packets([d for _, d in faulted], meta, stats=stats))
    _check_published(rots, period + 1e-6, duplicates)
    _expect(fault, rots, stats, clean, clean_stats, extra)
    if fault in ("swap", "duplicate", "garbage"):  # the frame id says which frame: nothing moves between frames
        assert all(np.array_equal(r.points, c.points) for r, c in zip(rots, clean))


# -------------------------------------------------------------------------- end to end over loopback UDP


class _Identity:
    """An up-sampler that returns the rotation's points with confidence 1 (the assembly is under test)."""

    factor, offset = 4, 0
    model = torch.nn.Identity()  # no weights: fits every sensor (flashsr.infer.target_sensor)

    def upsample(self, points: np.ndarray, **kwargs) -> np.ndarray:
        return np.column_stack([points, np.ones(len(points), np.float32)])


class _Recorder(Publisher):
    """A publisher that keeps every cloud it logs to the sparse topic (the rotations as decoded)."""

    def __init__(self) -> None:
        super().__init__(sparse=True)
        self.clouds: list[np.ndarray] = []

    def publish(self, dense: np.ndarray, sparse: np.ndarray, frame_id: str, stamp_s: float) -> None:
        self.clouds.append(np.array(sparse[:, :4]))
        super().publish(dense, sparse, frame_id, stamp_s)


def _stream(decoder, packets) -> tuple[live.LiveStats, list[np.ndarray]]:
    publisher, receiver = _Recorder(), UdpReceiver(0, "127.0.0.1", end_on_empty=True)
    try:
        stats = live.run(receiver, decoder, _Identity(), publisher, policy="block", replay_packets=packets,
                         realtime=False)
    finally:
        publisher.close()
        receiver.close()
    assert stats.packets == stats.packets_sent == len(packets)  # loopback at the receiver's pace loses nothing
    return stats, publisher.clouds


def _mixed(packets: list, seed: int) -> tuple[list, int, int]:
    """Adjacent swaps, then duplicates, then garbage datagrams (5% each); the counts of the last two."""
    swapped, _ = _inject(packets, "swap", seed, 0)
    duplicated, dups = _inject(swapped, "duplicate", seed + 1, 0)
    faulted, garbage = _inject(duplicated, "garbage", seed + 2, 0)
    return faulted, dups, garbage


@pytest.mark.real
def test_velodyne_faults_over_udp(hdl32_loop):
    loop, clean, clean_stats, _, duplicates = hdl32_loop
    faulted, dups, garbage = _mixed(loop, seed=7)
    stats, clouds = _stream(live.velodyne_decoder(), faulted)
    assert stats.frames_in == stats.upsampled == len(clouds) == len(clean)
    for cloud in clouds:
        _check_cloud(cloud, duplicates)
    decoded = stats.decoded
    assert (decoded.duplicate_packets, decoded.invalid_packets, decoded.dropped) == (dups, garbage, 1)
    assert f"partial rotations dropped 1, invalid packets {garbage}, duplicate packets {dups};" in stats.summary()


@pytest.mark.real
@pytest.mark.slow
def test_ouster_faults_and_a_restart_over_udp(os128_loop):
    loop, meta, clean, _, _, duplicates = os128_loop
    faulted, dups, garbage = _mixed(loop, seed=7)
    restarted, _ = _inject(faulted, "restart", 0, 0)
    stats, clouds = _stream(live.ouster_decoder(meta), restarted)
    assert stats.frames_in == len(clouds) == 2 * len(clean)
    for cloud, rot in zip(clouds, clean + clean):  # nothing lost, nothing moved between frames
        _check_cloud(cloud, duplicates)
        assert np.array_equal(cloud, rot.points[:, :4])
    decoded = stats.decoded
    assert (decoded.duplicate_packets, decoded.invalid_packets, decoded.restarts) == (2 * dups, 2 * garbage, 1)
    assert (f"partial rotations dropped 0, invalid packets {2 * garbage}, duplicate packets {2 * dups}, sensor "
            "restarts 1;") in stats.summary()
