"""Choose the precision an :class:`~flashsr.infer.Upsampler` runs in, by measuring it on this machine.

``amp="auto"`` (the default of ``flashsr upsample`` and ``flashsr stream``) autocasts the model (bfloat16 on a
CPU, float16 on CUDA) only where all three hold:

1. the hardware does the reduced precision natively: on a CPU, AMX or AVX-512 bf16 (:func:`flashsr.hardware.
   native_bf16`); elsewhere bf16 is emulated and always slower, so nothing is timed;
2. it is faster for this model: one warm-up then ``repeats`` timed passes each way on a probe image of the
   model's input size, autocast at least ``min_speedup`` times faster than float32 (small models can be slower in
   bf16: their time goes to casts and memory, not matrix products);
3. it predicts the same: the mean absolute difference between the two predictions on the probe is at most
   ``tolerance_m`` metres, which bounds how far any MAE can move (the triangle inequality).

Otherwise the model runs in float32. The probe is a synthetic scan of the model's sensor: a ground plane seen from
1.7 m, walls at 40 m above the horizon (the model's real inputs are what matter, the probe only needs their size
and a plausible range distribution).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from flashsr.hardware import native_bf16, time_call
from flashsr.infer import Upsampler

MIN_SPEEDUP = 1.1
TOLERANCE_M = 0.01


@dataclass(frozen=True)
class Precision:
    """The outcome: ``amp`` on or off, why (one line for logs), and whether it was ``measured`` (False where the
    hardware settles it and nothing was timed)."""

    amp: bool
    reason: str
    measured: bool


def probe_image(upsampler: Upsampler) -> torch.Tensor:
    """``(1, h, W)`` metres: the low-res rows of the model's sensor looking at a ground plane 1.7 m below and
    walls 40 m away above the horizon."""
    sensor = upsampler.sensor.low_res(upsampler.factor, upsampler.offset)
    elevation = np.radians(sensor.row_elevations_deg())[:, None]
    ground = 1.7 / np.maximum(np.sin(-elevation), 1e-3)
    rows = np.where(elevation < -0.01, np.minimum(ground, 80.0), 40.0)
    return torch.from_numpy(np.broadcast_to(rows, (sensor.beams, sensor.width)).astype(np.float32))[None]


def _timed(run: Callable[[], torch.Tensor], device: torch.device, repeats: int) -> tuple[float, torch.Tensor]:
    """The fastest of ``repeats`` runs after one warm-up, seconds (:func:`flashsr.hardware.time_call`), and the
    warm-up's result."""
    out = run()
    return min(time_call(run, device, torch_mode=True) for _ in range(repeats)), out


def choose_amp(upsampler: Upsampler, *, features: "list[str] | None" = None, repeats: int = 3,
               min_speedup: float = MIN_SPEEDUP, tolerance_m: float = TOLERANCE_M) -> Precision:
    """Measure whether ``upsampler`` should autocast (module docstring) and set ``upsampler.amp`` accordingly.

    ``features``: the CPU flags to judge by (default: this CPU's, :func:`flashsr.hardware.cpu_features`)."""
    kind = "bf16" if upsampler.device.type == "cpu" else "fp16"
    if upsampler.device.type == "cpu" and not native_bf16(features):
        upsampler.amp = False
        return Precision(False, "float32: bf16 is emulated on this CPU (no AMX or AVX-512 bf16)",
                         measured=False)
    probe = probe_image(upsampler)

    def run(amp: bool) -> Callable[[], torch.Tensor]:
        def once() -> torch.Tensor:
            upsampler.amp = amp
            return upsampler.predict_raw(probe)[0]
        return once

    fp32_s, reference = _timed(run(False), upsampler.device, repeats)
    amp_s, reduced = _timed(run(True), upsampler.device, repeats)
    speedup, diff = fp32_s / amp_s, float((reduced - reference).abs().mean())
    upsampler.amp = speedup >= min_speedup and diff <= tolerance_m
    verdict = (f"{kind}" if upsampler.amp else "float32") + f": {kind} {speedup:.2f}x float32's speed, mean " \
              f"|difference| {diff:.4f} m (needs >= {min_speedup:g}x and <= {tolerance_m:g} m)"
    return Precision(upsampler.amp, verdict, measured=True)
