"""Checkpoints: weights as safetensors that carry their model recipe, and a separate training-state file.

``NAME.safetensors`` holds the model's tensors; its metadata holds JSON strings under the keys ``model``
(registered name), ``model_kwargs``, ``sensor`` (:meth:`flashsr.sensors.Sensor.to_dict`), ``factor``,
``range_window``, ``flashsr_version`` and run facts (``epoch``, ``step``, ``val_mae``), so :func:`load_model`
rebuilds the model from the file alone. ``NAME.state.pt`` holds optimiser, GradScaler and RNG states, epoch, step
and best metric as tensors and plain containers only, so it loads with ``torch.load(weights_only=True)``. Every
file is written atomically (temporary file, then rename).
"""
from __future__ import annotations

import io
import json
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import nn

from flashsr.io import atomic_write
from flashsr.models.registry import create_model

WEIGHTS = ".safetensors"
STATE = ".state.pt"
_PREFIXES = ("module.", "_orig_mod.")


def save_weights(path: "str | Path", model: nn.Module, meta: dict[str, Any]) -> None:
    """Write ``model``'s state dict to ``path`` with ``meta`` (JSON-serialisable values) as metadata."""
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}  # clone: no sharing
    blob = save(tensors, metadata={k: json.dumps(v) for k, v in meta.items()})
    with atomic_write(path, overwrite=True) as f:
        f.write(blob)


def read_meta(path: "str | Path") -> dict[str, Any]:
    """The decoded metadata of a flashsr safetensors file (``{}`` when it has none)."""
    with safe_open(str(path), framework="pt") as f:
        raw = f.metadata() or {}
    return {k: json.loads(v) for k, v in raw.items()}


def strip_prefixes(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove the ``module.`` (DDP) and ``_orig_mod.`` (``torch.compile``) prefixes from state-dict keys."""
    pattern = re.compile("^(?:" + "|".join(re.escape(p) for p in _PREFIXES) + ")+")
    return {pattern.sub("", k): v for k, v in state.items()}


def load_model(path: "str | Path", device: "str | torch.device" = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model saved in ``path`` from its metadata and load its weights; returns ``(model, meta)``.

    The model is on ``device`` in ``eval()`` mode. ``meta`` is :func:`read_meta`'s dict (``model``,
    ``model_kwargs``, ``sensor``, ``factor``, ...).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    meta = read_meta(path)
    if "model" not in meta:
        raise ValueError(f"{path}: no 'model' in the safetensors metadata; not a flashsr checkpoint")
    model = create_model(meta["model"], **meta.get("model_kwargs", {}))
    model.load_state_dict(strip_prefixes(load_file(str(path))))
    return model.to(device).eval(), meta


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
