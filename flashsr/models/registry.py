"""A small model registry in the style of timm: ``register_model``, ``list_models``, ``build_model`` (the plain
constructor; :func:`flashsr.models.create_model` in :mod:`flashsr.models.factory` is the front door).

Every registered factory takes keyword overrides (official constructor names where they exist:
``embed_dim``, ``depths``, ``num_heads``, ``window_size``, ``patch_size``, ``mlp_ratio``, ``drop_path_rate``,
``drop_rate``, ``attn_drop_rate``, plus ``in_rows``/``upscale``/``dropout`` where the family supports them) and
returns an ``nn.Module`` mapping a ``(B, 1, H, W)`` network-space image to ``(B, 1, upscale*H, W)``.
"""
from __future__ import annotations

import fnmatch
from typing import Callable

from torch import nn

_REGISTRY: dict[str, Callable[..., nn.Module]] = {}


def is_learned(model: nn.Module) -> bool:
    """Whether ``model`` has trainable weights (interpolation baselines have none)."""
    return bool(getattr(model, "learned", True)) and any(True for _ in model.parameters())


def register_model(fn: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
    """Decorator: register ``fn`` under its ``__name__``."""
    name = fn.__name__
    if name in _REGISTRY:
        raise ValueError(f"model {name!r} is registered twice")
    _REGISTRY[name] = fn
    return fn


def _ensure_loaded() -> None:
    # Importing the family modules runs their @register_model decorators.
    from flashsr.models import families  # noqa: F401


def list_models(pattern: str = "*") -> list[str]:
    """Sorted names of registered models matching a shell-style ``pattern``."""
    _ensure_loaded()
    return sorted(n for n in _REGISTRY if fnmatch.fnmatch(n, pattern))


def build_model(name: str, **overrides) -> nn.Module:
    """The registered constructor of ``name`` called with ``overrides``; ``KeyError`` naming the registered ones
    for an unknown name. (:func:`flashsr.models.create_model` adds residual wrapping and shipped weights.)"""
    _ensure_loaded()
    if name not in _REGISTRY:
        raise KeyError(f"unknown model {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**overrides)
