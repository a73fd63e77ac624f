"""``flashsr benchmark``: latency of models and run modes (:mod:`flashsr.bench`, which documents the method)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from flashsr.bench import MODES, benchmark, format_report
from flashsr.commands._errors import check_out_file
from flashsr.errors import UsageError, WorkError
from flashsr.io import write_text_atomic


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--models", default="flash,tulip",
                   help="comma-separated registry names, shipped model names or .safetensors checkpoints")
    p.add_argument("--modes", default="eager,onnx", help=f"comma-separated, from {','.join(MODES)}")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--batch", type=int, default=1, help="frames per call")
    p.add_argument("--height", type=int, default=16, help="input rows")
    p.add_argument("--width", type=int, default=1024, help="input columns")
    p.add_argument("--repeats", type=int, default=20, help="timed rounds (each times every row once)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls per row first")
    p.add_argument("--mc-samples", type=int, default=20, help="MC-dropout passes for the +MC rows (0: no MC rows)")
    p.add_argument("--mc-batch", type=int, default=8, help="MC passes per forward")
    p.add_argument("--mc-dropout", type=float, default=0.1, help="dropout rate of the models in the +MC rows")
    p.add_argument("--threads", type=int, default=None, help="torch and onnxruntime intra-op threads")
    p.add_argument("--malloc", choices=["keep", "default"], default="keep",
                   help="CPU: keep freed heap memory (glibc mallopt; see keep_freed_memory) or leave glibc's default")
    p.add_argument("--peak-size", type=int, default=4096, metavar="N",
                   help="side of the square matrix product that measures this machine's peak GFLOP/s")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON")


def run(args: argparse.Namespace) -> int:
    modes = [m for m in args.modes.split(",") if m]
    if args.json:
        check_out_file("--json", Path(args.json))
    try:
        result = benchmark([m for m in args.models.split(",") if m], modes, device=args.device,
                           batch=args.batch, height=args.height, width=args.width, repeats=args.repeats,
                           warmup=args.warmup, mc_samples=args.mc_samples, mc_batch=args.mc_batch,
                           mc_dropout=args.mc_dropout, threads=args.threads, malloc=args.malloc,
                           peak_size=args.peak_size)
    except ValueError as e:  # benchmark() checks every argument before it times anything
        raise UsageError(str(e)) from None
    print(format_report(result["results"], modes, result["machine"]))
    print(f"malloc: {result['config']['malloc']}")
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    failed = [s for s in result["results"] if s.get("error")]
    for s in failed:
        print(f"failed: {s['label']} [{s['mode']}]: {s['error']}")
    if failed:
        raise WorkError(f"{len(failed)} of {len(result['results'])} benchmark row(s) failed (listed above)")
    return 0
