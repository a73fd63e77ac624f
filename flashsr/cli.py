"""``flashsr`` command line: one sub-command per verb.

Each verb lives in a module exposing ``add_arguments(parser)`` and ``run(args) -> int``; modules are imported
only when their verb runs, so ``flashsr --help`` stays fast. Verbs report mistakes by raising the types of
:mod:`flashsr.errors`; :func:`main` turns every exception into one line ``error: ...`` on stderr and its exit code
(2 refused before work, 1 failed work, 130 Ctrl-C), with the traceback only under ``--debug`` or
``FLASHSR_DEBUG=1``.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from typing import NoReturn

from flashsr.errors import UsageError, error_line, exit_code

# verb -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("flashsr.commands.demo", "end-to-end demo on built-in data (simulate, train a tiny model, evaluate, upsample)"),
    "project": ("flashsr.commands.project", "project a scan to a range image (.npy and .png)"),
    "prepare": ("flashsr.commands.prepare", "project a folder of scans into range-image .npy files (resumable)"),
    "split": ("flashsr.commands.split", "split a dataset by drive/sequence into train/val/test lists (seeded)"),
    "simulate": ("flashsr.simulate.cli", "write simulated LiDAR scans (KITTI layout) for any sensor"),
    "train": ("flashsr.commands.train", "train a model from a YAML config (CPU, GPU, torchrun DDP)"),
    "evaluate": ("flashsr.commands.evaluate", "evaluate models on a dataset (paper metrics, both protocols)"),
    "study": ("flashsr.commands.study", "train variants of a config over seeds, evaluate them, report mean +- std"),
    "upsample": ("flashsr.commands.upsample", "up-sample scans with a model (files or folders)"),
    "stream": ("flashsr.commands.stream", "up-sample a live LiDAR (UDP) or a pcap replay; publish to Foxglove/MCAP"),
    "figure": ("flashsr.commands.figure", "draw a comparison figure of models on one scan (needs matplotlib)"),
    "export": ("flashsr.commands.export", "export a model to ONNX or TorchScript and check parity"),
    "benchmark": ("flashsr.commands.benchmark", "latency benchmark (eager, compiled, onnxruntime)"),
    "models": ("flashsr.commands.models", "list registered models with their parameter counts"),
    "sensors": ("flashsr.commands.sensors", "list built-in sensors"),
}


class Parser(argparse.ArgumentParser):
    """An argument parser whose mistakes (unknown option, bad value, missing argument) are a :class:`UsageError`:
    one line and exit 2, like every other refusal, instead of argparse's usage block."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="flashsr", description="LiDAR super-resolution (FLASH, TULIP and baselines).")
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an error too (or set FLASHSR_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for verb, (_, help_text) in COMMANDS.items():
        sub.add_parser(verb, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``flashsr [--debug] VERB ...`` (``argv`` without the program name); returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = argv[:1] == ["--debug"] or os.environ.get("FLASHSR_DEBUG") == "1"
    try:
        return dispatch(argv[1:] if argv[:1] == ["--debug"] else argv)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - every error ends as one line and its exit code
        if debug:
            traceback.print_exc()
        print(f"error: {error_line(e)}", file=sys.stderr)
        return exit_code(e)


def dispatch(argv: list[str]) -> int:
    """Parse and run one verb; errors propagate (the demo chains verbs through this)."""
    parser = build_parser()
    if not argv or argv[0] not in COMMANDS:
        args = parser.parse_args(argv)  # prints help / error for unknown verbs
        parser.print_help()
        return 0 if not argv else 2
    verb = argv[0]
    module = importlib.import_module(COMMANDS[verb][0])
    verb_parser = Parser(prog=f"flashsr {verb}", description=COMMANDS[verb][1])
    module.add_arguments(verb_parser)
    args = verb_parser.parse_intermixed_args(argv[1:])  # options and positionals in any order
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
