"""Latency of models and run modes, interleaved in one process (SPEC 5, Table III; the verb ``flashsr benchmark``:
:mod:`flashsr.commands.benchmark`).

Method:

- Every (model, mode) pair is a *row*; modes: ``eager`` (PyTorch), ``compile`` (``torch.compile``), ``onnx``
  (onnxruntime on the exported model, :mod:`flashsr.export`), ``graphs`` (CUDA only: ``torch.compile`` with
  ``mode="reduce-overhead"``, which replays CUDA graphs of the fixed input shape), ``bf16`` (eager under bfloat16
  autocast), ``int8``
  (the ``nn.Linear`` layers dynamically quantised to int8, :func:`quantize_linear`; the rest float32). With
  ``mc_samples > 0`` every learned model also gets a row ``<model>+MC(N)``: eager
  :func:`~flashsr.models.mc_dropout.mc_predict` with ``N`` passes, ``mc_batch`` per forward, on a copy of the
  model built with ``dropout=mc_dropout`` (0.1 by default; the official configs have no active dropout and MC
  dropout needs one, SPEC 6; the rate does not change the cost).
- Input: seeded ``(batch, 1, height, width)`` network-space images. All PyTorch calls run under
  ``torch.inference_mode()`` on models in ``eval()``.
- Each row is warmed up (``warmup`` calls; the first compiled call compiles), its peak memory is measured in one
  extra call (a ``compile``/``graphs`` row must have compiled a graph by then, counted by ``torch._dynamo``, or
  it failed: ``torch.compile`` falls back to eager without a word when its errors are suppressed), then ``repeats`` rounds time every row once per round (round-robin, starting row rotated each round)
  so that machine noise hits all rows alike.
- Timing: ``time.perf_counter`` on CPU; on CUDA, CUDA events around the call and a synchronise (onnxruntime calls
  are synchronous and timed with ``perf_counter`` after a synchronise).
- Peak memory: CUDA ``torch.cuda.max_memory_allocated`` above the allocation before the call; CPU the peak
  resident set during the call above the resident set before it, after freed heap memory is returned to the OS
  (glibc ``malloc_trim``; Linux: ``VmHWM`` after resetting it through ``/proc/self/clear_refs``; elsewhere the
  ``ru_maxrss`` increase, which misses peaks below earlier ones). onnxruntime keeps its own memory arena, so its
  peak is taken on the row's first call (the arena grows then), PyTorch rows after the warm-up.
- Reported per row: latency per call (median, p90), time per frame (median / batch), FPS (1 / median latency:
  calls per second, i.e. frames/s of a stream processed one frame per call at batch 1) and throughput (batch /
  median latency, frames/s at this batch), peak memory (MB), parameters.
- Efficiency: the FLOPs of one call (:mod:`flashsr.flops`; counted on the eager call of the row, MC rows
  included, since compiled, onnxruntime and quantised kernels do the same products), the achieved GFLOP/s
  (FLOPs / median latency) and its fraction of this machine's peak, measured in the same run on a large matrix
  product of the row's dtype (float32 for eager/compile/onnx, bfloat16 for bf16, int8 for int8).
"""
from __future__ import annotations

import ctypes
import platform
import resource
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from flashsr.export import example_input, ort_session, to_onnx
from flashsr.flops import count_flops, matmul_peak_gflops, quantize_linear
from flashsr.hardware import FAST_PRECISION_FLAGS, cpu_features, parse_device, time_call
from flashsr.models import create_model, list_models
from flashsr.models.mc_dropout import mc_predict

MODES = ("eager", "compile", "graphs", "onnx", "bf16", "int8")
COMPILED_MODES = ("compile", "graphs")  # torch.compile rows, whose compiled graphs are counted
PEAK_DTYPE = {"bf16": torch.bfloat16, "int8": torch.int8}  # other modes: float32


