"""Metric speed on one real 64x1024 KITTI frame: ``evaluate_frame`` (MAE, CD, voxel IoU/P/R/F1, overall and in
the near/far bins) per protocol, for a bicubic prediction.

Run: .venv/bin/python benchmarks/bench_metrics.py [--repeats 9] [--scan PATH]
Reports wall-clock median and min and the process CPU time over repeats (after one warm-up); requirement: wall
median <= 150 ms on the 2-core CPU. On a shared machine wall time grows with the load (printed alongside); CPU
time (summed over threads) is the steadier figure.
"""
import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from flashsr import metrics
from flashsr.data import load_range_image
from flashsr.models import create_model
from flashsr.projection import downsample, from_network, to_network
from flashsr.sensors import get_sensor

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "kitti-hdl64"
BUDGET_MS = 150.0


def times_ms(fn, repeats):
    """Wall and CPU (process, all threads) milliseconds per call, ``(repeats,)`` each, after one warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * np.array(wall), 1e3 * np.array(cpu)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--scan", default=str(ROOT / "kitti_raw_seqA_0000000000.bin"))
    args = ap.parse_args()
    sensor = get_sensor("kitti-tulip")
    gt = load_range_image(args.scan, sensor)
    with torch.no_grad():
        pred = from_network(create_model("bicubic")(torch.from_numpy(to_network(downsample(gt)))[None, None]))
    pred = pred[0, 0].numpy()
    backend = "pykdtree" if metrics._PyKDTree is not None else "scipy cKDTree"
    print(f"scan {Path(args.scan).name}: {int((gt > 0).sum()):,} valid pixels; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, KD-tree {backend}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    for protocol in metrics.PROTOCOLS:
        load = os.getloadavg()[0]
        wall, cpu = times_ms(lambda: metrics.evaluate_frame(pred, gt, sensor, protocol), args.repeats)
        verdict = "ok" if np.median(wall) <= BUDGET_MS else f"OVER the {BUDGET_MS:g} ms budget"
        print(f"evaluate_frame protocol={protocol:5s}: wall median {np.median(wall):6.1f} ms, min {wall.min():6.1f} ms; "
              f"CPU median {np.median(cpu):6.1f} ms over {args.repeats} runs (load average {load:.2f}) - {verdict}")
    print("rerun: .venv/bin/python benchmarks/bench_metrics.py --repeats", args.repeats)


if __name__ == "__main__":
    main()
