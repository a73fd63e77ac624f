"""benchmarks/score_output.py: the cloud protocol scores a cloud against its full scan."""
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_cloud_protocol_scores_the_points_themselves(kitti_scan):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from score_output import cloud_scores
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    same = cloud_scores(kitti_scan, kitti_scan)
    assert same["cd"] == 0 and same["iou"] == 1 and same["f1"] == 1 and same["n"] == len(kitti_scan)
    assert np.isnan(same["mae"])
    half = cloud_scores(kitti_scan[::2], kitti_scan)
    assert half["precision"] == 1 and half["recall"] < 1 and half["cd"] > 0 and half["n"] == len(kitti_scan[::2])
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), np.arange(3.0)), -1).reshape(-1, 3)
    moved = grid + [0.3, 0.0, 0.0]  # every nearest neighbour is the point's own original (1 m apart)
    assert cloud_scores(moved, grid)["cd"] == pytest.approx(2 * 0.3 ** 2)
