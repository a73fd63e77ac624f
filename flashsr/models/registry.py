"""A small model registry in the style of timm: ``register_model``, ``create_model``, ``list_models``.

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
    _ensure_loaded()
    if name not in _REGISTRY:
        raise KeyError(f"unknown model {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    if pretrained:
        if overrides or residual is not None or residual_gate is not None or residual_clamp:
            raise TypeError(f"pretrained=True takes no overrides: the shipped {name!r} fixes its own")
        from flashsr.models.pretrained import weights_path
        from flashsr.train.checkpoint import load_model

        return load_model(weights_path(name))[0]
    if residual is None:
        return _REGISTRY[name](**overrides)
    from flashsr.models.residual import wrap_residual

    encoding = overrides.pop("encoding", "log")
    return wrap_residual(_REGISTRY[name](**overrides), residual, init=residual_init, gate=residual_gate,
                         clamp=residual_clamp, encoding=encoding)
