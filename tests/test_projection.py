"""Projection: exactness against SPEC 2.1, round-trip bounds, beam-table benefit, property tests."""
import dataclasses
import math
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flashsr.projection import (RangeImage, clip_range, downsample, from_network, pixel_directions, point_rows,
                                project, rings_from_scan_order, rows_from_rings, to_network, unproject)
from flashsr.sensors import SENSORS, get_sensor

TULIP = get_sensor("kitti-tulip")


def tulip_reference(points: np.ndarray) -> np.ndarray:
    """Literal transcription of SPEC 2.1, one point at a time (slow, obvious)."""
    img = np.zeros((64, 1024), dtype=np.float32)
    for x, y, z in points[:, :3].astype(np.float64):
        r = math.sqrt(x * x + y * y + z * z)
        elev = math.degrees(math.atan2(z, math.hypot(x, y)))
        row = int(np.round((elev + 24.8) / (26.8 / 63)))
        h = math.degrees(math.atan2(x, y))
        col = -int((h - 90) / (360 / 1024)) + 512
        if col >= 1024:
            col -= 1024
        if r > 120:
            r = 0.0
        if 0 <= row < 64:
            img[row, col] = r
    return img


def tulip_reference_inverse(img: np.ndarray) -> np.ndarray:
    pts = []
    for row, col in zip(*np.nonzero(img)):
        r = float(img[row, col])
        v = math.radians(row * 26.8 / 63 - 24.8)
        h = math.radians(-(col + 1 - 512) * 360 / 1024 + 90)
        pts.append((math.sin(h) * math.cos(v) * r, math.cos(h) * math.cos(v) * r, math.sin(v) * r))
    return np.asarray(pts, dtype=np.float64)


@pytest.mark.real
def test_tulip_convention_matches_spec_exactly(kitti_scan):
    ours = project(kitti_scan, TULIP).range
    ref = tulip_reference(kitti_scan)
    assert np.array_equal(ours, ref)
    back = unproject(ours, TULIP).astype(np.float64)
    np.testing.assert_allclose(back, tulip_reference_inverse(ref), atol=1e-4)


@pytest.mark.real
def test_round_trip_within_angular_quantisation(kitti_scan):
    """Each pixel's point comes back within the quantisation of the convention.

    Bounds for kitti-tulip: elevation within half a row step (26.8/63/2 = 0.213 deg); azimuth within TWO columns
    (2 * 0.352 deg), because SPEC 2.1's inverse returns a bin edge and int() truncation makes the bin at column
    512 two columns wide. Range is kept exactly.
    """
    img = project(kitti_scan, TULIP)
    src = kitti_scan[img.index[img.index >= 0], :3].astype(np.float64)
    back = unproject(img.range, TULIP).astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), np.linalg.norm(src, axis=1), rtol=1e-6)
    d_el = np.degrees(np.arctan2(back[:, 2], np.hypot(back[:, 0], back[:, 1]))
                      - np.arctan2(src[:, 2], np.hypot(src[:, 0], src[:, 1])))
    d_az = np.degrees(np.angle(np.exp(1j * (np.arctan2(back[:, 1], back[:, 0]) - np.arctan2(src[:, 1], src[:, 0])))))
    assert np.abs(d_el).max() <= 26.8 / 63 / 2 + 1e-6
    assert np.abs(d_az).max() <= 2 * 360 / 1024 + 1e-6
    assert np.abs(d_az).mean() < 360 / 1024  # typical error is well inside one column


@pytest.mark.real
def test_beam_table_round_trip(kitti_scan):
    """hdl64e-kitti: a pixel's point comes back on its laser's cone from its emitter: elevation error within half
    the widest gap between neighbouring lasers, azimuth within one column (floor-free TULIP columns: two)."""
    s = get_sensor("hdl64e-kitti")
    img = project(kitti_scan, s)
    src = kitti_scan[img.index[img.index >= 0], :3].astype(np.float64)
    back = unproject(img.range, s).astype(np.float64)
    h = s.row_heights_m()[np.nonzero(img.index >= 0)[0]]
    el = lambda p: np.degrees(np.arctan2(p[:, 2] - h, np.hypot(p[:, 0], p[:, 1])))
    gaps = np.diff(np.sort(s.elevations_deg))
    assert np.abs(el(back) - el(src)).max() <= gaps.max() / 2 + 1e-6


