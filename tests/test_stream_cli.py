"""``flashsr stream``'s options (``--loop``, ``--host``, ``--threads``) and the file system failing under it: a full disk (here a file-size limit, which fails the
MCAP writes the same way without needing a full disk) ends the stream with exit 1, one stderr line naming the MCAP
file and the OS's reason, and no temporary file; a failure found only when the file is finished is reported the
same way."""
from __future__ import annotations

import re
import resource
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from flashsr.cli import main
from flashsr.commands.stream import STREAM_THREADS
from flashsr.live.publish import Publisher, PublishError

pytestmark = pytest.mark.real


def _limited(limit_bytes: int):
    def apply() -> None:  # in the child: a write past the limit fails with EFBIG instead of killing it
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return apply


def test_a_failing_mcap_write_is_one_line_and_leaves_nothing(real_data, tmp_path):
    out = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "flashsr.cli", "stream", "--pcap", str(real_data / "pcap" / "hdl32_example.pcap"),
           "--rate", "max", "--policy", "block", "--model", "bilinear_skip", "--mcap", str(out)]
    child = subprocess.run(cmd, capture_output=True, text=True, timeout=120, preexec_fn=_limited(300_000))
    lines = child.stderr.strip().splitlines()
    assert child.returncode == 1, child.stderr
    assert lines[-1] == f"error: stream failed: --mcap {out}: cannot write (File too large); the unfinished file " \
                        "is deleted", child.stderr
    assert len(lines) == 2 and lines[0].startswith("stream: replaying"), child.stderr  # the start line, the error
    assert list(tmp_path.iterdir()) == []


class _FailingWriter:
    def close(self) -> None:
        raise RuntimeError("FoxgloveError: MCAP error: No space left on device (os error 28)")


def test_a_file_that_cannot_be_finished_is_deleted_and_raised(tmp_path):
    out = tmp_path / "run.mcap"
    publisher = Publisher(mcap=out)
    points = np.zeros((10, 5), np.float32)
    publisher.publish(points, points, "velodyne", 0.0)
    real, publisher._writer = publisher._writer, _FailingWriter()
    with pytest.raises(PublishError, match=r"cannot finish the file \(MCAP error: No space left on device"):
        publisher.close()
    real.close()
    publisher.close()  # safe to call again: nothing more to report
    assert list(tmp_path.iterdir()) == []


def _summary(out: str) -> dict[str, int]:
    found = re.search(r"frames in (\d+), up-sampled (\d+), .*; (\d+) packets", out)
    assert found, out
    return dict(zip(("frames", "upsampled", "packets"), map(int, found.groups())))


def test_loop_replays_the_capture_n_times_and_threads_are_restored(real_data, tmp_path, capsys):
    pcap = str(real_data / "pcap" / "hdl32_example.pcap")
    before = torch.get_num_threads()
    runs = {}
    for loops, threads in ((1, "2"), (3, None)):
        out = tmp_path / f"loop{loops}.mcap"
        argv = ["stream", "--pcap", pcap, "--rate", "max", "--policy", "block", "--model", "bilinear_skip",
                "--mcap", str(out), "--loop", str(loops)] + (["--threads", threads] if threads else [])
        assert main(argv) == 0
        captured = capsys.readouterr()
        assert torch.get_num_threads() == before  # the stream's setting ends with it
        assert f"({threads or STREAM_THREADS} thread" in captured.err, captured.err
        runs[loops] = _summary(captured.out)
    assert runs[3]["packets"] == 3 * runs[1]["packets"] == 3 * 876
    assert runs[3]["frames"] >= 3 * runs[1]["frames"]
    with open(tmp_path / "loop1.mcap", "rb") as f:  # the clouds' frame: velodyne_pointcloud's, not a table name
        clouds = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert len(clouds) == runs[1]["upsampled"] and all(b"\x12\x08velodyne" in c and b"hdl32e" not in c
                                                        for c in clouds)


