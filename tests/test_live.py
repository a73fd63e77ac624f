"""Live streaming (flashsr.live, ``flashsr stream``): real captures replayed over loopback UDP, up-sampled, published
to a Foxglove WebSocket client and an MCAP file; the frame-dropping policy on the live path; the one-line errors."""
from __future__ import annotations

import base64
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from flashsr import live
from flashsr.cli import main
from flashsr.infer import Upsampler
from flashsr.live.publish import DENSE_TOPIC, SPARSE_TOPIC, Publisher
from flashsr.live.udp import PcapError, PortInUseError, UdpReceiver, lidar_port, read_pcap, replay
from flashsr.sources import open_capture

pytestmark = pytest.mark.real


@pytest.fixture(scope="module")
def hdl32(real_data):
    """The HDL-32E capture (5 complete rotations in 0.48 s) and its rotations decoded straight from the file."""
    path = real_data / "pcap" / "hdl32_example.pcap"
    return path, list(open_capture(path))


@pytest.fixture(scope="module")
def upsampler():
    return Upsampler.load("bilinear_skip")


def _cloud_class(schema: bytes):
    """The protobuf class of ``foxglove.PointCloud`` from a serialized FileDescriptorSet."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.PointCloud"))


class FoxgloveClient:
    """A minimal WebSocket client (RFC 6455, subprotocol ``foxglove.sdk.v1``) that subscribes to every advertised
    channel and collects the decoded messages per topic in a background thread."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade"
                           f"\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(4096)
        head, self.buf = head.split(b"\r\n\r\n", 1)
        assert b" 101 " in head.split(b"\r\n")[0], head
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list] = defaultdict(list)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise EOFError
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _frame(self) -> tuple[int, bytes]:
        payload, opcode = b"", None
        while True:
            b0, b1 = self._exact(2)
            size = b1 & 0x7F
            if size >= 126:
                size = int.from_bytes(self._exact(2 if size == 126 else 8), "big")
            payload += self._exact(size)
            opcode = opcode or b0 & 0x0F
            if b0 & 0x80:
                return opcode, payload

    def _send_text(self, obj: dict) -> None:
        data, mask = json.dumps(obj).encode(), os.urandom(4)
        assert len(data) < 126
        self.sock.sendall(bytes([0x81, 0x80 | len(data)]) + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def _read(self) -> None:
        try:
            while True:
                opcode, payload = self._frame()
                if opcode == 1 and json.loads(payload)["op"] == "advertise":
                    channels = json.loads(payload)["channels"]
                    self.channels.update({c["id"]: c for c in channels})
                    self._send_text({"op": "subscribe",
                                     "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in channels]})
                elif opcode == 2 and payload[0] == 1:  # message data: subscription id, log time, payload
                    sub, _ = struct.unpack_from("<IQ", payload, 1)
                    channel = self.channels[sub]
                    cls = _cloud_class(base64.b64decode(channel["schema"]))
                    self.messages[channel["topic"]].append(cls.FromString(payload[13:]))
                elif opcode == 8:
                    return
        except (EOFError, OSError):
            return

    def wait_for(self, topic: str, count: int, timeout: float = 20.0) -> list:
        end = time.monotonic() + timeout
        while len(self.messages[topic]) < count and time.monotonic() < end:
            time.sleep(0.02)
        return self.messages[topic]


def _read_mcap(path) -> dict[str, list]:
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema.name == "foxglove.PointCloud" and channel.message_encoding == "protobuf"
            out[channel.topic].append(_cloud_class(schema.data).FromString(message.data))
    return out


def _wait(condition, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def test_realtime_replay_publishes_every_rotation(hdl32, upsampler, tmp_path):
    """The capture at its recorded rate through loopback UDP: every complete rotation is up-sampled, published,
    received by a WebSocket client and written to the MCAP file, with the rotation's points and stamp."""
    pcap, reference = hdl32
    out = tmp_path / "live.mcap"
    publisher = Publisher(mcap=out, foxglove_at=("127.0.0.1", 0), sparse=True)
    client = FoxgloveClient(publisher.port)
    _wait(lambda: publisher.subscribers(DENSE_TOPIC) == publisher.subscribers(SPARSE_TOPIC) == 1)
    receiver = UdpReceiver(0, "127.0.0.1", end_on_empty=True)
    frames: list[live.FrameLog] = []
    start = time.monotonic()
    try:
        stats = live.run(receiver, live.velodyne_decoder(), upsampler, publisher, policy="block",
                         replay_packets=read_pcap(pcap, lidar_port(pcap)), on_frame=frames.append)
        assert time.monotonic() - start > 0.4  # the recorded 0.48 s of packets were not sent at once
        dense, sparse = client.wait_for(DENSE_TOPIC, len(reference)), client.wait_for(SPARSE_TOPIC, len(reference))
    finally:
        publisher.close()
        receiver.close()
    n = len(reference)
    assert n == 5 and (stats.frames_in, stats.upsampled, stats.dropped, stats.decoded.partial_dropped) == (n, n, 0, 1)
    assert stats.packets == stats.packets_sent == 876 and len(stats.latencies_s) == n
    assert [f.index for f in frames] == list(range(n))
    assert [len(m.data) // 16 for m in sparse] == [len(r.points) for r in reference] == [f.points_in for f in frames]
    assert [len(m.data) // 28 for m in dense] == [f.points_out for f in frames]  # + confidence, ring, time
    assert all(f.points_out > 1.5 * f.points_in and 0 < f.compute_s <= f.latency_s < 10 for f in frames)
    first = np.frombuffer(sparse[0].data, np.float32).reshape(-1, 4)
    assert np.array_equal(first, reference[0].points[:, :4])  # the points as decoded from the file
    cloud = dense[0]
    assert cloud.frame_id == "velodyne" and cloud.point_stride == 28  # velodyne_pointcloud's frame
    assert [(f.name, f.offset, f.type) for f in cloud.fields] == [(c, 4 * i, 7) for i, c in enumerate("xyz")] + [
        ("intensity", 12, 7), ("confidence", 16, 7), ("ring", 20, 3), ("time", 24, 7)]  # 7: FLOAT32, 3: UINT16
    records = np.frombuffer(cloud.data, np.dtype({"names": ["c", "ring", "t"], "formats": ["<f4", "<u2", "<f4"],
                                                  "offsets": [16, 20, 24], "itemsize": 28}))
    n0 = len(reference[0].points)
    assert (records["c"][:n0] == 1).all() and (records["c"] > 0).all()
    assert np.array_equal(records["ring"][:n0], 4 * reference[0].points[:, 4])  # the lasers, on the dense layout
    assert 0 <= records["t"].min() and records["t"].max() < 0.11  # one 10 Hz rotation
    stamps = [m.timestamp.seconds + m.timestamp.nanos * 1e-9 for m in dense]
    assert np.allclose(stamps, [r.stamp_s for r in reference], atol=1e-6)  # the capture's clock, not the replay's
    assert np.allclose(stamps, [f.stamp_s for f in frames], atol=1e-6)
    recorded = _read_mcap(out)
    assert {t: len(v) for t, v in recorded.items()} == {DENSE_TOPIC: n, SPARSE_TOPIC: n}
    assert [m.data for m in recorded[DENSE_TOPIC]] == [m.data for m in dense]
    assert [p.name for p in tmp_path.iterdir()] == ["live.mcap"]  # the temporary file was renamed


class _Slow:
    """An up-sampler taking ``cost`` s per frame (returns the input); raises KeyboardInterrupt at call ``stop_at``
    (call 1 is the warm-up of :func:`flashsr.live.run`)."""

    factor, offset = 4, 0
    model = torch.nn.Identity()  # no weights: fits every sensor (flashsr.infer.target_sensor)

    def __init__(self, cost: float, stop_at: int | None = None) -> None:
        self.cost, self.stop_at, self.calls = cost, stop_at, 0

    def upsample(self, points: np.ndarray, **kwargs) -> np.ndarray:
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt
        time.sleep(self.cost)
        return points


def test_drop_oldest_on_the_live_path(hdl32, tmp_path):
    """Up-sampling slower than the 10 Hz sensor: older waiting rotations are dropped, the newest is always taken,
    and every rotation is either published or counted as dropped."""
    pcap, reference = hdl32
    publisher, receiver = Publisher(mcap=tmp_path / "drop.mcap"), UdpReceiver(0, "127.0.0.1", end_on_empty=True)
    frames: list[live.FrameLog] = []
    try:
        stats = live.run(receiver, live.velodyne_decoder(), _Slow(0.3), publisher,
                         replay_packets=read_pcap(pcap, 2368), on_frame=frames.append)
    finally:
        publisher.close()
        receiver.close()
    assert stats.frames_in == len(reference) == stats.upsampled + stats.dropped and stats.dropped >= 1
    assert frames[-1].index == len(reference) - 1 and sum(f.dropped_before for f in frames) == stats.dropped
    assert len(_read_mcap(tmp_path / "drop.mcap")[DENSE_TOPIC]) == stats.upsampled
    assert "dropped" in stats.summary() and "p95" in stats.summary()


def test_ctrl_c_keeps_a_complete_mcap(hdl32, tmp_path):
    pcap, _ = hdl32
    out = tmp_path / "stopped.mcap"
    publisher, receiver = Publisher(mcap=out), UdpReceiver(0, "127.0.0.1", end_on_empty=True)
    try:
        stats = live.run(receiver, live.velodyne_decoder(), _Slow(0.0, stop_at=3), publisher, policy="block",
                         replay_packets=read_pcap(pcap, 2368), realtime=False)
    finally:
        publisher.close()
        receiver.close()
    assert stats.interrupted and stats.upsampled == 1 and "(interrupted)" in stats.summary()
    assert len(_read_mcap(out)[DENSE_TOPIC]) == 1 and [p.name for p in tmp_path.iterdir()] == ["stopped.mcap"]


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_stop_signals_keep_a_complete_mcap(hdl32, tmp_path, signum):
    """``systemctl stop`` (SIGTERM) or a closed terminal (SIGHUP) mid-stream ends it as Ctrl-C does: the MCAP file
    is finished and renamed into place holding every frame the summary says was published; exit 128 + signal."""
    pcap, reference = hdl32
    out = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "flashsr.cli", "stream", "--pcap", str(pcap), "--mcap", str(out), "--model",
           "bilinear_skip", "--policy", "block", "-v"]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    before = []
    for line in child.stderr:  # the replay (0.48 s at its recorded rate) is still running after the first frame
        before.append(line)
        if line.startswith("frame 0 "):
            break
    child.send_signal(signum)
    stdout, stderr = child.communicate(timeout=60)
    name = signal.Signals(signum).name
    assert child.returncode == 128 + signum, "".join(before) + stderr
    assert "Traceback" not in stderr and "error:" not in stderr
    summary = re.search(r"up-sampled (\d+),", stdout)
    assert summary and f"(stopped by {name})" in stdout and f"wrote {out}" in stdout, stdout
    published = int(summary.group(1))
    assert 1 <= published < len(reference)  # stopped mid-run
    assert len(_read_mcap(out)[DENSE_TOPIC]) == published
    assert [p.name for p in tmp_path.iterdir()] == ["run.mcap"]  # no temporary left


def test_max_rate_replay_loses_nothing(hdl32):
    pcap, _ = hdl32
    receiver = UdpReceiver(0, "127.0.0.1", end_on_empty=True)
    got = []
    thread = threading.Thread(target=lambda: got.extend(receiver.packets()))
    thread.start()
    sent = replay(read_pcap(pcap, 2368), receiver.port, realtime=False,
                  received_bytes=lambda: receiver.received_bytes)
    thread.join(10)
    receiver.close()
    assert sent == len(got) == 876 and [p.data for p in got] == [d for _, d in read_pcap(pcap, 2368)]


def test_a_failing_replay_ends_the_stream_and_raises():
    def packets():
        yield 0.0, b"x" * 1206
        raise PcapError("capture.pcap: corrupt capture")

    def no_rotations(received, stats):
        for _ in received:  # ends at the end mark
            pass
        return iter(())

    receiver = UdpReceiver(0, "127.0.0.1", end_on_empty=True)
    with pytest.raises(PcapError, match="corrupt"):  # the receiver got the end mark: run returns, then raises
        live.run(receiver, no_rotations, _Slow(0.0), Publisher(), replay_packets=packets())
    receiver.close()


def test_pcap_reading_and_errors(real_data, tmp_path):
    assert lidar_port(real_data / "pcap" / "ouster_example.pcap") == 7502
    assert lidar_port(real_data / "pcap" / "hdl32_example.pcap") == 2368  # not the position packets' 8308
    (tmp_path / "text.pcap").write_text("not a capture")
    for path, message in ((tmp_path / "text.pcap", "not a pcap"), (tmp_path / "missing.pcap", "no such")):
        with pytest.raises(PcapError, match=message):
            lidar_port(path)
    taken = UdpReceiver(0, "127.0.0.1")
    with pytest.raises(PortInUseError, match=f"UDP port {taken.port} .* in use"):
        UdpReceiver(taken.port, "127.0.0.1")
    taken.close()


def test_cli_replay_writes_mcap(real_data, tmp_path, capsys):
    out = tmp_path / "vlp16.mcap"
    pcap = real_data / "pcap" / "velodyne_example.pcap"
    code = main(["stream", "--pcap", str(pcap), "--rate", "max", "--model", "bilinear_skip", "--mcap", str(out),
                 "-v"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "up-sampled 1," in captured.out and "frame 0 " in captured.err
    assert len(_read_mcap(out)[DENSE_TOPIC]) == 1 == len(list(open_capture(pcap)))


def _bound(kind: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, kind)
    sock.bind(("0.0.0.0", 0))
    if kind == socket.SOCK_STREAM:
        sock.listen()
    return sock


@pytest.mark.parametrize("case", ["sensor", "metadata", "pcap", "udp-port", "foxglove-port", "exists", "nowhere"])
def test_cli_errors_are_one_line(case, real_data, tmp_path, capsys):
    out = tmp_path / "out.mcap"
    pcap = str(real_data / "pcap" / "velodyne_example.pcap")
    taken = _bound(socket.SOCK_STREAM if case == "foxglove-port" else socket.SOCK_DGRAM)
    (tmp_path / "text.pcap").write_text("not a capture")
    if case == "exists":
        out.write_bytes(b"")
    args, message = {
        "sensor": (["--pcap", pcap, "--sensor", "vlp17"], "--sensor vlp17: unknown sensor"),
        "metadata": (["--udp", "--sensor", "os1-64"], "needs its metadata"),
        "pcap": (["--pcap", str(tmp_path / "text.pcap")], "not a pcap"),
        "udp-port": (["--udp", str(taken.getsockname()[1])], "in use"),
        "foxglove-port": (["--pcap", pcap, "--foxglove", str(taken.getsockname()[1])], "port in use"),
        "exists": (["--pcap", pcap], "exists; pass --overwrite"),
        "nowhere": (["--pcap", pcap], "nowhere to publish"),
    }[case]
    outputs = [] if case == "nowhere" else ["--mcap", str(out)]
    code = main(["stream", *args, "--model", "bilinear_skip", *outputs])
    taken.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap"] * (case == "exists") + ["text.pcap"]
