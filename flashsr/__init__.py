"""flashsr: LiDAR super-resolution (FLASH, TULIP and baselines) with data, training, evaluation and inference tools.

Public API (imported lazily, so ``import flashsr`` and ``flashsr --help`` stay fast):
``Upsampler``, ``create_model``, ``list_models``, ``load_official``, ``Sensor``, ``get_sensor``.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_API = {
    "Upsampler": "flashsr.infer",
    "create_model": "flashsr.models",
    "list_models": "flashsr.models",
    "load_official": "flashsr.models",
    "Sensor": "flashsr.sensors",
    "get_sensor": "flashsr.sensors",
}

__all__ = sorted(_API)


def __getattr__(name: str):
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'flashsr' has no attribute {name!r}")
