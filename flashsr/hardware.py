"""What this machine has: the devices a ``--device`` may name (:func:`parse_device`), how long a call takes on one
(:func:`time_call`), and the CPU's instruction-set flags that decide whether reduced precision is native (AMX
tiles, AVX-512 bf16, VNNI) or emulated, slower than float32."""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    import torch

#: CPU features that decide which reduced-precision mode can be fast: AMX tiles (bf16, int8), AVX-512 bf16 and
#: VNNI (int8 dot products); without them bf16 autocast and int8 run emulated, slower than float32.
FAST_PRECISION_FLAGS = ("amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni", "avx_vnni", "avx512f", "avx2")
#: The flags under which bf16 matrix products run natively.
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_features(cpuinfo: "str | Path" = "/proc/cpuinfo") -> list[str]:
    """Which of :data:`FAST_PRECISION_FLAGS` this CPU has (``/proc/cpuinfo`` flags; empty where unknown)."""
    try:
        flags = next(line.split(":", 1)[1].split() for line in Path(cpuinfo).read_text().splitlines()
                     if line.startswith("flags"))
    except (OSError, StopIteration):
        return []
    return [f for f in FAST_PRECISION_FLAGS if f in flags]


def native_bf16(features: "list[str] | None" = None) -> bool:
    """Whether bf16 runs natively on this CPU (AMX or AVX-512 bf16), from ``features`` (default: this CPU's)."""
    return any(f in NATIVE_BF16_FLAGS for f in (cpu_features() if features is None else features))


def parse_device(device: str) -> "torch.device":
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a device that exists here; ``ValueError`` naming the problem."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"unknown device {device!r}; use cpu, cuda or cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {device!r}; use cpu, cuda or cuda:N")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    return dev


def time_call(call: Callable[[], Any], device: torch.device, torch_mode: bool) -> float:
    """Wall time of one ``call`` in seconds (CUDA events for PyTorch calls on CUDA; ``torch_mode`` False: a call
    outside PyTorch, e.g. onnxruntime's, timed with ``perf_counter`` after a synchronise)."""
    import torch

    if device.type == "cuda" and torch_mode:
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        call()
        end.record()
        end.synchronize()
        return start.elapsed_time(end) / 1000.0
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    call()
    return time.perf_counter() - t0
