"""Training throughput of the tiny configs on this machine: optimiser steps/s and samples/s of the real loop
(data loading, forward, backward, AdamW, logging), and samples/s of the data pipeline alone.

Run: .venv/bin/python benchmarks/bench_train.py [--configs configs/flash_tiny_sim.yaml ...] [--steps 24]
     [--set train.amp=bf16]
     [--warmup 12] [--workers 0 2]
Each config trains ``warmup + steps`` steps without validation in a temporary folder (its simulated data set is
generated first if missing); the rate is taken between the end of step ``warmup`` and the last step, from the
times in ``metrics.jsonl`` (the default warm-up is one epoch, after which the configs' ``data.cache`` holds
every frame). The data rate reads the frames uncached. The machine may be shared: the load average is printed
with the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from flashsr.train.config import load_config
from flashsr.train.distributed import DistInfo
from flashsr.train.loop import build_data, train

CONFIGS = sorted(str(p) for p in (Path(__file__).resolve().parents[1] / "configs").glob("*_tiny_sim.yaml"))


def train_rate(config: str, steps: int, warmup: int, out: Path, overrides: list[str] = ()) -> tuple[float, int]:
    """Optimiser steps per second of the real loop, and the batch size."""
    cfg = load_config(config, [f"train.out_dir={out}", f"train.max_steps={warmup + steps}", "train.val_every=0",
                               "train.val_baseline=null", "train.log_every=1", "train.tensorboard=false",
                               "train.keep_last_n=0", *overrides])
    train(cfg)
    times = [json.loads(line)["time"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    return steps / (times[warmup + steps - 1] - times[warmup - 1]), cfg.data.batch_size


def data_rate(config: str, batches: int, workers: int, out: Path) -> float:
    """Training samples per second of the DataLoader alone, uncached (read, project, augment, collate)."""
    cfg = load_config(config, [f"train.out_dir={out}", f"data.workers={workers}", "data.cache=false"])
    loader, _, sampler = build_data(cfg, out, DistInfo(0, 1, 0, torch.device("cpu")))
    sampler.set_epoch(0)
    start, n = time.perf_counter(), 0
    for i, (low, _) in enumerate(loader):
        n += len(low)
        if i + 1 == batches:
            break
    return n / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=CONFIGS)
    p.add_argument("--steps", type=int, default=24)
    p.add_argument("--warmup", type=int, default=12, help="untimed steps (12: one epoch of the tiny configs)")
    p.add_argument("--workers", type=int, nargs="*", default=[0, 2], help="DataLoader workers for the data rate")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides for the timed runs, e.g. train.amp=bf16")
    args = p.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.2f}")
    print(f"{'config':24s} {'batch':>5s} {'steps/s':>8s} {'samples/s':>9s}  "
          + "  ".join(f"data w={w:<2d} samples/s" for w in args.workers))
    for config in args.configs:
        with tempfile.TemporaryDirectory() as tmp:
            rate, batch = train_rate(config, args.steps, args.warmup, Path(tmp) / "run", args.set)
            data = [data_rate(config, args.steps, w, Path(tmp) / f"data{w}") for w in args.workers]
        print(f"{Path(config).stem:24s} {batch:5d} {rate:8.2f} {rate * batch:9.1f}  "
              + "  ".join(f"{d:19.1f}" for d in data), flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
