"""Real captures (shared/data/real/pcap) decode into the full rotations of the reference scans beside them.

The references were decoded with velodyne-decoder 3.0.0 (``read_pcap``'s first scan, which starts at the first
packet and covers 360 degrees) and ouster-sdk 1.0.1 (the first complete frame); frame0 is our rotation 0.
"""
from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from flashsr.data import find_scans
from flashsr.projection import point_rows
from flashsr.sensors import get_sensor
from flashsr.sources import (CaptureError, DecodeStats, find_metadata, is_capture, open_capture, rotation_name,
                             ouster, velodyne)

pytestmark = pytest.mark.real

# capture, sensor= to pass, reference frame0, sensor, complete rotations, partial dropped
CAPTURES = [
    ("hdl32_example.pcap", None, "velodyne-hdl32e/hdl32e_frame0", "hdl32e-calib", 5, 1),
    ("velodyne_example.pcap", None, "velodyne-vlp16/vlp16_example_frame0", "vlp16-calib", 1, 1),
    ("velodyne_vlp16.pcap", "vlp16", "velodyne-vlp16/vlp16_testfile_frame0", "vlp16-calib", 1, 1),
    ("OS-1-32-G_v2.1.1_1024x10.pcap", None, "ouster-os1-32/OS-1-32-G_v2.1.1_1024x10_frame0", "os1-32-g-1024", 1, 0),
    ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", None, "ouster-os1-128/OS-1-128_v2.3.0_1024x10_lb_n3_frame0",
     "os1-128-1024", 3, 0),
    ("ouster_example.pcap", None, "ouster-os1-64/rustlidarutils_ouster_example_frame0", "os1-64-1024", 1, 2),
]


@pytest.fixture(scope="module")
def decoded(real_data: Path) -> dict:
    """Every capture decoded once: name -> (Capture, rotations)."""
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # velodyne_vlp16's product id override
        for name, sensor, *_ in CAPTURES:
            cap = open_capture(real_data / "pcap" / name, sensor=sensor)
            out[name] = cap, list(cap)
    return out


@pytest.mark.parametrize("name,sensor,ref,layout,total,partial", CAPTURES, ids=[c[0] for c in CAPTURES])
def test_capture_matches_reference(decoded, real_data, name, sensor, ref, layout, total, partial):
    cap, rots = decoded[name]
    assert cap.sensor.name == layout and cap.partial_dropped == partial and cap.rotations_total == total
    assert [r.index for r in rots] == list(range(total))
    want = np.fromfile(real_data / f"{ref}.bin", dtype=np.float32).reshape(-1, 5)
    got = rots[0]
    assert got.points.shape == want.shape and got.points.dtype == np.float32
    np.testing.assert_allclose(got.points, want, rtol=0, atol=1e-5)
    assert got.time_s.shape == (len(want),) and got.time_s.dtype == np.float64
    assert np.ptp(got.time_s) < 0.2 and got.time_s.min() - 0.2 < got.stamp_s < got.time_s.max() + 0.2
    assert all(r.stamp_s > p.stamp_s for p, r in zip(rots, rots[1:]))
    assert got.sensor is cap.sensor
    np.testing.assert_array_equal(got.rows, want[:, 4].astype(np.int64))


@pytest.mark.parametrize("name", [c[0] for c in CAPTURES])
def test_sensor_tables_give_the_decoded_rings(decoded, name):
    """Rows from each point's elevation (the new per-laser sensors) are the rings the decoder gives."""
    cap, rots = decoded[name]
    pts = rots[0].points
    far = np.linalg.norm(pts[:, :3], axis=1) > 3.0  # Ouster's radial beam offset is not modelled
    assert (point_rows(pts[far], cap.sensor) == pts[far, 4]).all()


