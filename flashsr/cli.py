"""``flashsr`` command line: one sub-command per verb.

Each verb lives in a module exposing ``add_arguments(parser)`` and ``run(args) -> int``; modules are imported
only when their verb runs, so ``flashsr --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# verb -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("flashsr.demo", "end-to-end demo on built-in data (simulate, train a tiny model, evaluate, upsample)"),
    "project": ("flashsr.commands.project", "project a scan to a range image (.npy and .png)"),
    "prepare": ("flashsr.commands.prepare", "project a folder of scans into range-image .npy files (resumable)"),
    "split": ("flashsr.commands.split", "split a dataset by drive/sequence into train/val/test lists (seeded)"),
    "simulate": ("flashsr.simulate.cli", "write simulated LiDAR scans (KITTI layout) for any sensor"),
    "train": ("flashsr.train.cli", "train a model from a YAML config (CPU, GPU, torchrun DDP)"),
    "evaluate": ("flashsr.evaluate", "evaluate models on a dataset (paper metrics, both protocols)"),
    "study": ("flashsr.study", "train variants of a config over seeds, evaluate them, report mean +- std"),
    "upsample": ("flashsr.commands.upsample", "up-sample scans with a model (files or folders)"),
    "figure": ("flashsr.commands.figure", "draw a comparison figure of models on one scan (needs matplotlib)"),
    "export": ("flashsr.export", "export a model to ONNX or TorchScript and check parity"),
    "benchmark": ("flashsr.bench", "latency benchmark (eager, compiled, onnxruntime)"),
    "models": ("flashsr.commands.models", "list registered models with their parameter counts"),
    "sensors": ("flashsr.commands.sensors", "list built-in sensors"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flashsr", description="LiDAR super-resolution (FLASH, TULIP and baselines).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for verb, (_, help_text) in COMMANDS.items():
        sub.add_parser(verb, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] not in COMMANDS:
        args = parser.parse_args(argv)  # prints help / error for unknown verbs
        parser.print_help()
        return 0 if not argv else 2
    verb = argv[0]
    module = importlib.import_module(COMMANDS[verb][0])
    verb_parser = argparse.ArgumentParser(prog=f"flashsr {verb}", description=COMMANDS[verb][1])
    module.add_arguments(verb_parser)
    args = verb_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
