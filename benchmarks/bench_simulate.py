"""Simulator speed: scans per second for one sensor (default the 64 x 1024 HDL-64E).

One scene is generated (timed separately), then ``--frames`` consecutive frames are cast ``--rounds`` times;
the median and the best time per scan are reported. Files are not written (see ``flashsr simulate`` for that).
Numbers on a shared machine are noisy: compare medians of several runs.

    .venv/bin/python benchmarks/bench_simulate.py
    .venv/bin/python benchmarks/bench_simulate.py --sensor os1-128 --frames 10 --rounds 5
"""
from __future__ import annotations

import argparse
import shlex
import statistics
import sys
import time

from flashsr.sensors import get_sensor
from flashsr.simulate import SceneConfig, Simulator, generate_scene


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensor", default="hdl64e-kitti")
    p.add_argument("--frames", type=int, default=20, help="frames per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    sensor = get_sensor(args.sensor)

    start = time.perf_counter()
    scene = generate_scene(SceneConfig(), args.seed, frames=args.frames)
    scene_ms = 1e3 * (time.perf_counter() - start)
    sim = Simulator(sensor, scene, seed=args.seed)
    sim.scan(0)  # warm-up (imports, caches)
    times = []
    for _ in range(args.rounds):
        for frame in range(args.frames):
            start = time.perf_counter()
            sim.scan(frame)
            times.append(time.perf_counter() - start)
    median = statistics.median(times)
    print(f"sensor {sensor.name} ({sensor.beams} x {sensor.width} rays), scene of {len(scene)} primitives "
          f"made in {scene_ms:.0f} ms")
    print(f"scan: median {1e3 * median:.1f} ms ({1 / median:.1f} scans/s), best {1e3 * min(times):.1f} ms, "
          f"{len(times)} scans")
    rerun = shlex.join(argv if argv is not None else sys.argv[1:])
    print(f"rerun: .venv/bin/python benchmarks/bench_simulate.py {rerun}".rstrip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
