"""Monte-Carlo dropout: sample a model with only its dropout layers active (SPEC 3.3, 6).

``mc_predict`` puts the model in ``eval()`` (BatchNorm uses running statistics, DropPath/stochastic depth is off)
and switches ON only ``nn.Dropout*`` modules with ``p > 0``, so the samples really differ (TULIP's released MC
dropout had every rate at 0 and silently returned 50 identical passes; here that is an error).

Split forward: a model whose ``forward(x)`` is ``forward_head(*forward_features(x))`` (every learned model here)
has its deterministic front computed once per frame and only ``forward_head`` repeated per sample, provided no
active dropout layer runs inside ``forward_features`` (checked at every call with hooks; otherwise every pass runs
the whole model). The samples are the same as those of whole-model passes: with the same seed the dropout masks
are drawn in the same order, so the results agree to float rounding (tested). This is what keeps MC(20) of
TULIP/FLASH near 10 plain passes on a CPU instead of 40 (benchmarks/README.md).
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from torch import Tensor, nn


def dropout_layers(model: nn.Module) -> list[nn.Module]:
    """All ``nn.Dropout``, ``Dropout1d/2d/3d``, ``AlphaDropout``, ``FeatureAlphaDropout`` modules with ``p > 0``."""
    return [m for m in model.modules() if isinstance(m, nn.modules.dropout._DropoutNd) and m.p > 0]


def deterministic_features(model: nn.Module, x: Tensor, active: Sequence[nn.Module]) -> tuple[Any, ...] | None:
    """``model.forward_features(x)`` if the model has one and no layer of ``active`` ran in it, else ``None``."""
    features = getattr(model, "forward_features", None)
    if features is None or not callable(getattr(model, "forward_head", None)):
        return None
    ran: list[nn.Module] = []
    hooks = [m.register_forward_pre_hook(lambda m, args: ran.append(m)) for m in active]
    try:
        out = features(x)
    finally:
        for h in hooks:
            h.remove()
    return None if ran else tuple(out)


def repeat_batch(t: Any, k: int) -> Any:
    """A tensor ``(B, ...)`` repeated ``k`` times along the batch axis (``(k*B, ...)``, sample-major, in the
    tensor's memory format, so dropout masks land where whole passes put them); other values as they are."""
    return torch.cat([t] * k) if isinstance(t, Tensor) else t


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
        batch: passes run per forward; ``x`` (or the output of ``forward_features``, see the module doc) is
            repeated ``batch`` times along the batch axis (the last chunk holds the remainder when
            ``samples % batch != 0``), so memory grows with ``batch * B``.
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
            return _moments(model, x, deterministic_features(model, x, active), samples, batch, transform)
    finally:
        for m, training in states:
            m.training = training


def _moments(model: nn.Module, x: Tensor, front: tuple[Any, ...] | None, samples: int, batch: int,
             transform: Callable[[Tensor], Tensor] | None) -> tuple[Tensor, Tensor]:
    """:func:`mc_predict`'s ``(mean, std)`` ``(B, 1, H', W')`` over ``samples`` passes of ``model`` on ``x``
    ``(B, 1, H, W)``, ``batch`` per forward: whole passes, or only ``forward_head`` on ``front`` (the output of
    ``forward_features``) when given; the running statistics are kept, not the samples."""
    n, mean, m2 = 0, 0.0, 0.0
    for start in range(0, samples, batch):
        k = min(batch, samples - start)
        if front is None:
            y = model(repeat_batch(x, k))
        else:
            y = model.forward_head(*(repeat_batch(t, k) for t in front))
        y = (transform(y) if transform else y).unflatten(0, (k, x.shape[0]))
        # Chan et al. pairwise update of the running mean and sum of squared deviations (exact for n=0).
        y_mean = y.mean(0)
        delta = y_mean - mean
        mean = mean + delta * (k / (n + k))
        m2 = m2 + (y - y_mean).square().sum(0) + delta.square() * (n * k / (n + k))
        n += k
    return mean, (m2 / n).sqrt()


def mc_filter(mean: Tensor, std: Tensor, max_rel_std: float = 0.03) -> Tensor:
    """LiDAR-SR's rule: a copy of ``mean`` with pixels whose ``std > max_rel_std * mean`` set to 0 (empty).

    The rule is scale-invariant, so any *linear* range unit (metres, r/100) gives the same mask; for a model
    working in ``log1p(r/80)`` space pass ``transform`` to ``mc_predict`` to get metres first, since a relative
    std in log space is a different (looser) criterion.
    """
    return mean.masked_fill(std > max_rel_std * mean, 0.0)
