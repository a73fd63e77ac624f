"""Error by surface class (:mod:`flashsr.surface`): classes against a slow obvious loop, statistics against a loop
and a hand-made image where the prediction is linear interpolation, pooling over frames, the histogram median,
bad input, and the linear baseline on a real KITTI scan."""
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from flashsr.metrics import UndefinedMetricWarning
from flashsr.surface import (CLASSES, EDGE_MIN, SMOOTH_MAX, WITHIN_FRACTION, SurfaceStats, format_medians,
                             surface_classes, surface_stats)


# --- slow references ---------------------------------------------------------------------------------------------

def slow_classes(gt, factor, offset):
    """One pixel at a time, straight from the definition."""
    h, w = gt.shape
    measured = list(range(offset, h, factor))
    out = np.full((h, w), -1, dtype=np.int8)
    for i in range(h):
        below = [r for r in measured if r < i]
        above = [r for r in measured if r > i]
        if i in measured or not below or not above:
            continue
        a, b = max(below), min(above)
        for j in range(w):
            g, ra, rb = float(gt[i, j]), float(gt[a, j]), float(gt[b, j])
            if g <= 0 or ra <= 0 or rb <= 0:
                continue
            jump = abs(ra - rb) / min(ra, rb)
            out[i, j] = 0 if jump < SMOOTH_MAX else 2 if jump > EDGE_MIN else 1
    return out


def slow_stats(pred, gt, factor, offset, window=(2.0, 80.0)):
    classes = slow_classes(gt, factor, offset)
    errors = {c: [] for c in CLASSES}
    within = {c: 0 for c in CLASSES}
    for (i, j), k in np.ndenumerate(classes):
        if k < 0:
            continue
        p, g = float(pred[i, j]), float(gt[i, j])
        p = p if window[0] <= p <= window[1] else 0.0
        errors[CLASSES[k]].append(abs(p - g))
        within[CLASSES[k]] += abs(p - g) <= WITHIN_FRACTION * g
    total = sum(len(e) for e in errors.values())
    return {c: {"n": len(e), "fraction": len(e) / total, "median_abs_m": float(np.median(e)),
                "mean_abs_m": sum(e) / len(e), "within_1pct": within[c] / len(e)} for c, e in errors.items() if e}


# --- strategies --------------------------------------------------------------------------------------------------

# ranges with repeats and values on the class boundaries (100 vs 102 is a jump of exactly 2 %, 100 vs 110 10 %);
# float32 values only: newer hypothesis refuses an element that the array's dtype cannot hold exactly
value = st.one_of(st.floats(0.5, 90, width=32),
                  st.sampled_from([0.0, 0.0, float(np.float32(1.9)), 100.0, 102.0, 110.0, 98.0, 50.0]))


@st.composite
def image_and_rows(draw):
    factor = draw(st.integers(1, 4))
    offset = draw(st.integers(0, factor - 1))
    h = factor * draw(st.integers(1, 4))
    gt = draw(arrays(np.float32, (h, draw(st.integers(1, 6))), elements=value))
    return gt, factor, offset


# --- classes -----------------------------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(image_and_rows())
def test_classes_match_slow_reference(case):
    gt, factor, offset = case
    got = surface_classes(gt, factor, offset)
    assert got.dtype == np.int8 and got.shape == gt.shape
    np.testing.assert_array_equal(got, slow_classes(gt, factor, offset))
    np.testing.assert_array_equal(surface_classes(torch.from_numpy(gt), factor, offset), got)


def test_class_boundaries_and_unclassified_rows():
    """Rows 0 and 4 measured: 2 % exactly is mid, 10 % exactly is mid, above 10 % edge; row 4 is measured and
    rows 5-7 (above the last measured row) have no upper bracket; an invalid bracket or GT pixel is -1."""
    gt = np.full((8, 6), 50.0)
    gt[0] = [100, 100, 100, 100, 0, 100]
    gt[4] = [101.99, 102, 110, 110.01, 100, 100]
    gt[2, 5] = 0
    got = surface_classes(gt, 4)
    assert got[1:4, :5].tolist() == [[0, 1, 1, 2, -1]] * 3
    assert got[1:4, 5].tolist() == [0, -1, 0]
    assert (got[[0, 4, 5, 6, 7]] == -1).all()
    assert (surface_classes(gt[::-1].copy(), 4, offset=3)[[3, 7]] == -1).all()  # offset 3: rows 3, 7 measured
    assert (surface_classes(gt, 1) == -1).all()  # every row measured


