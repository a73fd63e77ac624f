"""Confidence of predicted points, the output policy (keep, field of view, range) and API/CLI parity."""
import numpy as np
import pytest
import torch

from flashsr.cli import main
from flashsr.confidence import (BEYOND, DEFAULT_TABLE, JUMP_EDGES, KINDS, MEASURED, OPEN, SMOOTH, ConfidenceTable,
                                bracket_kind, calibrate, departs_from, ground_brackets, ground_level,
                                near_ground)
from flashsr.infer import Upsampler, keep_rows
from flashsr.io import ScanFileError, read_scan
from flashsr.models import create_model
from flashsr.projection import project, unproject
from flashsr.sensors import get_sensor

SENSOR = get_sensor("kitti-tulip")


def _slow_kind(low: np.ndarray, factor: int, offset: int) -> np.ndarray:
    """:func:`bracket_kind` pixel by pixel, the obvious way."""
    h, w = low.shape
    out = np.zeros((h * factor, w), np.int8)
    for row in range(h * factor):
        for col in range(w):
            k, r = divmod(row - offset, factor)
            if r == 0 and 0 <= k < h:
                out[row, col] = MEASURED
            elif row < offset or k >= h - 1:
                out[row, col] = BEYOND
            else:
                a, b = low[k, col], low[k + 1, col]
                if a <= 0 or b <= 0:
                    out[row, col] = OPEN
                else:
                    jump = abs(a - b) / min(a, b)
                    out[row, col] = sum(jump >= e for e in JUMP_EDGES[1:])
    return out


@pytest.mark.parametrize("factor,offset", [(4, 0), (4, 2), (2, 1), (3, 0)])
def test_bracket_kind_matches_the_slow_reference(factor, offset):
    rng = np.random.default_rng(factor * 10 + offset)
    low = rng.choice([0.0, 5.0, 5.2, 6.0, 9.0, 20.0, 50.0], size=(5, 7)).astype(np.float32)
    assert np.array_equal(bracket_kind(low, factor, offset), _slow_kind(low, factor, offset))


def test_confidence_is_one_on_measured_rows_and_the_table_elsewhere():
    low = np.array([[10.0, 10.0, 0.0], [10.2, 30.0, 10.0]], np.float32)
    agree = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)
    table = ConfidenceTable(agree=agree, depart=tuple(v / 2 for v in agree))
    interp = np.full((8, 3), 10.0, np.float32)
    pred = interp.copy()
    pred[1:4, 0] = 10.1  # within 3 %: agrees
    pred[1:4, 1] = 20.0  # departs
    conf = table.lookup(bracket_kind(low, 4), departs_from(pred, interp))
    assert conf.shape == (8, 3) and (conf[0::4] == 1).all()
    assert np.allclose(conf[1:4, 0], 0.9) and np.allclose(conf[1:4, 1], 0.15)  # jump 0.02 agreeing, 2.0 departing
    assert np.allclose(conf[1:4, 2], 0.2) and np.allclose(conf[5:], 0.1)  # open bracket, beyond the last row
    assert departs_from(np.array([0.0, 5.0]), np.array([5.0, 0.0])).all()  # only one of them has a return


def test_calibrate_counts_right_points_per_kind():
    low = np.array([[10.0, 10.0], [10.2, 30.0]], np.float32)
    pred = np.zeros((8, 2), np.float32)
    pred[1:4] = [[10.1, 20.0]] * 3  # smooth column right, edge column wrong
    truth = pred.copy()
    truth[1:4, 1] = 30.0
    table, counts = calibrate([(low, pred, pred, truth)], 4, min_count=1)
    assert table.agree[0] == 1.0 and table.agree[len(JUMP_EDGES) - 1] == 0.0
    assert counts["jump>=0.0 agree"] == 3 == counts["jump>=1.0 agree"] and counts["jump>=0.0 depart"] == 0
    assert table.depart == table.agree  # never seen departing: the agree values


