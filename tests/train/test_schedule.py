"""Learning-rate curves at chosen epochs against hand-computed values (lr 5e-4, paper settings 60 / 600 / 0.7)."""
import pytest

from flashsr.train.config import ScheduleConfig
from flashsr.train.schedule import learning_rate

LR = 5e-4


@pytest.mark.parametrize("epoch, expected", [
    (0, 0.0), (30, 2.5e-4), (60, 5e-4),  # linear warm-up over 60 epochs
    (330, 2.5e-4),  # half-way through the cosine: 0.5 * (1 + cos(pi / 2)) = 0.5
    (465, 5e-4 * 0.5 * (1 - 2 ** -0.5)),  # three quarters through the cosine: cos(3 pi / 4) = -1 / sqrt(2)
    (600, 0.0), (650, 0.0),  # the end, and past it (clamped)
])
def test_tulip(epoch, expected):
    cfg = ScheduleConfig("tulip", warmup_epochs=60)
    assert learning_rate(cfg, LR, epoch, 600) == pytest.approx(expected, abs=1e-12)


def test_tulip_min_lr_and_fractional_epochs():
    cfg = ScheduleConfig("tulip", warmup_epochs=2, min_lr=1e-5)
    assert learning_rate(cfg, LR, 0.25, 10) == pytest.approx(LR * 0.125)  # step 1 of 4 in epoch 0 -> epoch 0.25
    assert learning_rate(cfg, LR, 6.0, 10) == pytest.approx(1e-5 + (LR - 1e-5) * 0.5)
    assert learning_rate(cfg, LR, 10.0, 10) == pytest.approx(1e-5)


@pytest.mark.parametrize("epoch, expected", [
    (30, 2.5e-4), (60, 5e-4),  # warm-up, then cycle 0 starts at the peak
    (360, 2.5e-4),  # middle of cycle 0
    (660, 3.5e-4),  # restart: cycle 1 peaks at 0.7 * 5e-4
    (960, 1.75e-4),  # middle of cycle 1
    (1260, 2.45e-4),  # cycle 2 peaks at 0.49 * 5e-4
])
def test_flash_paper(epoch, expected):
    cfg = ScheduleConfig("flash_paper", warmup_epochs=60, restart_epochs=600, restart_decay=0.7)
    assert learning_rate(cfg, LR, epoch, 600) == pytest.approx(expected, abs=1e-12)


def test_flash_paper_just_before_restart_reaches_min_lr():
    cfg = ScheduleConfig("flash_paper", warmup_epochs=60, min_lr=1e-6)
    assert learning_rate(cfg, LR, 659.999999, 2000) == pytest.approx(1e-6, abs=1e-10)


def test_constant():
    cfg = ScheduleConfig("constant", warmup_epochs=4)
    assert learning_rate(cfg, LR, 1.0, 10) == pytest.approx(LR / 4)
    assert [learning_rate(cfg, LR, e, 10) for e in (4, 7.5, 100)] == [LR, LR, LR]
    assert learning_rate(ScheduleConfig("constant", warmup_epochs=0), LR, 0.0, 10) == LR
