"""Projection speed on real KITTI scans: points -> range image and back, per sensor convention.

Run: .venv/bin/python benchmarks/bench_projection.py [--repeats 21]
Reports the median over repeats (after one warm-up) on this machine.
"""
import argparse
import platform
import time
from pathlib import Path

import numpy as np

from flashsr.projection import project, unproject
from flashsr.sensors import get_sensor

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "kitti-hdl64"


def median_ms(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--scan", default=str(ROOT / "kitti_raw_seqA_0000000000.bin"))
    args = ap.parse_args()
    pts = np.fromfile(args.scan, dtype=np.float32).reshape(-1, 4)
    print(f"scan {Path(args.scan).name}: {len(pts):,} points; {platform.processor() or platform.machine()}, "
          f"numpy {np.__version__}")
    print(f"{'sensor':16s} {'project ms':>11s} {'closest ms':>11s} {'unproject ms':>13s}")
    for name in ("kitti-tulip", "kitti-rangenet", "hdl64e-kitti"):
        s = get_sensor(name)
        img = project(pts, s).range
        print(f"{name:16s} {median_ms(lambda: project(pts, s), args.repeats):11.2f} "
              f"{median_ms(lambda: project(pts, s, order='closest'), args.repeats):11.2f} "
              f"{median_ms(lambda: unproject(img, s), args.repeats):13.2f}")


if __name__ == "__main__":
    main()