@dataclass
class Row:
    """One benchmarked (model, mode); times in seconds per call of ``batch`` frames."""

    label: str
    model: str
    mode: str
    batch: int
    params: int = 0
    times: list[float] = field(default_factory=list)
    peak_mb: float | None = None
    gflop: float | None = None
    error: str | None = None
    #: ``compile``/``graphs`` rows: graphs dynamo compiled for the row (0: ``torch.compile`` ran it eagerly)
    compiled_graphs: int | None = None
    call: Callable[[], Any] | None = field(default=None, repr=False)

    def stats(self) -> dict[str, Any]:
        """JSON-ready summary (median/p90 latency, per-frame time, FPS, throughput, memory)."""
        out = {k: v for k, v in asdict(self).items() if k not in ("call", "times")}
        if self.times:
            med, p90 = float(np.median(self.times)), float(np.percentile(self.times, 90))
            out.update(latency_median_s=med, latency_p90_s=p90, time_per_frame_s=med / self.batch,
                       fps=1.0 / med, throughput_fps=self.batch / med, repeats=len(self.times))
            if self.gflop is not None:
                out["gflops"] = self.gflop / med
        return out


def machine_info(device: torch.device) -> dict[str, Any]:
    """CPU model, core count, torch/onnxruntime versions, threads and accelerator name."""
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        import onnxruntime

        ort = {"onnxruntime": onnxruntime.__version__, "onnxruntime_providers": onnxruntime.get_available_providers()}
    except ImportError:
        ort = {"onnxruntime": None}
    return {
        "cpu": cpu, "cpu_count": __import__("os").cpu_count(), "cpu_features": cpu_features(),
        "platform": platform.platform(),
        "python": platform.python_version(), "torch": torch.__version__, **ort,
        "threads": torch.get_num_threads(), "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu,
        "cuda": torch.version.cuda if device.type == "cuda" else None,
    }


# --- memory and timing ---------------------------------------------------------------------------------------

def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory() -> bool:
    """Ask glibc to keep freed heap memory and serve large blocks from the heap; False where that is not glibc.

    By default glibc hands large freed blocks back to the OS and every frame pays page faults to get them again
    (~10-40 ms per FLASH/TULIP frame on a 2-core VM, more for MC-dropout batches). Keeping them is what a
    long-running CPU inference process wants; the cost is that the process stays at its peak memory.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30) and libc.mallopt(M_TRIM_THRESHOLD, (1 << 31) - 1))


def _release_free_heap() -> None:
    """Return freed heap memory to the OS (glibc ``malloc_trim``), so that a call's allocations show in the RSS."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def peak_memory_mb(call: Callable[[], Any], device: torch.device, torch_mode: bool) -> float | None:
    """Peak memory of one ``call`` above the level before it, MB (see module docstring); None if unknown."""
    if device.type == "cuda":
        if not torch_mode:
            return None  # onnxruntime's CUDA allocations are invisible to torch
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        call()
        torch.cuda.synchronize(device)
        return (torch.cuda.max_memory_allocated(device) - base) / 2**20
    _release_free_heap()
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
        base = _status_kb("VmRSS")
        call()
        return (_status_kb("VmHWM") - base) / 1024
    except (OSError, KeyError):
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        call()
        return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024


# --- rows ----------------------------------------------------------------------------------------------------

def make_call(model: torch.nn.Module, mode: str, x: torch.Tensor, threads: int | None) -> Callable[[], Any]:
    """A no-argument function running ``model`` on ``x`` in ``mode``."""
    if mode == "eager":
        return lambda: model(x)
    if mode == "compile":
        compiled = torch.compile(model)
        return lambda: compiled(x)
    if mode == "graphs":
        if x.device.type != "cuda":
            raise ValueError("graphs mode (CUDA graphs for the fixed input shape) needs a CUDA device")
        graphed = torch.compile(model, mode="reduce-overhead")
        return lambda: graphed(x)
    if mode == "bf16":
        def call() -> torch.Tensor:
            with torch.autocast(x.device.type, dtype=torch.bfloat16):
                return model(x)
        return call
    if mode == "int8":
        if x.device.type != "cpu":
            raise ValueError("int8 mode (dynamic quantisation) runs on the CPU only")
        quantised = quantize_linear(model)
        return lambda: quantised(x)
    if mode == "onnx":
        data = to_onnx(model, x.shape[-2], x.shape[-1], trace_batch=x.shape[0])
        session = ort_session(data, threads=threads, device=x.device.type)
        feed = {"input": x.cpu().numpy()}
        return lambda: session.run(None, feed)
    raise ValueError(f"unknown mode {mode!r}; choose from {MODES}")