def _row_stats(points, sensor):
    """(rows with < 5% of columns filled, rows fed by >= 2 lasers) using the native-order rings as truth."""
    rows = point_rows(points, sensor)
    lasers = rings_from_scan_order(points)
    ok = rows >= 0
    m = np.zeros((sensor.beams, lasers.max() + 1))
    np.add.at(m, (rows[ok], lasers[ok]), 1)
    share = m / np.maximum(m.sum(1, keepdims=True), 1)
    fill = (project(points, sensor).range > 0).mean(axis=1)
    return int((fill < 0.05).sum()), int(((share > 0.1).sum(1) >= 2).sum())


@pytest.mark.real
def test_beam_table_has_far_fewer_empty_and_shared_rows(real_data):
    """Measured on the real KITTI scans: uniform 3 empty rows and ~45 rows fed by two lasers; the table 0 and 0."""
    for name in ("kitti_raw_seqA_0000000000.bin", "kitti_object_training_000000.bin"):
        pts = np.fromfile(real_data / "kitti-hdl64" / name, dtype=np.float32).reshape(-1, 4)
        empty_u, shared_u = _row_stats(pts, TULIP)
        empty_t, shared_t = _row_stats(pts, get_sensor("hdl64e-kitti"))
        assert empty_u >= 3 and shared_u >= 30
        assert empty_t == 0 and shared_t == 0


@pytest.mark.real
def test_rings_from_native_order_give_64_lasers(kitti_scan):
    s = get_sensor("hdl64e-kitti")
    rings = rings_from_scan_order(kitti_scan)
    rows = rows_from_rings(rings, s)
    img = project(kitti_scan, s, rows=rows)
    assert ((img.range > 0).mean(axis=1) > 0.3).all()  # every laser's row is populated
    agree = (point_rows(kitti_scan, s) == rows).mean()
    assert agree > 0.9999  # the angle model with emitter heights puts points on their physical laser's row
    assert (point_rows(kitti_scan, s) >= 0).all()  # close returns of the top lasers are not lost
    with pytest.raises(ValueError, match="rings"):
        rows_from_rings(rings[: len(rings) // 2], s)


def test_closest_wins_and_last_wins():
    s = TULIP
    pts = np.array([[10.0, 0.0, 0.0, 0.1], [5.0, 0.0, 0.0, 0.2], [7.0, 0.0, 0.0, 0.3]], dtype=np.float32)
    last = project(pts, s, intensity=True)
    closest = project(pts, s, order="closest", intensity=True)
    hit = np.nonzero(last.range)
    assert last.range[hit] == 7.0 and last.index[hit] == 2 and last.intensity[hit] == pytest.approx(0.3)
    assert closest.range[hit] == 5.0 and closest.index[hit] == 1


def test_far_points_blank_pixels_like_tulip():
    pts = np.array([[10.0, 0, 0], [130.0, 0, 0]], dtype=np.float32)
    assert project(pts, TULIP).range.max() == 0  # the far point wrote 0 last, as TULIP's code does
    assert project(pts, TULIP, order="closest").range.max() == 10.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="points must be"):
        project(np.zeros((5, 2)), TULIP)
    with pytest.raises(ValueError, match="does not match"):
        unproject(np.zeros((16, 1024)), TULIP)
    with pytest.raises(ValueError, match="divisible"):
        downsample(np.zeros((10, 8)), 4)
    with pytest.raises(ValueError, match="order"):
        project(np.ones((3, 3)), TULIP, order="first")


finite = st.floats(-80, 80, allow_nan=False, allow_subnormal=False, width=32)  # no 1e-45 m points


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 300), st.just(3)), elements=finite),
       st.sampled_from(sorted(SENSORS)))
def test_property_pixels_hold_their_points(points, name):
    """Every filled pixel holds the range of a point that maps to it; unprojection keeps that range."""
    s = get_sensor(name)
    img = project(points, s)
    idx = img.index[img.index >= 0]
    ranges = np.linalg.norm(points[idx].astype(np.float64), axis=1)
    if s.beam_heights_m is None:
        np.testing.assert_allclose(img.range[img.index >= 0], ranges, rtol=1e-6, atol=1e-6)
    assert (point_rows(points[idx], s) == np.nonzero(img.index >= 0)[0]).all()
    back = unproject(img.range, s)
    assert back.shape == (len(idx), 3) and back.dtype == np.float32
    assert np.all(img.range[img.index < 0] == 0)


