"""Models from names and from checkpoint files: :func:`create_model` (timm's front door: a registered name,
optionally residual-wrapped, or with ``pretrained=True`` the shipped weights) and the safetensors checkpoint I/O.

``NAME.safetensors`` holds the model's tensors; its metadata holds JSON strings under the keys ``model``
(registered name), ``model_kwargs``, ``sensor`` (:meth:`flashsr.sensors.Sensor.to_dict`), ``factor``,
``range_window``, ``flashsr_version`` and run facts (``epoch``, ``step``, ``val_mae``), so :func:`load_model`
rebuilds the model from the file alone. Files are written atomically (temporary file, then rename) and read with
safetensors only (no pickle). Training state (optimiser, RNG) is :mod:`flashsr.train.checkpoint`'s.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import nn

from flashsr.io import atomic_write
from flashsr.models.pretrained import weights_path
from flashsr.models.registry import build_model, list_models
from flashsr.models.residual import wrap_residual

_PREFIXES = ("module.", "_orig_mod.")


def create_model(name: str, *, pretrained: bool = False, residual: str | None = None, residual_init: str = "zero",
                 residual_gate: float | None = None, residual_clamp: "bool | str" = False, **overrides) -> nn.Module:
    """Build registered model ``name``; ``overrides`` replace its default constructor arguments.

    ``pretrained=True`` returns the shipped model of that name instead (:mod:`flashsr.models.pretrained`: its
    checkpoint fixes the kwargs, so no overrides), in ``eval()`` mode on the CPU.

    ``residual`` (a registered interpolation, e.g. ``"bilinear_skip"``) wraps a learned model as
    ``base(x) + net(x)`` (:mod:`flashsr.models.residual`), started as the interpolation exactly when
    ``residual_init="zero"``, correcting only across depth jumps above ``residual_gate`` when given, and kept
    between the bracketing measured values with ``residual_clamp=True``;
    ``encoding`` (``"log"``/``"linear"``) then sets the base's network space.
    """
    if name not in list_models():
        raise KeyError(f"unknown model {name!r}; available: {', '.join(list_models())}")
    if pretrained:
        if overrides or residual is not None or residual_gate is not None or residual_clamp:
            raise TypeError(f"pretrained=True takes no overrides: the shipped {name!r} fixes its own")
        return load_model(weights_path(name))[0]
    if residual is None:
        return build_model(name, **overrides)
    encoding = overrides.pop("encoding", "log")
    return wrap_residual(build_model(name, **overrides), residual, init=residual_init, gate=residual_gate,
                         clamp=residual_clamp, encoding=encoding)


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