def test_packet_level_decoders_match_the_captures(real_data, decoded):
    import velodyne_decoder as vd
    from ouster.sdk import core, pcap

    path = real_data / "pcap" / "hdl32_example.pcap"
    stats = DecodeStats()
    rots = list(velodyne.decode_packets(((s, bytes(d)) for s, d in vd.util.iter_pcap(str(path))), stats=stats))
    assert (stats.rotations, stats.partial_dropped) == (5, 1)
    np.testing.assert_array_equal(rots[4].points, decoded["hdl32_example.pcap"][1][4].points)

    meta = (real_data / "pcap" / "OS-1-128_v2.3.0_1024x10.json").read_text()
    info = ouster.sensor_info(meta)
    payloads = [bytes(p.buf) for _, p in pcap.PcapPacketSource(
        str(real_data / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"), sensor_info=[info])
        if isinstance(p, core.LidarPacket)]
    stats = DecodeStats()
    rots = list(ouster.decode_packets(payloads[5:], meta, stats=stats))  # the first frame starts mid-way
    ref = decoded["OS-1-128_v2.3.0_1024x10_lb_n3.pcap"][1]
    assert (stats.rotations, stats.partial_dropped) == (2, 1)
    np.testing.assert_array_equal(rots[0].points, ref[1].points)


def test_velodyne_detection(real_data):
    def head(name: str) -> list[bytes]:
        return [d for _, d in velodyne._payloads(real_data / "pcap" / name)][:64]

    assert velodyne.detect_model(head("hdl32_example.pcap")).name == "hdl32e"
    assert velodyne.detect_model(head("velodyne_example.pcap")).name == "vlp16"
    unknown = [p[:-1] + b"\x77" for p in head("velodyne_example.pcap")]
    with pytest.raises(ValueError, match="unknown Velodyne product id 0x77.*sensor="):
        velodyne.detect_model(unknown)
    # velodyne_vlp16.pcap: HDL-32E product bytes with VLP-16 timing -> told what to pass, not decoded wrongly
    with pytest.raises(CaptureError, match=r"velodyne_vlp16\.pcap: .*HDL-32E.*1327 us.*sensor='vlp16'"):
        open_capture(real_data / "pcap" / "velodyne_vlp16.pcap")
    with pytest.warns(UserWarning, match="product id of HDL-32E; decoding them as a VLP-16"):
        assert open_capture(real_data / "pcap" / "velodyne_vlp16.pcap", sensor="vlp16").sensor.name == "vlp16-calib"
    with pytest.raises(CaptureError, match="unknown Velodyne model 'os9'"):
        open_capture(real_data / "pcap" / "hdl32_example.pcap", sensor="os9")


def test_ouster_metadata_lookup_and_sensor(real_data, tmp_path):
    pcaps = real_data / "pcap"
    assert find_metadata(pcaps / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap").name == "OS-1-128_v2.3.0_1024x10.json"
    assert find_metadata(pcaps / "ouster_example.pcap").name == "ouster_example.json"
    assert find_metadata(pcaps / "hdl32_example.pcap") is None
    s = ouster.sensor_from_ouster_metadata((pcaps / "OS-1-128_v2.3.0_1024x10.json").read_text())
    built_in = get_sensor("os1-128-1024")
    assert s.elevations_deg == built_in.elevations_deg and s.row0 == "top" and s.width == 1024
    assert get_sensor("os0-128-512").width == 512 and get_sensor("os0-128-512").beams == 128
    # a capture moved away from its metadata: a clear error, and --metadata fixes it
    lone = tmp_path / "lone.pcap"
    shutil.copy(pcaps / "OS-1-32-G_v2.1.1_1024x10.pcap", lone)
    with pytest.raises(CaptureError, match=r"lone\.pcap: no Velodyne packets .* no Ouster metadata .*metadata="):
        open_capture(lone)
    cap = open_capture(lone, metadata=pcaps / "OS-1-32-G_v2.1.1_1024x10.json")
    assert cap.sensor.name == "os1-32-g-1024"
    with pytest.raises(CaptureError, match="metadata .*nope.json does not exist"):
        open_capture(lone, metadata=tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CaptureError, match=r"lone\.pcap: metadata bad\.json: not valid Ouster metadata"):
        open_capture(lone, metadata=bad)


def test_bad_inputs_give_one_clear_error(real_data, tmp_path):
    with pytest.raises(CaptureError, match=r"missing\.pcap: no such file"):
        open_capture(tmp_path / "missing.pcap")
    cut = tmp_path / "cut.pcap"
    cut.write_bytes((real_data / "pcap" / "hdl32_example.pcap").read_bytes()[:100_000])
    with pytest.raises(CaptureError, match=r"cut\.pcap: truncated: packet record 83 ends at byte 100648, past the "
                                           r"end of the file \(100000 bytes\)"):
        open_capture(cut)
    junk = tmp_path / "junk.pcap"
    junk.write_bytes(b"hello, not a capture" * 10)
    with pytest.raises(CaptureError, match=r"junk\.pcap: not a pcap file \(starts with 68656c6c"):
        open_capture(junk)
    ng = tmp_path / "x.pcap"
    ng.write_bytes(b"\x0a\x0d\x0d\x0a" + bytes(60))
    with pytest.raises(CaptureError, match="pcapng is not supported"):
        open_capture(ng)
    with pytest.raises(CaptureError, match=r"\.bin: not a capture file"):
        open_capture(real_data / "velodyne-vlp16" / "vlp16_example_frame0.bin")


def test_captures_are_not_scans_and_their_rotations_are_named_by_index(real_data, tmp_path):
    assert is_capture("A.PCAP") and not is_capture("a.bin")
    assert not [p for p in find_scans(real_data / "pcap") if is_capture(p)]
    shutil.copy(real_data / "pcap" / "hdl32_example.pcap", tmp_path / "drive.pcap")
    capture = open_capture(tmp_path / "drive.pcap")
    names = [rotation_name(capture.path, rot) for rot in capture]
    assert names == [f"drive_r{i:06d}" for i in range(5)]


def test_hdl64e_without_calibration_in_the_stream_is_refused(real_data):
    """HDL-64E packets (status bytes varying where others carry a fixed product id) need the calibration the
    stream carries; a stream without it is refused, not decoded with a guessed table."""
    head = [d for _, d in velodyne._payloads(real_data / "pcap" / "hdl32_example.pcap")][:200]
    packets = [(i * 0.0003, p[:-2] + bytes([ord("H"), i % 256])) for i, p in enumerate(head)]
    assert velodyne.detect_model([p for _, p in packets]).name == "hdl64e"
    with pytest.raises(ValueError, match="HDL-64E packets, but no calibration found in the first 200"):
        list(velodyne.decode_packets(packets))


def test_corrupt_bytes_inside_a_capture_are_named_at_their_offset(real_data, tmp_path):
    """Garbage between two records (not a capture cut off): the capture opens, its rotations before the garbage
    decode, then CaptureError names the byte offset; garbage before the first packet is refused on opening; a
    capture cut inside its last record is still 'truncated'."""
    data = (real_data / "pcap" / "hdl32_example.pcap").read_bytes()
    at = 24
    for _ in range(700):
        at += 16 + int.from_bytes(data[at + 8:at + 12], "little")
    (tmp_path / "cut.pcap").write_bytes(data[:at])
    before_it = len(list(open_capture(tmp_path / "cut.pcap")))  # the whole capture up to the garbage
    for fill in (bytes(5000), np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes()):
        bad = tmp_path / "bad.pcap"
        bad.write_bytes(data[:at] + fill + data[at:])
        capture = open_capture(bad)
        got = []
        with pytest.raises(CaptureError, match=rf"bad\.pcap: corrupt record at byte offset {at} \(not a pcap "
                                               rf"record header; the {len(data) + 5000 - at} bytes from there"):
            got.extend(capture)
        assert len(got) == before_it == 4
    (tmp_path / "start.pcap").write_bytes(data[:24] + bytes(100) + data[24:])
    with pytest.raises(CaptureError, match=r"start\.pcap: corrupt record at byte offset 24 .*no packet before it"):
        open_capture(tmp_path / "start.pcap")


def test_ouster_metadata_of_another_sensor_is_refused_on_opening(real_data):
    pcaps = real_data / "pcap"
    with pytest.raises(CaptureError, match=r"ouster_example\.pcap: metadata OS-1-128_v2\.3\.0_1024x10\.json does "
                                           r"not fit the capture: it describes lidar packets of 8448 bytes "
                                           r"\(RNG15_RFL8_NIR8 profile, 128 x 1024\); the capture's UDP payloads "
                                           r"are of 12608 bytes"):
        open_capture(pcaps / "ouster_example.pcap", metadata=pcaps / "OS-1-128_v2.3.0_1024x10.json")