def test_default_table_is_calibrated_on_the_real_kitti_scans_within_a_tolerance(real_data):
    """The simulated calibration predicts the share of right points on real scans: per kind with enough points,
    the table's value is within 0.15 of the share measured on the 7 real KITTI scans."""
    up = Upsampler.load("bilinear_skip")
    hits, seen = np.zeros(KINDS), np.zeros(KINDS)
    for path in sorted((real_data / "kitti-hdl64").glob("*.bin")):
        points = read_scan(path)
        low = project(keep_rows(points, SENSOR, 4), SENSOR.low_res(4)).range
        truth = project(points, SENSOR).range
        pred = up.predict(low, keep="all").range[0]
        kind = bracket_kind(low, 4)
        predicted = (pred > 0) & (kind != MEASURED)
        right = predicted & (truth > 0) & (np.abs(pred - truth) < DEFAULT_TABLE.tolerance_m)
        seen += np.bincount(kind[predicted], minlength=len(seen))
        hits += np.bincount(kind[right], minlength=len(seen))
    values = np.array(DEFAULT_TABLE.agree)
    enough = seen > 2000
    assert enough.sum() >= 6
    assert np.abs(values[enough] - hits[enough] / seen[enough]).max() < 0.15


def test_keep_all_is_the_unfiltered_prediction_and_the_default_a_subset(kitti_scan):
    """``keep="all"`` emits every prediction in 2-80 m (the output before the policy existed: the merge of the
    unfiltered image), the default policy a subset with confidence >= the threshold (or on ground brackets,
    ``tulip_tiny``'s ``ground_brackets``) and no row outside the measured ones."""
    up = Upsampler.load("tulip_tiny")
    low_points = keep_rows(kitti_scan, SENSOR, 4)
    low = project(low_points, SENSOR.low_res(4)).range
    raw = up.predict_raw(torch.from_numpy(low[None]))[0][0].numpy()
    image = np.where((raw >= 2) & (raw <= 80), raw, 0)
    image[0::4] = 0
    new = unproject(image, SENSOR)
    out_all = up.upsample(kitti_scan, drop_beams=4, keep="all")
    assert np.array_equal(out_all[:len(low_points), :4], low_points)
    assert np.array_equal(out_all[len(low_points):, :3], new)  # bit for bit: the output before the policy
    out = up.upsample(kitti_scan, drop_beams=4)
    predicted = out[len(low_points):]
    assert len(predicted) < len(new) and (predicted[:, -1] >= 0.7).mean() > 0.9
    up.ground_brackets = False
    assert (up.upsample(kitti_scan, drop_beams=4)[len(low_points):, -1] >= 0.7).all()
    elev = np.degrees(np.arctan2(predicted[:, 2], np.hypot(predicted[:, 0], predicted[:, 1])))
    top = SENSOR.low_res(4).row_elevations_deg().max()
    assert elev.max() <= top + 1e-3 < np.degrees(np.arctan2(new[:, 2], np.hypot(new[:, 0], new[:, 1]))).max()


def test_range_option_bounds_the_predicted_points(kitti_scan):
    up = Upsampler.load("bilinear_skip")
    up.valid_range = (5.0, 30.0)
    out = up.upsample(kitti_scan, drop_beams=4, keep="all")
    n = len(keep_rows(kitti_scan, SENSOR, 4))
    dist = np.linalg.norm(out[n:, :3], axis=1)
    assert len(dist) and dist.min() >= 5.0 - 1e-3 and dist.max() <= 30.0 + 1e-3
    with pytest.raises(ValueError, match="0 <= MIN < MAX"):
        Upsampler(create_model("bilinear"), valid_range=(10.0, 5.0))


def test_the_valid_range_comes_from_the_option_the_model_or_the_sensor():
    """``--range`` first, then the model's training window (the shipped models: 2-80 m), else the sensor's own
    range: an Ouster measures from close by, so an interpolation on it is not cut at 2 m."""
    ouster = get_sensor("os1-64-1024")
    assert Upsampler.load("tulip_tiny").output_range() == (2.0, 80.0)
    up = Upsampler.load("bilinear_skip", sensor=ouster)
    assert up.output_range() == (ouster.min_range or 0.5, ouster.max_range) and up.output_range()[0] < 2.0
    low = np.full((16, 1024), 1.0, np.float32)  # a wall 1 m away
    assert (up.predict(low, keep="all", sensor=ouster).range[0][1:61] > 0).all()
    up.valid_range = (2.0, 80.0)
    assert (up.predict(low, keep="all", sensor=ouster).range[0][1:61:4] == 0).all()


