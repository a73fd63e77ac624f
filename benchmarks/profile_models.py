"""Where the time of a forward pass goes, per model and mode: window attention, the MLPs, FLASH's MSF skips and
frequency branch, patch merging / expanding, norms, the window gather (layout copies) and the rest.

Method: the forward methods of the building blocks (``flashsr.models.layers`` / ``flash``) are wrapped with
wall-clock timers that add up per part, over ``--runs`` passes after a warm-up (batch 1, 16 x 1024 input,
``--threads`` threads, inference mode). The parts are disjoint: "window gather" is ``WindowAttention.forward_map`` minus
the attention inside it (the index_select partition / reverse of the windows), "other" is
the pass minus every part (embedding, heads, residual adds, the interpolation base of residual models, Python).
Timers cost a few microseconds per call, which shows in "other".

    .venv/bin/python benchmarks/profile_models.py --models flash tulip flash_small --modes eager bf16
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Callable, Iterator

import torch
from torch import nn

from flashsr.bench import keep_freed_memory, model_recipe
from flashsr.export import example_input
from flashsr.flops import quantize_linear
from flashsr.models import create_model
from flashsr.models import flash as flash_mod
from flashsr.models import layers

PARTS: list[tuple[str, type, str]] = [  # (part, class, method) timed inclusively
    ("window attention", layers.WindowAttention, "attend"),
    ("frequency branch (FFT)", flash_mod.FrequencyAwareAttention, "frequency_branch"),
    ("forward_map", layers.WindowAttention, "forward_map"),  # FLASH's frequency branch runs outside it
    ("MLP", layers.Mlp, "forward"),
    ("MSF skips (convs, CBAM)", flash_mod.MultiScaleFusion, "forward"),
    ("patch merging", layers.PatchMerging, "forward"),
    ("patch expanding", layers.PatchExpanding, "forward"),  # FLASH
    ("patch expanding", layers.PatchUnmerging, "forward"),  # TULIP
    ("norms", nn.LayerNorm, "forward"),
]


@contextmanager
def timed_parts(totals: dict[str, float]) -> Iterator[None]:
    """Wrap every part's method so that its wall time adds up in ``totals`` (restored on exit)."""
    saved = []
    for part, cls, name in PARTS:
        original = cls.__dict__.get(name)
        if original is None:
            continue

        def wrapper(*args, __f=original, __part=part, **kwargs):
            t = time.perf_counter()
            try:
                return __f(*args, **kwargs)
            finally:
                totals[__part] += time.perf_counter() - t

        saved.append((cls, name, original))
        setattr(cls, name, wrapper)
    try:
        yield
    finally:
        for cls, name, original in saved:
            setattr(cls, name, original)


def call_for(model: nn.Module, mode: str, x: torch.Tensor) -> Callable[[], torch.Tensor]:
    if mode == "bf16":
        def call() -> torch.Tensor:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return model(x)
        return call
    if mode == "int8":
        quantised = quantize_linear(model)
        return lambda: quantised(x)
    return lambda: model(x)


def profile(name: str, mode: str, runs: int) -> tuple[float, dict[str, float]]:
    """``(ms per pass, {part: ms per pass})``."""
    arch, kwargs = model_recipe(name)
    model = create_model(arch, **kwargs).eval()
    call = call_for(model, mode, example_input(1, 16, 1024))
    with torch.inference_mode():
        call()
        call()
        totals: dict[str, float] = defaultdict(float)
        with timed_parts(totals):
            t = time.perf_counter()
            for _ in range(runs):
                call()
            total = time.perf_counter() - t
    parts = {k: 1e3 * v / runs for k, v in totals.items()}
    fmap = parts.pop("forward_map", 0.0)
    parts["window gather (layout copies)"] = fmap - parts.get("window attention", 0.0)
    parts["other"] = 1e3 * total / runs - sum(parts.values())
    return 1e3 * total / runs, parts


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["flash", "tulip", "flash_small"])
    p.add_argument("--modes", nargs="+", default=["eager", "bf16"], choices=["eager", "bf16", "int8"])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    names = ["window attention", "MLP", "MSF skips (convs, CBAM)", "frequency branch (FFT)", "patch merging",
             "patch expanding", "norms", "window gather (layout copies)", "other"]
    print(f"batch 1, 16 x 1024, {args.threads} threads, {args.runs} passes; ms per pass (share)")
    print("| model | mode | total ms | " + " | ".join(names) + " |\n|---|---|---|" + "---|" * len(names))
    for name in args.models:
        for mode in args.modes:
            total, parts = profile(name, mode, args.runs)
            cells = [f"{parts.get(k, 0.0):.1f} ({100 * parts.get(k, 0.0) / total:.0f}%)" for k in names]
            print(f"| {name} | {mode} | {total:.1f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