# --- statistics --------------------------------------------------------------------------------------------------

def linear_image():
    """8 x 6, rows 0 and 4 measured, prediction = linear interpolation in metres between them; the GT of rows 1-3
    is that line plus known deltas, so every |error| is a delta (or the full range of a blanked pixel)."""
    r0 = np.array([10.0, 20.0, 10.0, 0.0, 1.6, 30.0])
    r4 = np.array([10.1, 21.0, 20.0, 25.0, 1.6, 36.0])  # jumps: 1 % smooth, 5 % mid, 100 % edge, -, 0 smooth, 20 % edge
    t = np.array([0.25, 0.5, 0.75])[:, None]
    line = r0 + (r4 - r0) * t  # rows 1-3
    delta = np.array([[0.05, 0.1, -2.5, 0, 0, 0.3],
                      [-0.2, 0.3, 0.0, 0, 0, 0.3],
                      [0.0, -0.1, 2.5, 0, 0, 0.3]])
    gt = np.full((8, 6), 40.0)  # rows 5-7: not classified whatever the prediction
    gt[0], gt[4], gt[1:4] = r0, r4, line + delta
    gt[1:4, 3] = 25.0
    gt[2, 4] = 0.0  # invalid GT: not classified
    pred = np.zeros_like(gt)
    pred[0], pred[4], pred[1:4] = r0, r4, line  # column 4: 1.6 m is below the 2 m window -> 0 -> error 1.6 m
    return pred, gt


def test_linear_interpolation_known_stats():
    pred, gt = linear_image()
    got = surface_stats(pred, gt, 4)
    smooth = [0.05, 0.2, 0.0, 1.6, 1.6]  # within 1 %: 0.05 <= 0.10075, 0.0
    mid = [0.1, 0.3, 0.1]  # within: 0.1 <= 0.2035, 0.1 <= 0.2065; 0.3 > 0.205
    edge = [2.5, 0.0, 2.5, 0.3, 0.3, 0.3]  # within: 0.0 and the three 0.3 (GT 31.8, 33.3, 34.8)
    want = {"smooth": (5, 0.2, sum(smooth) / 5, 2 / 5), "mid": (3, 0.1, 0.5 / 3, 2 / 3),
            "edge": (6, 0.3, sum(edge) / 6, 4 / 6)}
    for name, (n, median, mean, within) in want.items():
        row = got[name]
        assert row["n"] == n and row["fraction"] == n / 14 and row["median_exact"]
        assert row["median_abs_m"] == pytest.approx(median, rel=1e-7, abs=1e-12)  # kept as float32
        assert row["mean_abs_m"] == pytest.approx(mean, abs=1e-12)
        assert row["within_1pct"] == within
    assert format_medians(got) == "smooth 0.200, mid 0.100, edge 0.300 m"
    # torch tensors give the same; the histogram median is within its 0.1 % bins
    assert surface_stats(torch.from_numpy(pred), torch.from_numpy(gt), 4) == got
    hist = SurfaceStats(exact_limit=0)
    hist.add(pred, gt, 4)
    for name, row in hist.result().items():
        assert not row["median_exact"]
        assert row["median_abs_m"] == pytest.approx(got[name]["median_abs_m"], rel=1e-3, abs=1e-4)
        assert {k: row[k] for k in ("n", "mean_abs_m", "within_1pct")} == pytest.approx(
            {k: got[name][k] for k in ("n", "mean_abs_m", "within_1pct")})


@settings(max_examples=200, deadline=None)
@given(image_and_rows(), st.data())
def test_stats_match_slow_reference(case, data):
    gt, factor, offset = case
    pred = data.draw(arrays(np.float32, gt.shape, elements=value))
    want = slow_stats(pred, gt, factor, offset)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedMetricWarning)
        got = surface_stats(pred, gt, factor, offset)
    for name in CLASSES:
        if name not in want:
            assert got[name]["n"] == 0 and math.isnan(got[name]["median_abs_m"])
            continue
        assert {k: got[name][k] for k in want[name]} == pytest.approx(want[name], rel=1e-6, abs=1e-6)


