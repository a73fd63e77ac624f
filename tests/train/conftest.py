"""Fixtures for the training tests: a tiny sensor (16 x 64), a few drives of synthetic range images, a config."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

TINY_SENSOR = {"name": "tiny16", "beams": 16, "width": 64, "fov_up_deg": 2.0, "fov_down_deg": -24.8}


def write_frames(root: Path, drives: int = 4, frames: int = 4, seed: int = 0) -> Path:
    """``root/driveD/NNN.npy``: smooth (16, 64) range images in metres with a few empty pixels."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:16, 0:64].astype(np.float32)
    for d in range(drives):
        (root / f"drive{d}").mkdir(parents=True, exist_ok=True)
        for f in range(frames):
            phase, scale = rng.uniform(0, 2 * np.pi), rng.uniform(5, 30)
            image = 4 + scale * (1 + np.sin(cols / 64 * 4 * np.pi + phase)) * (1 + rows / 16)
            image[rng.random(image.shape) < 0.05] = 0
            np.save(root / f"drive{d}" / f"{f:03d}.npy", image.astype(np.float32))
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return write_frames(tmp_path_factory.mktemp("tiny_data"))


def tiny_config(root: Path, out_dir: Path, **train: Any) -> dict[str, Any]:
    """A config dict for ``lidarsr_tiny`` on ``root`` that trains in about a second."""
    return {
        "model": {"name": "lidarsr_tiny"},
        "data": {"root": str(root), "split": [0.5, 0.25, 0.25], "sensor": dict(TINY_SENSOR), "range_window": [2, 80],
                 "augment": {"crop_width": 32}, "batch_size": 2, "workers": 0},
        "optim": {"lr": 1e-3},
        "schedule": {"name": "tulip", "warmup_epochs": 1},
        "train": {"out_dir": str(out_dir), "epochs": 3, "log_every": 1, "tensorboard": False, **train},
    }
