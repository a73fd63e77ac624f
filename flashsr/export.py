"""A model as ONNX or TorchScript, checked against PyTorch before it is written (``flashsr export``:
:mod:`flashsr.commands.export`).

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

import contextlib
import copy
import io
import math
import warnings
from typing import Iterator

import numpy as np
import torch
from torch import nn

from flashsr.errors import first_line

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


def check_input_size(model: nn.Module, height: int, width: int) -> None:
    """Raise ``ValueError`` unless a ``height x width`` input fits ``model`` (its own check, else one forward)."""
    if hasattr(model, "check_input_size"):
        model.check_input_size(height, width)
        return
    try:
        with torch.no_grad():
            model.eval()(example_input(1, height, width))
    except (ValueError, RuntimeError) as e:
        raise ValueError(f"input {height}x{width} does not fit this model ({first_line(e)})") from None
