"""Shared fixtures. Real scans are found through ``FLASHSR_REAL_DATA`` (default ``../shared/data/real`` next to the
repository); tests that need them skip with a reason when the folder is absent (a user's clone), and CI sets
``FLASHSR_REQUIRE_REAL_DATA=1`` (see .ci/run) so that a missing folder fails there instead of skipping."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def real_data_root() -> Path:
    return Path(os.environ.get("FLASHSR_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Folder of real scans (``kitti-hdl64/``, ``nuscenes-hdl32/``, ...)."""
    root = real_data_root()
    if not (root / "kitti-hdl64").is_dir():
        if os.environ.get("FLASHSR_REQUIRE_REAL_DATA") == "1":
            pytest.fail(f"real data required but not found at {root} (set FLASHSR_REAL_DATA)")
        pytest.skip(f"real scans not found at {root}; set FLASHSR_REAL_DATA to the shared/data/real folder")
    return root


@pytest.fixture(scope="session")
def kitti_scan(real_data: Path) -> np.ndarray:
    """A real KITTI raw scan in native order, ``(N, 4)`` float32."""
    return np.fromfile(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", dtype=np.float32).reshape(-1, 4)


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    np.random.seed(0)
    yield