@pytest.mark.parametrize("argv, message", [
    (["--udp", "--loop", "2"], "--loop applies to --pcap replays only"),
    (["--pcap", "x.pcap", "--loop", "-1"], "--loop must be >= 0, got -1"),
    (["--pcap", "x.pcap", "--host", "127.0.0.1"], "--host applies to --udp only"),
    (["--udp", "0", "--host", "192.0.2.1"], "UDP port 2368 on 192.0.2.1: cannot bind"),
    (["--udp", "--threads", "0"], "--threads must be >= 1, got 0"),
], ids=["loop-udp", "loop-negative", "host-pcap", "host-not-here", "threads"])
def test_option_mistakes_are_one_line_exit_2(argv, message, tmp_path, capsys):
    assert main(["stream", *argv, "--mcap", str(tmp_path / "out.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


def test_drop_beams_streams_a_full_resolution_ouster_with_its_shipped_model(real_data, tmp_path, capsys):
    out = tmp_path / "os1.mcap"
    assert main(["stream", "--pcap", str(real_data / "pcap" / "ouster_example.pcap"), "--rate", "max", "--policy",
                 "block", "--drop-beams", "4", "--mcap", str(out)]) == 0
    captured = capsys.readouterr()
    assert "model tulip_tiny_os1-64 " in captured.err, captured.err
    published = _summary(captured.out)["upsampled"]
    with open(out, "rb") as f:
        clouds = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert published >= 1 and len(clouds) == published
    assert all(b"\x12\x09os_sensor" in c for c in clouds)  # ouster-ros' sensor frame
    assert main(["stream", "--pcap", str(real_data / "pcap" / "ouster_example.pcap"), "--drop-beams", "2",
                 "--mcap", str(tmp_path / "x.mcap")]) == 2
    assert "--drop-beams 2: tulip_tiny_os1-64 up-samples by 4" in capsys.readouterr().err


def test_a_model_of_another_sensor_is_refused_before_streaming(real_data, tmp_path, capsys):
    pcap = str(real_data / "pcap" / "hdl32_example.pcap")
    assert main(["stream", "--pcap", pcap, "--model", "tulip_tiny", "--mcap", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: tulip_tiny was trained for sensor kitti-tulip") and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_the_warm_up_runs_on_the_streams_sensor(real_data, tmp_path, monkeypatch):
    """With the sensor known before the first packet (here from the capture), the warm-up up-samples onto its
    target, so a compiled model compiles for the stream's shape, not for the model's default sensor."""
    from flashsr.infer import Upsampler

    seen = []
    real = Upsampler.upsample

    def spy(self, points, **kwargs):
        seen.append((len(points), kwargs.get("sensor")))
        return real(self, points, **kwargs)

    monkeypatch.setattr(Upsampler, "upsample", spy)
    pcap = str(real_data / "pcap" / "hdl32_example.pcap")
    assert main(["stream", "--pcap", pcap, "--rate", "max", "--policy", "block", "--mcap", str(tmp_path / "x.mcap")]) \
        == 0
    (n, warm), (_, first) = seen[0], seen[1]
    assert n == 0 and warm is not None and warm == first and warm.beams == 128  # hdl32e made 4x denser


def test_live_ouster_packets_of_another_sensor_are_a_mistake(real_data, tmp_path):
    """``stream --udp`` with the metadata of another Ouster: its packets never fit; after the first 100 the stream
    ends with exit 2 and one line naming the metadata and the sizes, and leaves no MCAP (nothing was published)."""
    import socket

    from flashsr.live.udp import lidar_port, read_pcap, replay

    pcap, wrong = real_data / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap", real_data / "pcap" / "ouster_example.json"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "live.mcap"
    child = subprocess.Popen([sys.executable, "-m", "flashsr.cli", "stream", "--udp", str(port), "--host", "127.0.0.1",
                              "--sensor", "ouster", "--metadata", str(wrong), "--model", "bilinear_skip", "--mcap",
                              str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stderr.readline().startswith("stream: receiving ouster packets")  # bound and listening
        replay(read_pcap(pcap, lidar_port(pcap)), port, realtime=False)
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert child.returncode == 2, err
    assert err == (f"error: --metadata {wrong}: the first 100 packets are of 8448 bytes, none of the 12608 bytes of "
                   "the metadata's lidar packets (LEGACY profile); is it the metadata of this sensor?\n")
    assert list(tmp_path.iterdir()) == []


def test_other_foxglove_log_records_reach_the_applications_handlers_once(tmp_path):
    """The publisher's collector of MCAP write errors takes only those; any other record of foxglove's logger
    reaches the application's handlers once, as without it, and logging's last resort where there are none (a
    child process: pytest's own log handlers are always there)."""
    import io
    import logging

    from flashsr.live.publish import SINK_LOGGER

    publisher = Publisher(mcap=tmp_path / "x.mcap")
    seen, handler = io.StringIO(), None
    try:
        handler = logging.StreamHandler(seen)
        logging.getLogger().addHandler(handler)
        logging.getLogger(SINK_LOGGER).warning("an application handler")
        assert seen.getvalue() == "an application handler\n" and publisher._errors.reasons == []
    finally:
        logging.getLogger().removeHandler(handler)
        publisher.close(keep=False)
    code = ("import logging, sys; from flashsr.live.publish import Publisher, SINK_LOGGER; "
            f"p = Publisher(mcap={str(tmp_path / 'y.mcap')!r}); "
            "logging.getLogger(SINK_LOGGER).warning('no handler anywhere'); p.close(keep=False)")
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert child.returncode == 0 and child.stderr == "no handler anywhere\n", child.stderr