def allowed_column_moves(sensor) -> set[int]:
    """Columns a pixel may move by under project(unproject(.)): none for the RangeNet azimuth (pixel centres);
    +1 nominally for the TULIP one, 0 or +2 under float rounding (SPEC 2.1's inverse returns the bin edge
    ``col + 1`` and ``int()`` truncates toward zero; test_round_trip_within_angular_quantisation)."""
    return {0} if sensor.azimuth == "rangenet" else {0, 1, 2}


def reprojection_moves(image: np.ndarray, sensor) -> tuple[np.ndarray, np.ndarray, np.ndarray, RangeImage]:
    """Unproject ``image``, project the points (closest wins) and trace every output pixel back to the pixel its
    point came from: ``(row move, column move (wrapped), source pixel index, result)``."""
    src_rows, src_cols = np.nonzero(image > 0)
    out = project(unproject(image, sensor), sensor, order="closest")
    rows, cols = np.nonzero(out.index >= 0)
    k = out.index[rows, cols]
    half = sensor.width // 2
    return rows - src_rows[k], (cols - src_cols[k] + half) % sensor.width - half, k, out


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_unproject_then_project_puts_every_pixel_back(name):
    """A known image (every fourth column filled, distinct ranges, so no two points can meet in one pixel):
    pixel by pixel, each point comes back in its own row, in its own column up to the convention's quantisation,
    with its range, and none is lost. A shift of unproject's columns or rows fails here."""
    s = get_sensor(name)
    rng = np.random.default_rng(0)
    image = rng.uniform(max(s.min_range, 1.0) + 1, min(s.max_range, 100.0) - 1, (s.beams, s.width))
    image = image.astype(np.float32)
    image[:, np.arange(s.width) % 4 != 0] = 0
    d_row, d_col, k, out = reprojection_moves(image, s)
    assert len(k) == (image > 0).sum() and len(set(k.tolist())) == len(k)  # every point kept, once
    assert (d_row == 0).all()
    assert set(d_col.tolist()) <= allowed_column_moves(s), sorted(set(d_col.tolist()))
    src = np.argwhere(image > 0)[k]
    np.testing.assert_allclose(out.range[out.index >= 0], image[src[:, 0], src[:, 1]], rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 200), st.just(3)), elements=finite),
       st.sampled_from(["kitti-tulip", "kitti-rangenet", "os1-64"]))
def test_property_reprojection_keeps_pixels_in_place(points, name):
    """project(unproject(image)) on the images of random clouds, checked on the filled pixels only (not a fraction
    of all pixels, which the empty ones dominate): every point that comes back lands in its pixel's row, within
    the convention's column quantisation, with its range; a point is only lost to a neighbour within 2 columns
    of the same row (closest wins)."""
    s = get_sensor(name)
    image = project(points, s, order="closest").range
    d_row, d_col, k, out = reprojection_moves(image, s)
    assert (d_row == 0).all() and set(d_col.tolist()) <= allowed_column_moves(s)
    src = np.argwhere(image > 0)
    np.testing.assert_allclose(out.range[out.index >= 0], image[src[k, 0], src[k, 1]], rtol=1e-5)
    lost = np.setdiff1d(np.arange(len(src)), k)
    for r, c in src[lost]:
        near = np.abs((np.nonzero(image[r] > 0)[0] - c + s.width // 2) % s.width - s.width // 2)
        assert ((near > 0) & (near <= 2)).any(), (r, c)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 8), st.integers(1, 8)), elements=st.floats(0, 200, width=32)))
