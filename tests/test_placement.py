"""Placement of predicted points (``Upsampler.placement``): on the pixel grid or at the measured azimuths."""
import numpy as np
import pytest

from flashsr.cli import main
from flashsr.infer import PLACEMENTS, Upsampler, bracket_azimuths, keep_rows, merge_points
from flashsr.io import read_scan
from flashsr.projection import point_columns, project
from flashsr.sensors import get_sensor

SENSOR = get_sensor("kitti-tulip")


def _slow_bracket_azimuths(points: np.ndarray, index: np.ndarray, factor: int, offset: int) -> np.ndarray:
    """:func:`bracket_azimuths` pixel by pixel, the obvious way."""
    h, w = index.shape
    out = np.full((factor * h, w), np.nan)
    for row in range(factor * h):
        k, r = divmod(row - offset, factor)
        if row < offset or r == 0 or k >= h - 1:
            continue
        for col in range(w):
            angles = [np.arctan2(float(points[i, 1]), float(points[i, 0])) for i in (index[k, col], index[k + 1, col]) if i >= 0]
            if angles:
                out[row, col] = np.arctan2(np.sum(np.sin(angles)), np.sum(np.cos(angles)))
    return out


@pytest.mark.parametrize("offset", [0, 1, 3])
def test_bracket_azimuths_match_a_slow_reference(offset):
    rng = np.random.default_rng(offset)
    h, w, factor = 5, 7, 4
    points = rng.normal(size=(40, 3)).astype(np.float32)
    index = np.where(rng.random((h, w)) < 0.3, -1, rng.integers(0, len(points), (h, w)))
    got = bracket_azimuths(points, index, factor, offset)
    want = _slow_bracket_azimuths(points, index, factor, offset)
    assert np.array_equal(np.isnan(got), np.isnan(want)) and (~np.isnan(got)).sum() > 20
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], atol=1e-12)


def test_an_empty_scan_has_no_bracket_azimuths():
    assert np.isnan(bracket_azimuths(np.zeros((0, 4), np.float32), np.full((4, 8), -1), 4)).all()
    assert Upsampler.from_name("bilinear_skip").upsample(np.zeros((0, 4), np.float32)).shape == (0, 5)


def test_measured_placement_moves_predicted_points_in_azimuth_only(kitti_scan):
    """Same points in the same order; the measured ones bit-exact; each predicted point keeps its range, height and
    horizontal distance, and moves to its bracket's measured azimuth, which lies in the pixel's own column."""
    up = Upsampler.load("bilinear_skip")
    points = keep_rows(kitti_scan, SENSOR, 4)
    low = project(points, SENSOR.low_res(4))
    pred = up.predict(low.range).range[0]
    confidence = np.ones_like(pred)
    grid = merge_points(points, pred, confidence, None, SENSOR, 4)
    placed = merge_points(points, pred, confidence, None, SENSOR, 4, index=low.index)
    n = len(points)
    assert grid.shape == placed.shape and np.array_equal(grid[:n], placed[:n])
    g, p = grid[n:, :3].astype(np.float64), placed[n:, :3].astype(np.float64)
    assert np.array_equal(g[:, 2], p[:, 2])
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), np.hypot(g[:, 0], g[:, 1]), rtol=1e-6)
    rows, cols = np.nonzero(np.where(np.arange(SENSOR.beams)[:, None] % 4 != 0, pred, 0) > 0)
    want = bracket_azimuths(points, low.index, 4)[rows, cols]
    np.testing.assert_allclose(np.arctan2(p[:, 1], p[:, 0]), want, atol=1e-5)
    same_column = point_columns(p[:, 0], p[:, 1], SENSOR) == cols
    assert same_column.mean() > 0.999 and (point_columns(g[:, 0], g[:, 1], SENSOR) == cols).mean() < 0.9


def test_the_placement_follows_the_policy_unless_set(kitti_scan):
    up = Upsampler.load("bilinear_skip")
    assert up.placement is None and up.placement_of() == "measured"
    assert up.placement_of("all") == "grid" and up.placement_of(0.5) == "measured"
    up.keep = "all"
    assert up.placement_of() == "grid"
    up.placement = "measured"
    assert up.placement_of() == "measured" == up.placement_of("all")
    with pytest.raises(ValueError, match="placement must be one of"):
        up.placement = "centre"
    assert set(PLACEMENTS) == {"grid", "measured"}
    up.keep, up.placement = "confident", None
    n = len(keep_rows(kitti_scan, SENSOR, 4))
    default = up.upsample(kitti_scan, drop_beams=4)
    up.placement = "grid"
    grid = up.upsample(kitti_scan, drop_beams=4)
    assert default.shape == grid.shape and np.array_equal(default[:n], grid[:n])
    assert not np.array_equal(default[n:, :2], grid[n:, :2]) and np.array_equal(default[n:, 2:], grid[n:, 2:])


def test_the_placement_option_of_the_cli_gives_the_api_output(kitti_scan, tmp_path):
    src = tmp_path / "scan.bin"
    keep_rows(kitti_scan, SENSOR, 4).tofile(src)
    up = Upsampler.load("bilinear_skip")
    for flag in (None, "grid", "measured"):
        out = tmp_path / str(flag)
        assert main(["upsample", str(src), "-o", str(out), "--model", "bilinear_skip"]
                    + ([] if flag is None else ["--placement", flag])) == 0
        up.placement = flag
        want = up.upsample(read_scan(src))
        np.testing.assert_array_equal(read_scan(out / "scan.bin"), want[:, :4])  # .bin: KITTI x, y, z, i
    assert main(["upsample", str(src), "-o", str(tmp_path / "bad"), "--placement", "centre"]) == 2