def model_recipe(spec: str) -> tuple[str, dict[str, Any]]:
    """``(registered name, kwargs)`` of a registry name, a shipped model's name (its residual base and all) or a
    flashsr ``.safetensors`` checkpoint: latency depends on the architecture, not on the weights."""
    from flashsr.models.pretrained import shipped_models, weights_path
    from flashsr.models.factory import read_meta

    path = Path(spec) if Path(spec).suffix == ".safetensors" else weights_path(spec) if spec in shipped_models() \
        else None
    if path is None:
        return spec, {}
    meta = read_meta(path)
    return meta["model"], dict(meta.get("model_kwargs", {}))


def build_rows(models: list[str], modes: list[str], x: torch.Tensor, *, mc_samples: int = 0, mc_batch: int = 8,
               mc_dropout: float = 0.1, threads: int | None = None) -> list[Row]:
    """Rows for every model x mode, plus ``+MC(N)`` rows; a row that fails to build carries its error."""
    rows = []
    Built = tuple[torch.nn.Module, Callable[[], Any]]

    def add(label: str, name: str, mode: str, build: Callable[[], Built], gflop: float | None = None) -> None:
        row = Row(label, name, mode, x.shape[0])
        try:
            model, row.call = build()
            row.params = sum(p.numel() for p in model.parameters())
            row.gflop = gflop if gflop is not None else count_flops(row.call) / 1e9
        except Exception as e:  # noqa: BLE001 - a failing mode is reported, the others still run
            row.error = f"{type(e).__name__}: {e}"
        rows.append(row)

    def mc_row(name: str) -> Built:
        arch, kwargs = model_recipe(name)
        model = create_model(arch, **kwargs, dropout=mc_dropout).eval().to(x.device)
        return model, lambda: mc_predict(model, x, samples=mc_samples, batch=mc_batch)

    for name in models:
        arch, kwargs = model_recipe(name)
        model = create_model(arch, **kwargs).eval().to(x.device)
        gflop = count_flops(lambda: model(x)) / 1e9
        for mode in modes:
            add(name, name, mode, lambda mode=mode: (model, make_call(model, mode, x, threads)), gflop)
        if mc_samples and getattr(model, "learned", True):
            add(f"{name}+MC({mc_samples})", name, "eager", lambda: mc_row(name))
    return rows


def graphs_compiled() -> int:
    """Graphs dynamo has compiled in this process so far (``torch._dynamo`` counters): a compile that fails
    with suppressed errors, or a frame dynamo gives up on, runs eagerly and compiles none."""
    from torch._dynamo.utils import counters

    return counters["stats"]["unique_graphs"]


def run_rows(rows: list[Row], device: torch.device, *, repeats: int, warmup: int) -> None:
    """Warm up, measure memory, then time all working rows round-robin (fills ``times``/``peak_mb``/``error``
    and ``compiled_graphs``: a compiled row whose warm-up and memory calls compiled no graph ran eagerly, and is
    an error rather than timings under the name compile)."""
    with torch.inference_mode():
        for row in rows:
            if row.error:
                continue
            torch_mode, before = row.mode != "onnx", graphs_compiled()
            try:
                if not torch_mode:
                    row.peak_mb = peak_memory_mb(row.call, device, torch_mode)
                for _ in range(warmup):
                    time_call(row.call, device, torch_mode)
                if torch_mode:
                    row.peak_mb = peak_memory_mb(row.call, device, torch_mode)
            except Exception as e:  # noqa: BLE001
                row.error = f"{type(e).__name__}: {e}"
            if row.mode in COMPILED_MODES and not row.error:
                row.compiled_graphs = graphs_compiled() - before
                if not row.compiled_graphs:
                    row.error = "torch.compile ran the model eagerly (no graph compiled)"
        live = [r for r in rows if not r.error]
        for r in range(repeats):
            k = r % max(len(live), 1)
            for row in live[k:] + live[:k]:
                row.times.append(time_call(row.call, device, row.mode != "onnx"))


