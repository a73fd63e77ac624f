"""``flashsr train --config configs/NAME.yaml [key=value ...] [--resume]`` (also under ``torchrun``)."""
from __future__ import annotations

import argparse

from flashsr.train.config import load_config
from flashsr.train.loop import train


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="YAML config file, or the name of a shipped config (flash_tiny_sim, flash_small_res_sim, ...; "
                        "they live in flashsr/configs/)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted overrides parsed as YAML, e.g. train.epochs=3 data.root=/data/kitti")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in train.out_dir from its last checkpoint (same config)")
    p.epilog = "Multi-GPU: torchrun --nproc_per_node=N -m flashsr.cli train --config ... (data.batch_size is per GPU)."


def run(args: argparse.Namespace) -> int:
    """Train; a bad config (``ConfigError``) exits 2, a failed run (``TrainingError``) 1 (``flashsr.cli.main``)."""
    summary = train(load_config(args.config, args.overrides), resume=args.resume)
    best = summary["best_mae"]
    print(f"done: {summary['epoch']} epochs, {summary['step']} steps, best val MAE "
          f"{best:.4f} m, weights in {summary['out_dir']}" if best < float("inf") else
          f"done: {summary['epoch']} epochs, {summary['step']} steps (no validation), weights in {summary['out_dir']}")
    return 0
