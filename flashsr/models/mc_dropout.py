"""Monte-Carlo dropout: sample a model with only its dropout layers active (SPEC 3.3, 6).

``mc_predict`` puts the model in ``eval()`` (BatchNorm uses running statistics, DropPath/stochastic depth is off)
and switches ON only ``nn.Dropout*`` modules with ``p > 0``, so the samples really differ (TULIP's released MC
dropout had every rate at 0 and silently returned 50 identical passes; here that is an error).
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor, nn


def dropout_layers(model: nn.Module) -> list[nn.Module]:
    """All ``nn.Dropout``, ``Dropout1d/2d/3d``, ``AlphaDropout``, ``FeatureAlphaDropout`` modules with ``p > 0``."""
    return [m for m in model.modules() if isinstance(m, nn.modules.dropout._DropoutNd) and m.p > 0]


@torch.no_grad()
def mc_predict(
    model: nn.Module,
    x: Tensor,
    samples: int = 20,
    batch: int = 8,
    seed: int | None = None,
    transform: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-pixel mean and standard deviation over ``samples`` stochastic passes.

    Args:
        model: maps ``(B, 1, H, W)`` to ``(B, 1, H', W')``; must contain a dropout layer with ``p > 0``.
        x: ``(B, 1, H, W)`` input.
        samples: number of passes (SPEC: TULIP 20 in batches of 8, LiDAR-SR 50).
        batch: passes run per forward; ``x`` is repeated ``batch`` times along the batch axis (the last chunk
            holds the remainder when ``samples % batch != 0``), so memory grows with ``batch * B``.
        seed: seeds the dropout masks (the global RNG is forked, so the caller's RNG state is left untouched);
            ``None`` draws from the current global RNG.
        transform: applied to every sample before the statistics, e.g. network space -> metres, so that the
            mean/std are those of the physical quantity rather than of its ``log1p`` encoding.

    Returns:
        ``(mean, std)``, both ``(B, 1, H', W')``; ``std`` is the population std (divides by ``samples``).

    The train/eval flag of every module is restored afterwards, also on error.
    """
    if samples < 1 or batch < 1:
        raise ValueError(f"samples and batch must be >= 1, got {samples}, {batch}")
    active = dropout_layers(model)
    if not active:
        raise ValueError(
            f"{type(model).__name__} has no dropout layer with p > 0: MC dropout would return identical samples; "
            "build the model with dropout=<rate> (e.g. 0.25)"
        )
    states = [(m, m.training) for m in model.modules()]
    devices = [x.device] if x.device.type == "cuda" else []
    try:
        model.eval()
        for m in active:
            m.train()
        with torch.random.fork_rng(devices=devices, enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(seed)
            n, mean, m2 = 0, 0.0, 0.0
            for start in range(0, samples, batch):
                k = min(batch, samples - start)
                y = model(x.repeat(k, *([1] * (x.ndim - 1))))
                y = (transform(y) if transform else y).unflatten(0, (k, x.shape[0]))
                # Chan et al. pairwise update of the running mean and sum of squared deviations (exact for n=0).
                y_mean = y.mean(0)
                delta = y_mean - mean
                mean = mean + delta * (k / (n + k))
                m2 = m2 + (y - y_mean).square().sum(0) + delta.square() * (n * k / (n + k))
                n += k
    finally:
        for m, training in states:
            m.training = training
    return mean, (m2 / n).sqrt()


def mc_filter(mean: Tensor, std: Tensor, max_rel_std: float = 0.03) -> Tensor:
    """LiDAR-SR's rule: a copy of ``mean`` with pixels whose ``std > max_rel_std * mean`` set to 0 (empty).

    The rule is scale-invariant, so any *linear* range unit (metres, r/100) gives the same mask; for a model
    working in ``log1p(r/80)`` space pass ``transform`` to ``mc_predict`` to get metres first, since a relative
    std in log space is a different (looser) criterion.
    """
    return mean.masked_fill(std > max_rel_std * mean, 0.0)