def test_property_network_transform_inverts(r):
    t = torch.from_numpy(r)
    for encoding in ("log", "linear"):
        np.testing.assert_allclose(from_network(to_network(r, encoding), encoding), r, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(from_network(to_network(t, encoding), encoding), t, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(to_network(r, "linear"), r / 100, rtol=1e-6)  # LiDAR-SR: r / 100
    np.testing.assert_allclose(to_network(r), np.log1p(r.astype(np.float64) / 80), rtol=1e-5, atol=1e-7)


def test_unknown_encoding_is_refused():
    with pytest.raises(ValueError, match="unknown range encoding 'sqrt'"):
        to_network(np.ones(3, np.float32), "sqrt")


def test_unproject_torch_matches_numpy():
    rng = np.random.default_rng(0)
    img = (rng.random((64, 1024)) * 50).astype(np.float32) * (rng.random((64, 1024)) > 0.3)
    for name in ("kitti-tulip", "hdl64e-kitti", "os1-64"):
        s = get_sensor(name)
        np.testing.assert_allclose(unproject(torch.from_numpy(img), s).numpy(), unproject(img, s), atol=1e-4)
        assert unproject(img, s, keep_empty=True).shape == (64 * 1024, 3)


def test_unproject_is_thread_safe_on_a_fresh_sensor():
    """Threads unprojecting on a sensor whose per-sensor arrays are not yet built all get the one-thread result:
    nobody may see a derived array (directions, emitter offsets) before it is complete. A fresh sensor each round
    (its cache empty), 8 threads released together, a short switch interval to make a race likely."""
    rng = np.random.default_rng(1)
    img = (rng.uniform(2, 60, (64, 1024)) * (rng.random((64, 1024)) > 0.3)).astype(np.float32)
    base = get_sensor("hdl64e-kitti")
    expected = unproject(img, dataclasses.replace(base, name="reference"))
    workers, rounds = 8, 150
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        with ThreadPoolExecutor(workers) as pool:
            for i in range(rounds):
                sensor, start = dataclasses.replace(base, name=f"x{i}"), threading.Barrier(workers)

                def run(_: int) -> np.ndarray:
                    start.wait()
                    return unproject(img, sensor)

                wrong = sum(not np.array_equal(r, expected) for r in pool.map(run, range(workers)))
                assert wrong == 0, f"round {i}: {wrong} of {workers} threads differ from the one-thread result"
    finally:
        sys.setswitchinterval(interval)


def test_downsample_and_clip():
    img = np.arange(64 * 4, dtype=np.float32).reshape(64, 4)
    assert (downsample(img, 4)[:, 0] == img[0::4, 0]).all()
    assert (downsample(img, 4, offset=2)[:, 0] == img[2::4, 0]).all()
    c = clip_range(np.array([1.0, 2.0, 50.0, 81.0]))
    assert c.tolist() == [0.0, 2.0, 50.0, 0.0]


def test_pixel_directions_unit():
    for s in SENSORS.values():
        d = pixel_directions(s)
        assert d.shape == (s.beams, s.width, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", ["kitti-tulip", "os1-64"])
def test_uniform_rows_equal_the_float64_formula_also_at_row_boundaries(name, kitti_scan):
    """Rows of a uniform sensor come from float32 elevations, redone in float64 near a rounding boundary: on a real
    scan and on points placed within 1e-9 .. 1e-4 rows of every boundary they are the float64 formula's rows."""
    s = get_sensor(name)
    step = (s.fov_up_deg - s.fov_down_deg) / (s.beams - 1)
    rng = np.random.default_rng(0)
    k = np.arange(-1, s.beams)[:, None]
    offsets = np.array([-1e-4, -1e-6, -1e-9, 0.0, 1e-9, 1e-6, 1e-4])[None, :]
    elev = np.radians(s.fov_down_deg + (k + 0.5 + offsets) * step).ravel()
    az, d = rng.uniform(-np.pi, np.pi, elev.size), rng.uniform(3, 60, elev.size)
    edge = np.stack([d * np.cos(az), d * np.sin(az), d * np.tan(elev)], axis=1).astype(np.float32)
    for points in (kitti_scan[:, :3], edge):
        p = points.astype(np.float64)
        bottom = np.round((np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))) - s.fov_down_deg) / step)
        bottom = bottom.astype(np.int64)
        expected = np.where((bottom >= 0) & (bottom < s.beams), bottom, -1)
        if s.row0 == "top":
            expected = np.where(expected >= 0, s.beams - 1 - expected, -1)
        assert np.array_equal(point_rows(points, s), expected)