@pytest.mark.filterwarnings("ignore::flashsr.metrics.UndefinedMetricWarning")  # the empty classes
def test_pooling_is_over_pixels_not_frames():
    """Two frames: the pooled median is the median of all their pixels, not the mean of the frames' medians."""
    rng = np.random.default_rng(0)
    frames = []
    for scale in (0.01, 1.0):
        gt = rng.uniform(20, 21, (16, 32))
        gt[::4] = 20.0  # equal brackets: every predicted pixel is smooth
        frames.append((gt + rng.normal(0, scale, gt.shape) * (np.arange(16) % 4 != 0)[:, None], gt))
    pooled = SurfaceStats()
    for pred, gt in frames:
        pooled.add(pred, gt, 4)
    err = np.concatenate([np.abs(p - g)[surface_classes(g, 4) == 0] for p, g in frames])
    got = pooled.result()["smooth"]
    assert got["n"] == len(err) == 2 * 9 * 32  # rows 13-15 lie above the last measured row
    assert got["median_abs_m"] == pytest.approx(np.median(err), rel=1e-6)
    assert got["mean_abs_m"] == pytest.approx(err.mean(), rel=1e-9)
    per_frame = [surface_stats(p, g, 4)["smooth"]["median_abs_m"] for p, g in frames]
    assert abs(np.mean(per_frame) - got["median_abs_m"]) > 0.1  # a different number


@pytest.mark.filterwarnings("ignore::flashsr.metrics.UndefinedMetricWarning")  # the empty classes
@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0, 200), min_size=1, max_size=300), st.integers(0, 50))
def test_histogram_median_within_bin_width(errors, limit):
    """Past ``exact_limit`` pixels the median comes from 0.1 % bins: off by at most 0.1 % plus 0.1 mm."""
    n = len(errors)
    gt = np.zeros((4 * (n + 1), 1))  # one column; measured rows 0, 4, ... at 500 m, one classified pixel between
    gt[::4], gt[1:-4:4] = 500.0, 400.0
    pred = gt.copy()
    pred[1:-4:4, 0] = 400.0 - np.asarray(errors)
    stats = SurfaceStats(exact_limit=limit)
    stats.add(pred, gt, 4, range_window=(0.0, 1000.0))
    got = stats.result()["smooth"]
    true = np.abs(pred - gt)[1:-4:4, 0]
    assert got["n"] == n and got["median_exact"] == (n <= limit)
    assert abs(got["median_abs_m"] - np.median(true)) <= 1e-3 * np.median(true) + 1e-4 + 1e-12


def test_empty_class_is_nan_with_warning():
    gt = np.full((8, 4), 30.0)
    with pytest.warns(UndefinedMetricWarning):
        got = surface_stats(gt, gt, 4)
    assert got["smooth"]["n"] == 12 and got["smooth"]["median_abs_m"] == 0.0 and got["smooth"]["within_1pct"] == 1
    assert got["edge"]["n"] == 0 and math.isnan(got["edge"]["mean_abs_m"]) and math.isnan(got["edge"]["within_1pct"])
    assert format_medians(got) == "smooth 0.000, mid n/a, edge n/a m"


@pytest.mark.parametrize("call, match", [
    (lambda g: surface_classes(g[0], 4), r"\(H, W\)"),
    (lambda g: surface_classes(g, 3), "factor"),
    (lambda g: surface_classes(g, 4, offset=4), "offset"),
    (lambda g: surface_stats(g[:4], g, 4), "shape"),
    (lambda g: surface_stats(np.where(g > 0, np.nan, g), g, 4), "NaN"),
])
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call(np.full((8, 4), 10.0))


# --- real data ---------------------------------------------------------------------------------------------------

@pytest.mark.real
def test_real_scan_linear_baseline(real_data):
    """``bilinear`` (linear in metres) on a real KITTI scan: smooth surfaces are easy (median |error| < 0.1 m),
    edges hard; every class has pixels."""
    from flashsr.data import load_range_image
    from flashsr.evaluate import predict
    from flashsr.infer import Upsampler
    from flashsr.sensors import get_sensor

    sensor = get_sensor("kitti-tulip")
    gt = torch.from_numpy(load_range_image(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", sensor))
    up = Upsampler.load("bilinear", sensor=sensor)
    pred, _ = predict(up, gt)
    got = surface_stats(pred, gt, up.factor, up.offset)
    assert all(got[c]["n"] > 1000 for c in CLASSES)
    assert sum(got[c]["fraction"] for c in CLASSES) == pytest.approx(1.0)
    assert got["smooth"]["median_abs_m"] < 0.1
    assert got["smooth"]["median_abs_m"] < got["edge"]["median_abs_m"]
    assert got["smooth"]["within_1pct"] > got["edge"]["within_1pct"]
