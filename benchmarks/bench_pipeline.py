"""Points in, points out: the whole ``flashsr upsample`` path per frame for shipped models, on real KITTI scans.

Per frame: read the ``.bin`` scan, keep every 4th beam (``drop_beams=4``, the 16-beam input), project, run the
model, un-project, merge with the input points (``Upsampler.upsample``); writing the output file is left out
(disk speed). ``--low-res`` times what a real 16-beam sensor's scan goes through instead: the scans are thinned
once beforehand (written as 16-beam ``.bin`` files in a temporary folder), then read, projected, up-sampled and
merged, with no thinning in the timed path. Median over ``--rounds`` passes over the 7 scans, batch 1, ``--threads`` torch threads, glibc told
to keep freed memory as in ``flashsr benchmark``. ``--stages`` also times each step of that path on its own
(median ms): read, thin (``drop_beams``: a 16-beam sensor's own scans skip it), project, model
(``predict_raw``), finish (valid window, measured rows copied back), merge (un-project, append to the input).

    .venv/bin/python benchmarks/bench_pipeline.py --models flash_small tulip_tiny bilinear_skip --stages
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import torch

from flashsr.bench import keep_freed_memory
from flashsr.data import real_data_root
from flashsr.infer import Upsampler, keep_rows
from flashsr.io import read_scan
from flashsr.projection import project

REAL = real_data_root()


def stage_times(up: Upsampler, files: list, rounds: int) -> dict[str, float]:
    """Median ms of each step of :meth:`Upsampler.upsample` with ``drop_beams=4`` over ``files``."""
    sensor = up.sensor
    low_sensor = sensor.low_res(up.factor, up.offset)
    times: dict[str, list[float]] = {}

    def timed(name: str, fn: Callable, *args):
        t = time.perf_counter()
        out = fn(*args)
        times.setdefault(name, []).append((time.perf_counter() - t) * 1e3)
        return out

    for _ in range(rounds):
        for f in files:
            points = timed("read", read_scan, f)
            low = timed("thin", keep_rows, points, sensor, 4)
            projected = timed("project", project, low, low_sensor)
            image = projected.range[None]
            raw, _ = timed("model", up.predict_raw, torch.from_numpy(image))
            pred = timed("finish", up.finish, image, raw)
            timed("merge", up.merge_points, low, pred.range[0], pred.confidence[0], None, sensor, projected.index)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["flash_small", "tulip_tiny", "bilinear_skip"])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--stages", action="store_true", help="also time each step of the path")
    p.add_argument("--compile", action="store_true", help="Upsampler.compile() every model (warm-up compiles)")
    p.add_argument("--low-res", action="store_true", help="16-beam scans in (thinned beforehand, not timed)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    files = sorted((REAL / "kitti-hdl64").glob("*.bin"))
    ups = {m: Upsampler.load(m) for m in args.models}
    thin = {"drop_beams": 4}
    if args.low_res:
        tmp = tempfile.TemporaryDirectory()
        first = next(iter(ups.values()))
        lows = []
        for f in files:
            lows.append(Path(tmp.name) / f.name)
            keep_rows(read_scan(f), first.sensor, 4).tofile(lows[-1])
        files, thin = lows, {}
    if args.compile:
        ups = {m: up.compile() for m, up in ups.items()}
    times: dict[str, list[float]] = {m: [] for m in ups}
    for f in files[:2]:  # warm-up
        for up in ups.values():
            up.upsample(read_scan(f), **thin)
    for _ in range(args.rounds):
        for f in files:
            for name, up in ups.items():  # interleaved, so drifts of the machine hit every model alike
                t = time.perf_counter()
                up.upsample(read_scan(f), **thin)
                times[name].append(time.perf_counter() - t)
    print(f"{len(files)} real KITTI scans ({'16-beam, thinned beforehand' if args.low_res else 'drop_beams=4'}) x "
          f"{args.rounds} rounds, {args.threads} threads, batch 1{', compiled' if args.compile else ''}")
    print("| model | median ms/frame | frames/s | min ms |\n|---|---|---|---|")
    for name, t in times.items():
        med = statistics.median(t) * 1e3
        print(f"| {name} | {med:.1f} | {1e3 / med:.1f} | {min(t) * 1e3:.1f} |")
    if args.stages and not args.low_res:
        rows = {name: stage_times(up, files, args.rounds) for name, up in ups.items()}
        steps = list(next(iter(rows.values())))
        print(f"\n| model | {' | '.join(steps)} | sum |\n|---|{'---|' * (len(steps) + 1)}")
        for name, st in rows.items():
            print(f"| {name} | {' | '.join(f'{st[s]:.1f}' for s in steps)} | {sum(st.values()):.1f} |")


if __name__ == "__main__":
    main()