# --- report --------------------------------------------------------------------------------------------------

def ratios(stats: list[dict[str, Any]]) -> dict[str, float]:
    """FLASH/TULIP per mode (``flash*`` vs ``tulip*`` with the same suffix), TULIP+MC(N)/FLASH (eager) and, for
    every ``X+MC(N)`` row, its cost in plain passes ``X+MC(N)/X`` (eager)."""
    t = {(s["label"], s["mode"]): s["time_per_frame_s"] for s in stats if "time_per_frame_s" in s}
    out = {}
    for (label, mode), value in t.items():
        base = label.split("+MC(")[0]
        if base != label and (base, mode) in t:
            out[f"{label}/{base} [{mode}]"] = value / t[(base, mode)]
        if label.startswith("flash") and "+" not in label:
            tulip = "tulip" + label[len("flash"):]
            if (tulip, mode) in t:
                out[f"{label}/{tulip} [{mode}]"] = value / t[(tulip, mode)]
            for (mc_label, mc_mode), mc_value in t.items():
                if mc_label.startswith(tulip + "+MC(") and mode == "eager":
                    out[f"{mc_label}/{label} [eager]"] = mc_value / value
    return out


def format_report(stats: list[dict[str, Any]], modes: list[str], machine: dict[str, Any]) -> str:
    """Table III (Method | Time/frame per mode, ms), the ratios and a detail table."""
    labels = list(dict.fromkeys(s["label"] for s in stats))
    by = {(s["label"], s["mode"]): s for s in stats}

    def cell(s: dict[str, Any] | None) -> str:
        if s is None:
            return "-"
        return f"{1000 * s['time_per_frame_s']:.2f}" if "time_per_frame_s" in s else "error"

    width = max(len("Method"), *map(len, labels))
    lines = [f"{machine['device_name']} | torch {machine['torch']} | threads {machine['threads']} | CPU features: "
             f"{', '.join(machine.get('cpu_features') or ['none of ' + ', '.join(FAST_PRECISION_FLAGS)])}",
             "Time/frame (ms, median)",
             f"{'Method':<{width}} | " + " | ".join(f"{m:>9}" for m in modes)]
    lines += [f"{label:<{width}} | " + " | ".join(f"{cell(by.get((label, m))):>9}" for m in modes)
              for label in labels]
    lines += [f"{name} = {value:.2f}" for name, value in ratios(stats).items()]
    lines.append("")
    peaks = ", ".join(f"{d} {v:,.0f}" for d, v in machine.get("peak_gflops", {}).items())
    lines.append(f"matrix-product peak here, GFLOP/s: {peaks or 'not measured'}")
    lines.append(f"{'Method':<{width}} | {'mode':<7} | {'median ms':>9} | {'p90 ms':>8} | {'FPS':>7} | "
                 f"{'frames/s':>8} | {'peak MB':>8} | {'GFLOP':>7} | {'GFLOP/s':>7} | {'of peak':>7} | params")
    for s in stats:
        if "time_per_frame_s" not in s:
            lines.append(f"{s['label']:<{width}} | {s['mode']:<7} | error: {s.get('error') or 'no timed run'}")
            continue
        peak = f"{s['peak_mb']:.1f}" if s["peak_mb"] is not None else "-"
        gflop = f"{s['gflop']:.2f}" if s.get("gflop") is not None else "-"
        rate = f"{s['gflops']:.1f}" if "gflops" in s else "-"
        frac = f"{100 * s['peak_fraction']:.1f}%" if "peak_fraction" in s else "-"
        lines.append(f"{s['label']:<{width}} | {s['mode']:<7} | {1000 * s['latency_median_s']:>9.2f} | "
                     f"{1000 * s['latency_p90_s']:>8.2f} | {s['fps']:>7.1f} | {s['throughput_fps']:>8.1f} | "
                     f"{peak:>8} | {gflop:>7} | {rate:>7} | {frac:>7} | {s['params']:,}"
                     + (f" | {s['compiled_graphs']} graph(s) compiled" if s.get("compiled_graphs") else ""))
    return "\n".join(lines)


