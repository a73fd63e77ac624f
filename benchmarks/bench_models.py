"""Parameters, FLOPs and CPU latency of the models (default: TULIP, FLASH and their tiny configs), with MC dropout.

Latency: batch 1, eval, ``torch.inference_mode``, ``torch.set_num_threads(threads)``; every model is warmed up, then
the models are run interleaved (one forward each per round) so that background load hits all of them alike; the
median over rounds is reported. FLOPs: matmul/conv/attention FLOPs of one forward from
``torch.utils.flop_counter.FlopCounterMode`` (2 per multiply-add). With ``--mc-samples N`` (default 20) every model
also gets a row ``<model>+MC(N)``: :func:`flashsr.models.mc_dropout.mc_predict` with N passes in batches of
``--mc-batch`` on the model built with ``dropout=0.1`` (same weights), and its cost in plain passes
(``MC(N)/plain``). The MC rows are timed after the plain rows, interleaved among themselves: run among them, a
plain pass ran 25-35% slower here (their ~300 MB of activations evict its caches), which would flatter the ratio.

``--malloc keep`` tells glibc to keep freed memory (``mallopt`` M_MMAP_THRESHOLD / M_TRIM_THRESHOLD) instead of
returning it to the OS after every frame: on this VM each returned page costs a page fault when it is touched
again, ~10-40 ms per FLASH/TULIP frame. ``--malloc default`` measures the untouched process.

    .venv/bin/python benchmarks/bench_models.py                      # full + tiny, 16x1024
    .venv/bin/python benchmarks/bench_models.py --models tulip flash --rounds 15 --malloc keep
    .venv/bin/python benchmarks/bench_models.py --mc-samples 0                 # no MC rows
"""
from __future__ import annotations

import argparse
import shlex
import statistics
import sys
import time
from typing import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from flashsr.bench import keep_freed_memory
from flashsr.models import create_model
from flashsr.models.mc_dropout import mc_predict


def count_flops(model: torch.nn.Module, x: torch.Tensor) -> int:
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(x)
    return counter.get_total_flops()


def latencies(calls: dict[str, Callable[[], object]], rounds: int, warmup: int) -> dict[str, list[float]]:
    """Seconds per call for each entry, entries interleaved round by round."""
    times: dict[str, list[float]] = {name: [] for name in calls}
    with torch.inference_mode():
        for call in calls.values():
            for _ in range(warmup):
                call()
        for _ in range(rounds):
            for name, call in calls.items():
                t0 = time.perf_counter()
                call()
                times[name].append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["tulip", "flash", "tulip_tiny", "flash_tiny"])
    p.add_argument("--size", default="16x1024", help="input rows x columns")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=9, help="timed forwards per model (>= 7)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--malloc", choices=["keep", "default"], default="keep")
    p.add_argument("--fft-backend", choices=["torch", "matmul"], default="torch", help="for the flash* models")
    p.add_argument("--mc-samples", type=int, default=20, help="MC-dropout passes of the +MC rows (0: no MC rows)")
    p.add_argument("--mc-batch", type=int, default=8, help="MC-dropout passes per forward")
    args = p.parse_args(argv)

    malloc = "keep" if args.malloc == "keep" and keep_freed_memory() else "default"
    torch.set_num_threads(args.threads)
    rows, cols = (int(v) for v in args.size.lower().split("x"))
    x = torch.randn(1, 1, rows, cols)

    def build(name: str, **kw) -> torch.nn.Module:
        return create_model(name, **({"fft_backend": args.fft_backend} if name.startswith("flash") else {}), **kw)

    models = {name: build(name).eval() for name in args.models}
    flops = {name: count_flops(m, x) for name, m in models.items()}
    times = latencies({name: (lambda m=m: m(x)) for name, m in models.items()}, args.rounds, args.warmup)
    mc = {name: f"{name}+MC({args.mc_samples})" for name in models} if args.mc_samples > 0 else {}
    mc_calls: dict[str, Callable[[], object]] = {}
    for name, label in mc.items():
        sampled = build(name, dropout=0.1)
        sampled.load_state_dict(models[name].state_dict())
        mc_calls[label] = lambda m=sampled.eval(): mc_predict(m, x, samples=args.mc_samples, batch=args.mc_batch)
    times.update(latencies(mc_calls, args.rounds, args.warmup))

    print(f"input 1x1x{rows}x{cols}, {args.threads} threads, {args.rounds} rounds interleaved, malloc={malloc}, "
          f"torch {torch.__version__}")
    w = max(14, *(len(label) + 2 for label in times))
    print(f"{'model':<{w}}{'params':>12}{'GFLOP':>9}{'median ms':>11}{'min ms':>9}{'GFLOP/s':>9}")
    for name in models:
        med, best = statistics.median(times[name]), min(times[name])
        n = sum(q.numel() for q in models[name].parameters())
        print(f"{name:<{w}}{n:>12,}{flops[name] / 1e9:>9.2f}{med * 1e3:>11.1f}{best * 1e3:>9.1f}"
              f"{flops[name] / 1e9 / med:>9.0f}")
    for name, label in mc.items():
        med = statistics.median(times[label])
        print(f"{label:<{w}}{'':>12}{'':>9}{med * 1e3:>11.1f}{min(times[label]) * 1e3:>9.1f}"
              f"  = {med / statistics.median(times[name]):.2f} plain passes (MC/plain)")
    if "tulip" in times and "flash" in times:
        print(f"FLASH/TULIP median ratio: {statistics.median(times['flash']) / statistics.median(times['tulip']):.3f}")
    print("rerun:", shlex.join([".venv/bin/python", "benchmarks/bench_models.py", *(argv or sys.argv[1:])]))


if __name__ == "__main__":
    main()
