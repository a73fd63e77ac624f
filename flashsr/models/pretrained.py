"""Shipped weights by name, as timm's ``pretrained=True``: ``create_model("flash_small", pretrained=True)``.

The catalogue ``flashsr/weights/pretrained.json`` maps a shipped name (a registered model's, or a per-sensor one
such as ``tulip_tiny_os1-128``) to the flashsr checkpoint shipped for it (``NAME.safetensors`` beside it, which
carries its own model kwargs, sensor, factor and encoding), with what it was trained on, the command that trained
it, what training cost, and its scores on real scans measured by ``benchmarks/score_models.py`` (KITTI) and
``benchmarks/score_sensors.py`` (Ouster, VLP-16), which rewrite the ``scores`` entries: nothing there is typed in.
An entry may also name the model's confidence table (``confidence``, ``benchmarks/calibrate_confidence.py``) and
point screen (``screen``: a safetensors file beside it and a threshold, ``benchmarks/train_screen.py``).
``default`` names the model ``flashsr demo`` and the docs use.
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Any

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
CATALOGUE = WEIGHTS_DIR / "pretrained.json"


@lru_cache(maxsize=1)
def catalogue() -> dict[str, Any]:
    """``{"default": name, "models": {name: {"file", "trained_on", "command", "cost", "scores", ...}}}``; an entry
    whose name is not a registered model's (the per-sensor ``tulip_tiny_os1-128``) says its ``"model"`` and
    ``"sensor"``."""
    return json.loads(CATALOGUE.read_text())


def write_catalogue(cat: dict[str, Any]) -> None:
    """Replace the catalogue with ``cat`` atomically (temp file + rename; the ``benchmarks/`` scripts that measure
    its entries write it through this), and forget the cached one."""
    tmp = CATALOGUE.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(cat, indent=1) + "\n")
    os.replace(tmp, CATALOGUE)
    catalogue.cache_clear()


def shipped_models() -> dict[str, dict[str, Any]]:
    """Registered names that have shipped weights, with their catalogue entries."""
    return catalogue()["models"]


def default_model() -> str:
    """The name of the best shipped model (what ``flashsr demo`` uses)."""
    return catalogue()["default"]


def weights_path(name: str) -> Path:
    """The shipped checkpoint of ``name``; ``KeyError`` naming the shipped ones when there is none."""
    models = shipped_models()
    if name not in models:
        raise KeyError(f"no shipped weights for {name!r}; shipped: {', '.join(sorted(models))}")
    return WEIGHTS_DIR / models[name]["file"]
