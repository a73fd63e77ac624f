"""Latency budget of real sensors, points in -> points out: packet decoding, projection, model, un-projection.

For each (model, capture): decode every packet of the real capture into full rotations (``flashsr.sources``;
the time per rotation is the decoding share), then run each rotation through ``Upsampler.upsample`` (project,
model, un-project, merge with the input). Captures of a full-resolution sensor (the Ouster OS1-128 and OS1-64
recordings) keep every 4th row first (``drop_beams=4``: the low-resolution sensor the model is for); the VLP-16
scans are the model's input as they are. Decoding is timed on the whole capture, i.e. on the packets of the
full-resolution sensor, an upper bound for a sensor with 4x fewer beams. Median over ``--rounds``, batch 1,
``--threads`` torch threads, glibc told to keep freed memory as in ``flashsr benchmark``. A sensor spinning at
10 Hz leaves 100 ms per rotation.

    .venv/bin/python benchmarks/bench_sensors.py
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from flashsr.bench import keep_freed_memory
from flashsr.data import real_data_root
from flashsr.infer import Upsampler, keep_rows
from flashsr.sources import open_capture

REAL = real_data_root()
CASES = [  # (model, capture, drop_beams)
    ("tulip_tiny_os1-128", "pcap/OS-1-128_v2.3.0_1024x10_lb_n3.pcap", 4),
    ("tulip_tiny_os1-64", "pcap/ouster_example.pcap", 4),
    ("tulip_tiny_vlp16", "pcap/velodyne_example.pcap", None),
    ("bilinear_skip", "pcap/velodyne_example.pcap", None),
]


def decode_ms(capture) -> tuple[float, list]:
    """Milliseconds per complete rotation to decode the whole capture, and the rotations."""
    t = time.perf_counter()
    rotations = list(capture)
    return (time.perf_counter() - t) * 1e3 / max(len(rotations), 1), rotations


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    print(f"{args.rounds} rounds, {args.threads} threads, batch 1, torch {torch.__version__}")
    print("| model | capture | input rows | points in | decode ms | upsample ms | total ms | keeps 10 Hz |\n"
          "|---|---|---|---|---|---|---|---|")
    for model, capture_path, drop in CASES:
        sensor = "vlp16-x4" if model == "bilinear_skip" else None
        up = Upsampler.load(model, sensor=sensor)
        capture = open_capture(REAL / capture_path, sensor="vlp16" if "vlp16" in capture_path else None)
        decode, rotations = [], []
        for _ in range(args.rounds):
            ms, rotations = decode_ms(capture)
            decode.append(ms)
        frames = [rot.points for rot in rotations]
        up.upsample(frames[0], drop_beams=drop)  # warm-up
        run = []
        for _ in range(args.rounds):
            for pts in frames:
                t = time.perf_counter()
                up.upsample(pts, drop_beams=drop)
                run.append((time.perf_counter() - t) * 1e3)
        points_in = statistics.median(len(keep_rows(f, up.sensor, drop, up.offset)) if drop else len(f) for f in frames)
        d, u = statistics.median(decode), statistics.median(run)
        print(f"| {model} | {capture_path.split('/')[-1]} | {up.sensor.beams // up.factor} | {points_in:,.0f} | "
              f"{d:.1f} | {u:.1f} | {d + u:.1f} | {'yes' if d + u < 100 else 'no'} |")


if __name__ == "__main__":
    main()
