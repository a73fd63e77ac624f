"""Does ``flashsr stream`` keep up with a 10 Hz sensor? The README's live command, fed by a replay from another
process as a sensor would feed it: frames in, up-sampled and dropped, and the latency, for each ``--threads``.

The stream runs as ``flashsr stream --udp PORT --sensor SENSOR --mcap OUT [--foxglove 0] --threads N`` in a child
process; this process replays a real capture's packets to that port at their recorded timing (``--loop`` passes
back to back: ``velodyne_example.pcap`` holds one VLP-16 rotation), then stops the child with SIGTERM, as
``systemctl stop`` would, and reads its summary line.

    .venv/bin/python benchmarks/bench_stream.py --threads 1 2 --loops 100
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flashsr.live.udp import lidar_port, loop_pcap, replay

REAL = Path(os.environ.get("FLASHSR_REAL_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"))
SUMMARY = re.compile(r"frames in (\d+), up-sampled (\d+), dropped (\d+).*?latency median ([\d.]+) ms, "
                     r"p95 ([\d.]+) ms")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_once(pcap: Path, sensor: str, threads: int, loops: int, foxglove: bool) -> dict:
    port = _free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "flashsr.cli", "stream", "--udp", str(port), "--host", "127.0.0.1",
               "--sensor", sensor, "--mcap", str(Path(tmp) / "run.mcap"), "--threads", str(threads)]
        child = subprocess.Popen(cmd + (["--foxglove", "0"] if foxglove else []), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        start_line = child.stderr.readline()  # printed once the model is loaded and warmed up
        packets = list(loop_pcap(pcap, lidar_port(pcap), loops))
        started = time.monotonic()
        replay(packets, port, realtime=True)
        seconds = time.monotonic() - started
        time.sleep(1.0)  # the last rotation's up-sampling
        child.send_signal(signal.SIGTERM)
        out, err = child.communicate(timeout=60)
    found = SUMMARY.search(out)
    if found is None:
        raise RuntimeError(f"no summary from the stream: {start_line}{out}{err}")
    frames, upsampled, dropped = map(int, found.groups()[:3])
    return {"threads": threads, "seconds": seconds, "rate_hz": frames / seconds, "frames": frames,
            "upsampled": upsampled, "dropped": dropped, "median_ms": float(found.group(4)),
            "p95_ms": float(found.group(5)), "model": re.search(r"model (\S+)", start_line).group(1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pcap", type=Path, default=REAL / "pcap" / "velodyne_example.pcap")
    p.add_argument("--sensor", default="vlp16")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--loops", type=int, default=100, help="passes of the capture (velodyne_example: 1 rotation each)")
    p.add_argument("--no-foxglove", action="store_true", help="MCAP only (the README's command also serves Foxglove)")
    args = p.parse_args()
    print(f"CPU: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; {args.pcap.name} x {args.loops}"
          f", sensor {args.sensor}")
    print("| --threads | model | frames in | up-sampled | dropped | input rate Hz | latency median ms | p95 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for threads in args.threads:
        r = run_once(args.pcap, args.sensor, threads, args.loops, not args.no_foxglove)
        print(f"| {r['threads']} | `{r['model']}` | {r['frames']} | {r['upsampled']} | {r['dropped']} | "
              f"{r['rate_hz']:.1f} | {r['median_ms']:.1f} | {r['p95_ms']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
