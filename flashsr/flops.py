"""Floating-point work of a model and this machine's matrix-product peak, for the efficiency columns of
``flashsr benchmark``; and the int8 kernel both time (:func:`quantize_linear`, the benchmark's ``int8`` mode).

What counts: the multiply-adds (2 FLOPs each) of matrix products (``mm``, ``bmm``, ``addmm``, ``baddbmm``, and
``matmul``/``linear`` as they dispatch to them), convolutions and transposed convolutions, and fused attention, as
``torch.utils.flop_counter.FlopCounterMode`` counts them on one run of the call. Element-wise work (norms,
softmax, activations, adds, copies) is not counted: it is a few percent of the arithmetic of these models and is
bound by memory, not by the matrix units, so it belongs in the time but not in the FLOP rate. FLASH's frequency
branch is a matrix product (a DFT matrix), so it is counted.

The peak is what this process reaches on a large square matrix product of the same dtype, on the threads torch
uses now: the fraction ``achieved / peak`` says how much of the hardware a model uses, with no number from a
datasheet.
"""
from __future__ import annotations

import time
from typing import Any, Callable

import torch
from torch.utils.flop_counter import FlopCounterMode


def count_flops(call: Callable[[], Any]) -> int:
    """FLOPs of one run of ``call()`` (see the module docstring for what is counted). Runs it once."""
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        call()
    return int(counter.get_total_flops())


def model_flops(model: torch.nn.Module, x: torch.Tensor) -> int:
    """FLOPs of one forward pass ``model(x)``."""
    return count_flops(lambda: model(x))


def quantize_linear(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of ``model`` with every ``nn.Linear`` dynamically quantised to int8 (weights per tensor, activations
    per call; fbgemm/onednn kernels on CPU); convolutions, norms, attention products and the FFT stay float32."""
    import copy
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.ao's eager quantisation warns that it moves to torchao
        return torch.ao.quantization.quantize_dynamic(copy.deepcopy(model).cpu(), {torch.nn.Linear},
                                                      dtype=torch.qint8)


def matmul_peak_gflops(dtype: torch.dtype = torch.float32, *, n: int = 4096, repeats: int = 5,
                       device: "str | torch.device" = "cpu") -> float:
    """GFLOP/s of the fastest of ``repeats`` ``(n, n) @ (n, n)`` products in ``dtype`` (after one warm-up).

    ``torch.int8`` times the kernel the benchmark's ``int8`` mode uses: a dynamically quantised ``nn.Linear``
    (int8 weights, activations quantised per call, int32 accumulation) on an ``(n, n)`` input; other dtypes ``@``.
    """
    device = torch.device(device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=gen)
    if dtype == torch.int8:
        layer = torch.nn.Linear(n, n, bias=False)
        with torch.no_grad():
            layer.weight.copy_(torch.randn(n, n, generator=gen))
        product = quantize_linear(layer)
        b = None
    else:
        a, b = a.to(device, dtype), torch.randn(n, n, generator=gen).to(device, dtype)
        product = torch.matmul
    best = float("inf")
    with torch.inference_mode():
        for i in range(repeats + 1):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            product(a) if b is None else product(a, b)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if i:  # the first product is the warm-up
                best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best / 1e9