def test_api_refuses_what_the_cli_refuses(real_data, kitti_scan, tmp_path, capsys):
    """A high-res scan without drop_beams and a scan of another sensor: refused by Upsampler.upsample exactly as
    by flashsr upsample (which skips the file with the same reason)."""
    up = Upsampler.load("tulip_tiny")
    with pytest.raises(ScanFileError, match="full-resolution"):
        up.upsample(kitti_scan)
    vlp = read_scan(real_data / "velodyne-vlp16" / "vlp16_example_frame0.bin", columns=5)
    with pytest.raises(ScanFileError, match="outside the vertical field of view"):
        up.upsample(vlp[:, :4])
    for path, why in ((real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", "full-resolution"),):
        assert main(["upsample", str(path), "-o", str(tmp_path / "o"), "--model", "tulip_tiny"]) == 2
        assert why in capsys.readouterr().err  # the only scan refused: a mistake, one line on stderr


def test_keep_and_range_options_are_checked(kitti_scan, tmp_path, capsys):
    src = tmp_path / "scan.bin"
    keep_rows(kitti_scan, SENSOR, 4).tofile(src)
    for bad in (["--keep", "some"], ["--keep", "1.5"], ["--range", "9", "3"], ["--ground-margin", "-1"],
                ["--ground-margin", "low"]):
        assert main(["upsample", str(src), "-o", str(tmp_path / "o"), "--model", "bilinear_skip", *bad]) == 2
        assert capsys.readouterr().err.startswith("error: --")
    assert main(["upsample", str(src), "-o", str(tmp_path / "o"), "--model", "bilinear_skip", "--format", "ply",
                 "--keep", "0.5", "--range", "3", "40"]) == 0
    out = read_scan(tmp_path / "o" / "scan.ply")
    assert out.shape[1] == 5 and (out[:, 4] >= 0.5).all()  # x, y, z, intensity, confidence


@pytest.mark.parametrize("fmt", ["npy", "pcd", "ply", "las"])
def test_every_scan_format_carries_the_confidence(kitti_scan, tmp_path, fmt):
    src = tmp_path / "scan.bin"
    low = keep_rows(kitti_scan, SENSOR, 4)
    low.tofile(src)
    assert main(["upsample", str(src), "-o", str(tmp_path / "o"), "--model", "bilinear_skip", "--format", fmt]) == 0
    out = tmp_path / "o" / f"scan.{fmt}"
    expected = Upsampler.load("bilinear_skip").upsample(low)
    if fmt == "las":
        import laspy

        got = np.asarray(laspy.read(out)["confidence"])
    else:
        got = read_scan(out)[:, -1]
    assert np.array_equal(got, expected[:, -1]) and (got[:len(low)] == 1).all() and (got[len(low):] < 1).any()


def test_ground_level_is_found_whatever_the_mounting_height():
    """A robot's sensor 0.5 m up and a car's 1.73 m up: the ground level comes from the points (the lowest large
    surface 3-30 m around), not from a mounting height; too few points say so (None)."""
    rng = np.random.default_rng(0)
    for height in (0.5, 1.73):
        ground = np.column_stack([rng.uniform(-30, 30, (4000, 2)), rng.normal(-height, 0.02, 4000)])
        wall = np.column_stack([np.full(3000, 8.0), rng.uniform(-10, 10, 3000), rng.uniform(-height, 4, 3000)])
        assert ground_level(np.concatenate([ground, wall])) == pytest.approx(-height, abs=0.05)
    assert ground_level(np.zeros((50, 3))) is None


def test_near_ground_marks_the_pixels_low_above_the_measured_ground():
    sensor = get_sensor("kitti-tulip")
    elev = np.radians(sensor.row_elevations_deg())
    image = np.where(elev[:, None] < -0.02, 1.73 / np.sin(-np.minimum(elev, -1e-3))[:, None], 20.0)
    image = np.broadcast_to(np.clip(image, 0, 80), (sensor.beams, sensor.width)).astype(np.float32)
    near = near_ground(image[None], sensor, 4, margin_m=0.3)[0]
    z = unproject(image, sensor, keep_empty=True)[:, 2].reshape(image.shape)
    assert near.any() and (~near).any()
    assert np.array_equal(near, z < ground_level(unproject(image[0::4], sensor.low_res(4))) + 0.3)


def test_the_confident_policy_emits_smooth_or_ground_points_and_without_a_margin_every_confident_one(kitti_scan):
    """``confident``: confidence >= the threshold, agreeing with the interpolation, inside the field of view,
    and on the smoothest brackets or near the ground (``ground_margin_m``); with ``ground_margin_m=None`` (the
    KITTI models') every such point, whatever its height."""
    up = Upsampler.load("bilinear_skip")
    assert up.ground_margin_m == 0.3
    low = project(keep_rows(kitti_scan, SENSOR, 4), SENSOR.low_res(4)).range
    pred = up.predict(low, keep="all")
    kind = bracket_kind(low, 4)
    confident = (pred.confidence[0] >= 0.7) & (kind != BEYOND) & (kind != MEASURED) & (pred.range[0] > 0)
    out = up.predict(low).range[0]
    emitted = (out > 0) & (kind != MEASURED)
    near = near_ground(np.where(kind == MEASURED, low.repeat(4, 0), pred.range[0])[None], SENSOR, 4, margin_m=0.3)[0]
    assert np.array_equal(emitted, confident & ((kind == SMOOTH) | near))
    assert (emitted & (kind != SMOOTH)).any() and (emitted & (kind == SMOOTH) & ~near).any()
    up.ground_margin_m = None
    assert np.array_equal((up.predict(low).range[0] > 0) & (kind != MEASURED), confident)


def test_ground_brackets_are_those_whose_two_measured_points_are_near_the_ground(kitti_scan):
    low = project(keep_rows(kitti_scan, SENSOR, 4), SENSOR.low_res(4)).range
    got = ground_brackets(low[None], SENSOR, 4, margin_m=0.3)[0]
    level = ground_level(unproject(low, SENSOR.low_res(4)))
    rows = np.arange(0, SENSOR.beams, 4)
    elev, height = np.radians(SENSOR.row_elevations_deg())[rows], SENSOR.row_heights_m()[rows]
    want = np.zeros_like(got)
    for i in range(len(rows) - 1):  # slow reference: each bracket's two measured points, one column at a time
        for c in range(low.shape[1]):
            a, b = low[i, c], low[i + 1, c]
            on = [r > 0 and r * np.sin(e) + z0 < level + 0.3 for r, e, z0 in
                  ((a, elev[i], height[i]), (b, elev[i + 1], height[i + 1]))]
            want[4 * i + 1:4 * i + 4, c] = all(on)
    assert got.any() and np.array_equal(got, want)
    assert not got[0::4].any() and not got[61:].any()  # measured rows and the rows beyond the bottom beam


def test_ground_brackets_add_their_agreeing_points_to_the_confident_policy(kitti_scan, tmp_path):
    up = Upsampler.load("tulip_tiny")
    assert up.ground_brackets and not Upsampler.load("flash_small").ground_brackets
    low = project(keep_rows(kitti_scan, SENSOR, 4), SENSOR.low_res(4)).range
    raw = up.predict(low, keep="all").range[0]
    up.ground_brackets = False
    without = up.predict(low).range[0] > 0
    up.ground_brackets = True
    with_ = up.predict(low).range[0] > 0
    agree = ~departs_from(raw, up.interpolation(low[None])[0]) & (raw > 0)
    assert np.array_equal(with_, without | (ground_brackets(low[None], SENSOR, 4)[0] & agree))
    assert (with_ & ~without).sum() > 100
    src = tmp_path / "scan.bin"
    keep_rows(kitti_scan, SENSOR, 4).tofile(src)
    counts = {}
    for flag in ("on", "off"):
        assert main(["upsample", str(src), "-o", str(tmp_path / flag), "--model", "tulip_tiny",
                     "--ground-brackets", flag]) == 0
        counts[flag] = len(read_scan(tmp_path / flag / "scan.bin"))
    predicted_rows = (np.arange(SENSOR.beams) % 4 != 0)[:, None]
    assert counts["on"] == len(keep_rows(kitti_scan, SENSOR, 4)) + int((with_ & predicted_rows).sum())
    assert counts["on"] > counts["off"]


def test_the_ground_margin_option_reaches_the_policy(kitti_scan, tmp_path):
    """``--ground-margin none`` lifts the ground bound (more points), a small margin keeps fewer: the CLI sets what
    ``Upsampler.ground_margin_m`` does."""
    src = tmp_path / "scan.bin"
    keep_rows(kitti_scan, SENSOR, 4).tofile(src)
    counts = {}
    for margin in ("none", "0.3", "0.05"):
        out = tmp_path / f"o{margin}"
        assert main(["upsample", str(src), "-o", str(out), "--model", "bilinear_skip", "--ground-margin", margin]) == 0
        counts[margin] = len(read_scan(out / "scan.bin"))
    up = Upsampler.load("bilinear_skip")
    up.ground_margin_m = 0.3
    assert counts["0.3"] == len(up.upsample(read_scan(src)))
    assert counts["none"] > counts["0.3"] > counts["0.05"]