def _check_counts(*, threads: int | None, mc_dropout: float, **counts: int) -> None:
    """``ValueError`` unless batch, sizes and repeats are >= 1 and warm-up and MC samples >= 0 (``repeats=0``
    would time nothing and report rows without numbers)."""
    for name, value in counts.items():
        low = 0 if name in ("warmup", "mc_samples") else 1
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    if not 0.0 <= mc_dropout < 1.0:
        raise ValueError(f"mc_dropout must be in [0, 1), got {mc_dropout!r}")


def benchmark(models: list[str], modes: list[str], *, device: str = "cpu", batch: int = 1, height: int = 16,
              width: int = 1024, repeats: int = 20, warmup: int = 2, mc_samples: int = 20, mc_batch: int = 8,
              mc_dropout: float = 0.1, threads: int | None = None, malloc: str = "keep",
              peak_size: int = 4096) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "config", "results", "ratios"}`` (what ``--json`` writes).

    ``peak_size``: side of the square matrix product that measures the machine's peak (``machine["peak_gflops"]``).

    ``malloc="keep"`` applies :func:`keep_freed_memory` on CPU first (recorded in ``config["malloc"]``).
    """
    if malloc not in ("keep", "default"):
        raise ValueError(f"malloc must be 'keep' or 'default', got {malloc!r}")
    _check_counts(batch=batch, height=height, width=width, repeats=repeats, warmup=warmup, mc_samples=mc_samples,
                  mc_batch=mc_batch, threads=threads, mc_dropout=mc_dropout, peak_size=peak_size)
    dev = parse_device(device)
    if malloc == "keep" and (device != "cpu" or not keep_freed_memory()):
        malloc = "default"
    config = {k: v for k, v in locals().items() if k != "dev"}
    bad = sorted(set(modes) - set(MODES)) + sorted(m for m in models if model_recipe(m)[0] not in list_models())
    if bad:
        raise ValueError(f"unknown mode(s)/model(s) {bad}; modes: {', '.join(MODES)}; models: flashsr models")
    if threads:
        torch.set_num_threads(threads)
    x = example_input(batch, height, width).to(dev)
    rows = build_rows(models, modes, x, mc_samples=mc_samples, mc_batch=mc_batch, mc_dropout=mc_dropout,
                      threads=threads)
    run_rows(rows, dev, repeats=repeats, warmup=warmup)
    machine = machine_info(dev)
    machine["peak_gflops"] = measure_peaks(modes, dev, peak_size)
    stats = [row.stats() for row in rows]
    for s in stats:
        peak = machine["peak_gflops"].get(peak_dtype_name(s["mode"]))
        if "gflops" in s and peak:
            s["peak_fraction"] = s["gflops"] / peak
    return {"machine": machine, "config": config, "results": stats, "ratios": ratios(stats)}


def peak_dtype_name(mode: str) -> str:
    """The dtype whose matrix-product peak a row of ``mode`` is measured against (``"float32"``, ...)."""
    return str(PEAK_DTYPE.get(mode, torch.float32)).removeprefix("torch.")


def measure_peaks(modes: list[str], device: torch.device, size: int) -> dict[str, float]:
    """GFLOP/s of a ``size``-square matrix product in each dtype the ``modes`` use (int8 on CPU only)."""
    dtypes = {PEAK_DTYPE.get(m, torch.float32) for m in modes}
    if device.type != "cpu":
        dtypes.discard(torch.int8)
    return {str(d).removeprefix("torch."): matmul_peak_gflops(d, n=size, device=device)
            for d in sorted(dtypes, key=str)}
