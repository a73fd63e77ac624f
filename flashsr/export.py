"""``flashsr export``: a model as ONNX or TorchScript, checked against PyTorch before it is written.

Decisions:

- Input ``input`` ``(batch, 1, height, width)`` network-space ``log1p(r/80)`` (``r/100`` for a checkpoint trained
  with ``data.encoding: linear``; its metadata says which), output ``output`` ``(batch, 1, factor*height, width)``;
  the batch axis is dynamic, height and width are fixed at export.
- ONNX uses the TorchScript-based exporter (``dynamo=False``, opset 17): on torch 2.13 the ``dynamo=True``
  exporter fails on the Swin models (TULIP: its SDPA decomposition emits an invalid ``view``; FLASH: the batch
  axis comes out static). The example input has batch 2, so that no shape is traced as the constant 1 (a batch-1
  trace would bake ``B == 1`` into the window-mask broadcast and fail at batch 2).
- FLASH's frequency branch is exported with the matmul DFT back-end (``fft_backend="matmul"`` on every module
  that has that attribute, on a copy of the model): real matmuls export to any opset and run faster in
  onnxruntime than its DFT op (SPEC 7). Parity is checked against the *original* model (torch FFT), so the
  check covers the back-end swap as well.
- Parity: the exported file is run on seeded random inputs of batch 1 and 2 (onnxruntime, CPU; or
  ``torch.jit.load``) and compared with PyTorch eager; the file is written (atomically) only if the max abs diff
  is below ``tol`` (1e-4).
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import io
import math
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch import nn

from flashsr.errors import UsageError, WorkError
from flashsr.io import atomic_write

FORMATS = {"onnx": ".onnx", "torchscript": ".pt"}


def export_ready(model: nn.Module) -> nn.Module:
    """An eval-mode CPU copy of ``model`` with FLASH's FFT switched to the exportable matmul back-end."""
    model = copy.deepcopy(model).eval().cpu()
    for module in model.modules():
        if hasattr(module, "fft_backend"):
            module.fft_backend = "matmul"
    return model


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence tracer shape warnings and the TorchScript/legacy-exporter deprecation notices (parity is checked)."""
    with warnings.catch_warnings():
        for category in (torch.jit.TracerWarning, DeprecationWarning, FutureWarning):
            warnings.simplefilter("ignore", category)
        yield


def example_input(batch: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    """Seeded ``(batch, 1, height, width)`` network-space input, ranges uniform in 0-80 m."""
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 1, height, width, generator=gen) * math.log1p(1.0)


def to_onnx(model: nn.Module, height: int = 16, width: int = 1024, *, trace_batch: int = 2) -> bytes:
    """Serialized ONNX model (opset 17) with a dynamic batch axis (see module docstring); traced at
    ``trace_batch`` (the benchmark traces at the batch it runs, which needs no dynamic shapes)."""
    buf = io.BytesIO()
    with torch.no_grad(), _quiet():
        torch.onnx.export(export_ready(model), (example_input(trace_batch, height, width),), buf, dynamo=False,
                          opset_version=17, input_names=["input"], output_names=["output"],
                          dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}})
    return buf.getvalue()


def to_torchscript(model: nn.Module, height: int = 16, width: int = 1024) -> bytes:
    """Serialized ``torch.jit.trace`` of ``model`` (traced at batch 2; any batch runs)."""
    buf = io.BytesIO()
    with torch.no_grad(), _quiet():
        torch.jit.save(torch.jit.trace(export_ready(model), example_input(2, height, width), check_trace=False), buf)
    return buf.getvalue()


def ort_session(data: bytes, *, threads: int | None = None, device: str = "cpu"):
    """onnxruntime session for serialized ``data``; ``device="cuda"`` uses the CUDA provider when installed."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    providers = ["CPUExecutionProvider"]
    if device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    return ort.InferenceSession(data, sess_options=opts, providers=providers)


def parity(model: nn.Module, data: bytes, fmt: str, height: int, width: int,
           batches: tuple[int, ...] = (1, 2)) -> dict[int, float]:
    """Max abs difference (network space) between ``model`` and the exported ``data`` per batch size."""
    model = model.eval()
    if fmt == "onnx":
        session = ort_session(data)
        run = lambda x: session.run(None, {"input": x.numpy()})[0]  # noqa: E731
    else:
        with _quiet():
            loaded = torch.jit.load(io.BytesIO(data))
        run = lambda x: loaded(x).numpy()  # noqa: E731
    diffs = {}
    with torch.no_grad():
        for b in batches:
            x = example_input(b, height, width, seed=b)
            diffs[b] = float(np.abs(run(x) - model(x).numpy()).max())
    return diffs


def export(model: nn.Module, fmt: str, height: int = 16, width: int = 1024) -> bytes:
    """Serialized ``model`` in ``fmt`` (``"onnx"`` or ``"torchscript"``)."""
    if fmt == "onnx":
        return to_onnx(model, height, width)
    if fmt == "torchscript":
        return to_torchscript(model, height, width)
    raise ValueError(f"format must be one of {sorted(FORMATS)}, got {fmt!r}")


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


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (symlinks resolved; hard links by inode); False if ``b`` is absent."""
    try:
        return a.resolve() == b.resolve() or (b.exists() and a.exists() and a.samefile(b))
    except OSError:
        return False


def check_input_size(model: nn.Module, height: int, width: int) -> None:
    """Raise ``ValueError`` unless a ``height x width`` input fits ``model`` (its own check, else one forward)."""
    if hasattr(model, "check_input_size"):
        model.check_input_size(height, width)
        return
    try:
        with torch.no_grad():
            model.eval()(example_input(1, height, width))
    except (ValueError, RuntimeError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"input {height}x{width} does not fit this model ({reason})") from None


def run(args: argparse.Namespace) -> int:
    from flashsr.commands._errors import check_out_file, first_line, load_upsampler

    if args.height < 1 or args.width < 1:
        raise UsageError(f"--height and --width must be >= 1, got {args.height}x{args.width}")
    if not args.tol > 0:
        raise UsageError(f"--tol must be > 0, got {args.tol:g}")
    out = Path(args.out or Path(args.model).stem + FORMATS[args.format])
    # --overwrite replaces an earlier export, never an input (the checkpoint, through a symlink or a hard link)
    for src in _input_files(args.model):
        if same_file(src, out):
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
