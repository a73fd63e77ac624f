"""What reduced precision does to the scores of trained models: float32, bfloat16 autocast (the CPU's AMX /
AVX-512 bf16 units), int8 (``nn.Linear`` layers dynamically quantised, :func:`flashsr.flops.quantize_linear`)
and ``torch.compile`` (float32, fused kernels: :meth:`flashsr.infer.Upsampler.compile`), each on the 7 real KITTI
scans (TULIP protocol, with the per-pixel surface classes), same weights.

A mode may become a model's default only where no metric gets worse by more than the seed-to-seed spread of the
models (``benchmarks/README.md``, tiny-scale study: about 0.005-0.01 in IoU); this script measures the change,
the verdict is in ``benchmarks/README.md`` ("Reduced precision").

    .venv/bin/python benchmarks/score_precision.py tulip_tiny flash_small [--data DIR --sensor S]
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch

from flashsr.flops import quantize_linear
from flashsr.data import find_scans, real_data_root
from flashsr.evaluate import scan_frames, score
from flashsr.infer import Upsampler
from flashsr.metrics import DEFAULT_BINS, aggregate
from flashsr.sensors import get_sensor
from flashsr.surface import SurfaceStats

HEAD = ("mae", "cd", "iou", "f1")
MODES = ("fp32", "bf16", "int8", "compile")


def upsampler(model: str, mode: str, sensor) -> Upsampler:
    up = Upsampler.load(model, amp=mode == "bf16", sensor=sensor)
    if mode == "int8":
        up.model = quantize_linear(up.model)
    return up.compile() if mode == "compile" else up


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--data", type=Path, default=real_data_root() / "kitti-hdl64")
    p.add_argument("--sensor", default=None, help="default: the models' own")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print("$ " + shlex.join([sys.executable, *sys.argv]))
    files = find_scans(args.data)
    print(f"| model | mode | {' | '.join(HEAD)} | smooth median m | edge mean m |\n|---|---|"
          + "---|" * (len(HEAD) + 2))
    for model in args.models:
        sensor = get_sensor(args.sensor) if args.sensor else Upsampler.load(model).sensor
        ups = {mode: upsampler(model, mode, sensor) for mode in MODES}
        surface: dict[str, SurfaceStats] = {}
        rows = score(ups, scan_frames(files, args.data, sensor), sensor, ("tulip",), device="cpu", mc_samples=0,
                     voxel_size=0.1, bins=DEFAULT_BINS, surface=surface, total=len(files))
        for mode in MODES:
            mean = aggregate(m for name, _, _, m in rows if name == mode)["mean"]
            surf = surface[mode].result()
            print(f"| {model} | {mode} | " + " | ".join(f"{mean[k]:.4f}" for k in HEAD)
                  + f" | {surf['smooth']['median_abs_m']:.4f} | {surf['edge']['mean_abs_m']:.4f} |")


if __name__ == "__main__":
    main()
