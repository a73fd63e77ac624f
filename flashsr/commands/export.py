"""``flashsr export``: a model as ONNX or TorchScript, checked against PyTorch before it is written (decisions in
:mod:`flashsr.export`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from flashsr.commands._errors import check_out_file, load_upsampler
from flashsr.errors import UsageError, WorkError, first_line
from flashsr.export import FORMATS, check_input_size, export, parity
from flashsr.io import atomic_write, same_path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="checkpoint (.safetensors, official .pth) or registry model name")
    p.add_argument("--format", choices=sorted(FORMATS), default="onnx")
    p.add_argument("--out", default=None, help="output file (default: <model>.onnx / <model>.pt here)")
    p.add_argument("--height", type=int, default=16, help="input rows (low-res beams)")
    p.add_argument("--width", type=int, default=1024, help="input columns")
    p.add_argument("--tol", type=float, default=1e-4, help="max abs diff allowed against PyTorch")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")


def _input_files(spec: str) -> list[Path]:
    """The file(s) ``--model spec`` reads: the checkpoint itself, or the shipped weights of a model name."""
    if Path(spec).is_file():
        return [Path(spec)]
    from flashsr.models.pretrained import shipped_models, weights_path

    try:
        return [weights_path(spec)] if spec in shipped_models() else []
    except (KeyError, ValueError, OSError):
        return []


def run(args: argparse.Namespace) -> int:
    if args.height < 1 or args.width < 1:
        raise UsageError(f"--height and --width must be >= 1, got {args.height}x{args.width}")
    if not args.tol > 0:
        raise UsageError(f"--tol must be > 0, got {args.tol:g}")
    out = Path(args.out or Path(args.model).stem + FORMATS[args.format])
    # --overwrite replaces an earlier export, never an input (the checkpoint, through a symlink or a hard link)
    for src in _input_files(args.model):
        if same_path(src, out):
            raise UsageError(f"--out {out} is the input model {src}; choose another output file")
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory; give a file name, e.g. "
                         f"{out / (Path(args.model).stem + FORMATS[args.format])}")
    check_out_file("--out", out, args.overwrite)
    model = load_upsampler(args.model).model
    try:
        check_input_size(model, args.height, args.width)
    except ValueError as e:
        raise UsageError(f"--height {args.height} --width {args.width}: {first_line(e)}") from None
    try:
        data = export(model, args.format, args.height, args.width)
    except Exception as e:  # noqa: BLE001 - a model that does not trace/export is a failure of the work, not usage
        raise WorkError(f"{args.format} export failed: {type(e).__name__}: {first_line(e)}; not written") from None
    try:
        diffs = parity(model, data, args.format, args.height, args.width)
    except Exception as e:  # noqa: BLE001 - an exported file that cannot run at some batch size is a failed check
        raise WorkError(f"the exported model fails to run: {type(e).__name__}: {first_line(e)}; not written") \
            from None
    worst = max(diffs.values())
    print(f"{args.format} parity vs PyTorch: "
          + ", ".join(f"batch {b}: max abs diff {d:.3g}" for b, d in diffs.items()))
    if not worst < args.tol:
        raise WorkError(f"max abs diff {worst:.3g} >= {args.tol:g}; not written")
    try:
        with atomic_write(out, overwrite=args.overwrite) as f:
            f.write(data)
    except OSError as e:
        raise WorkError(f"{out}: cannot write ({e.strerror or e}); not written") from None
    print(f"{out}: {len(data) / 1e6:.1f} MB")
    return 0
