"""Learning-rate schedules as pure functions of the (fractional) epoch, evaluated before every optimiser step.

All three start with a linear warm-up from 0 to ``lr`` over ``warmup_epochs`` (MAE/TULIP style:
``lr * epoch / warmup_epochs``), then:

- ``tulip``: half cosine from ``lr`` to ``min_lr`` over the remaining ``epochs - warmup_epochs`` epochs
  (TULIP's ``adjust_learning_rate``);
- ``flash_paper``: cosine annealing with warm restarts (FLASH paper: warm-up 60, restart every 600 epochs, peak
  lowered 30 % per cycle): cycle ``k = floor(t / restart_epochs)`` with ``t = epoch - warmup_epochs`` anneals from
  ``lr * restart_decay**k`` to ``min_lr``;
- ``constant``: ``lr``.

The schedule has no state: step ``s`` of an epoch of ``n`` steps uses ``epoch = e + s / n``, so resuming at a
step reproduces the curve exactly.
"""
from __future__ import annotations

import math

from flashsr.train.config import ScheduleConfig


def _cosine(peak: float, low: float, progress: float) -> float:
    """``peak`` at ``progress`` 0 down to ``low`` at 1 along a half cosine."""
    return low + (peak - low) * 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))


def learning_rate(cfg: ScheduleConfig, lr: float, epoch: float, epochs: int) -> float:
    """Learning rate at fractional ``epoch`` of a run of ``epochs`` epochs with peak ``lr``."""
    if epoch < cfg.warmup_epochs:
        return lr * epoch / cfg.warmup_epochs
    t = epoch - cfg.warmup_epochs
    if cfg.name == "tulip":
        return _cosine(lr, cfg.min_lr, t / (epochs - cfg.warmup_epochs))
    if cfg.name == "flash_paper":
        cycle = math.floor(t / cfg.restart_epochs)
        return _cosine(lr * cfg.restart_decay ** cycle, cfg.min_lr, t / cfg.restart_epochs - cycle)
    if cfg.name == "constant":
        return lr
    raise ValueError(f"unknown schedule {cfg.name!r}")
