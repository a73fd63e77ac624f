"""Training checkpoints: the weights (``NAME.safetensors``, written and read by :mod:`flashsr.models.factory`,
which carries the model recipe) and a separate training-state file. ``NAME.state.pt`` holds optimiser, GradScaler
and RNG states, epoch, step and best metric as tensors and plain containers only, so it loads with
``torch.load(weights_only=True)``. Every file is written atomically (temporary file, then rename).
"""
from __future__ import annotations

import io
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flashsr.io import atomic_write

WEIGHTS = ".safetensors"
STATE = ".state.pt"


def rng_state() -> dict[str, Any]:
    """Python, NumPy (legacy global), torch and CUDA generator states as tensors and lists."""
    version, mt, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": [version, list(mt), gauss],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    version, mt, gauss = state["python"]
    random.setstate((version, tuple(mt), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_state(path: "str | Path", state: dict[str, Any]) -> None:
    """Write a training-state dict (tensors and plain containers only) atomically."""
    buf = io.BytesIO()
    torch.save(state, buf)
    with atomic_write(path, overwrite=True) as f:
        f.write(buf.getvalue())


def load_state(path: "str | Path") -> dict[str, Any]:
    """Read a training-state file with ``weights_only=True`` onto the CPU."""
    return torch.load(path, map_location="cpu", weights_only=True)


def prune_epochs(out_dir: "str | Path", keep: int) -> None:
    """Delete all but the newest ``keep`` per-epoch weight files ``epoch_NNNN.safetensors`` in ``out_dir``."""
    files = sorted(Path(out_dir).glob(f"epoch_*{WEIGHTS}"))
    for f in files[: max(len(files) - keep, 0)]:
        f.unlink()
