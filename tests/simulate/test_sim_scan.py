"""Simulated scans: determinism, frame independence, labels, native point order, motion and other sensors."""
import numpy as np
import pytest

from flashsr.projection import point_rows, project, rings_from_scan_order, rows_from_rings
from flashsr.sensors import get_sensor
from flashsr.simulate import LABELS, NoiseConfig, SceneConfig, Simulator, generate_scene, simulate_scan
from flashsr.simulate.scene import CAR_BODY


@pytest.fixture(scope="module")
def scan():
    return simulate_scan("hdl64e-kitti", seed=0)


def test_same_seed_same_bytes_other_seed_other_scene(scan):
    again = simulate_scan("hdl64e-kitti", seed=0)
    assert scan.points.tobytes() == again.points.tobytes() and scan.labels.tobytes() == again.labels.tobytes()
    other = simulate_scan("hdl64e-kitti", seed=1)
    assert other.points.shape != scan.points.shape or not np.array_equal(other.points, scan.points)
    a, b = generate_scene(SceneConfig(), 0), generate_scene(SceneConfig(), 1)
    assert len(a) != len(b) or not np.array_equal(a.center, b.center)


def test_a_frame_does_not_depend_on_the_sequence_length():
    """Frame 3 made alone equals frame 3 of a 30-frame sequence (what a resumed run relies on)."""
    alone = simulate_scan("hdl64e-kitti", seed=2, frame=3)
    sim = Simulator("hdl64e-kitti", generate_scene(SceneConfig(), 2, frames=30), seed=2)
    assert alone.points.tobytes() == sim.scan(3).points.tobytes()


def test_points_images_and_labels_agree(scan):
    sensor = get_sensor("hdl64e-kitti")
    pts = scan.points
    assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) > 0.8 * sensor.beams * sensor.width
    assert (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all() and 0.15 < pts[:, 3].mean() < 0.45
    r = np.linalg.norm(pts[:, :3] - np.column_stack([np.zeros((len(pts), 2)), sensor.row_heights_m()[scan.rows]]),
                       axis=1)
    # ~2 firings per pixel: the sensor-layout image keeps the last point of each pixel in native order, exactly
    # what projecting the points with their own rows gives ("last point wins", like TULIP on real scans)
    again = project(pts, sensor, rows=scan.rows)
    assert (np.abs(again.range - scan.range_image) < 1e-4).mean() > 0.999
    filled = again.index >= 0
    assert np.allclose(r[again.index[filled]], scan.range_image[filled], atol=1e-4)
    found = point_rows(pts, sensor)  # (it drops near points of the top beams, -1: their first guess is off-table)
    assert (found[found >= 0] == scan.rows[found >= 0]).mean() > 0.999
    classes = set(np.unique(scan.labels & 0xFFFF).tolist())
    assert {"road", "sidewalk", "building", "car", "vegetation"} <= {k for k, v in LABELS.items() if v in classes}
    assert classes <= set(LABELS.values()) and (scan.labels > 0).all()
    assert ((scan.label_image > 0) == (scan.range_image > 0)).all()


def test_one_ray_per_column_fills_each_pixel_once():
    """With ``firings_per_rev=None`` (the first simulator's rays) every point has a pixel of its own."""
    sensor = get_sensor("hdl64e-kitti")
    one = simulate_scan("hdl64e-kitti", seed=0, noise=NoiseConfig(firings_per_rev=None))
    r = np.linalg.norm(one.points[:, :3] - np.column_stack([np.zeros((len(one.points), 2)),
                                                            sensor.row_heights_m()[one.rows]]), axis=1)
    assert np.allclose(np.sort(one.range_image[one.range_image > 0]), np.sort(r), atol=1e-4)
    assert (one.range_image > 0).sum() == len(one.points) < sensor.beams * sensor.width


def test_native_point_order_gives_the_rings(scan):
    """Like a KITTI file: laser by laser from the top beam, so rings_from_scan_order recovers every point's row."""
    sensor = get_sensor("hdl64e-kitti")
    rows = rows_from_rings(rings_from_scan_order(scan.points), sensor)
    assert (rows == scan.rows).all()


def test_ranges_noise_and_self_occlusion(scan):
    sensor = get_sensor("hdl64e-kitti")
    r = scan.range_image[scan.range_image > 0]
    assert r.min() > 1.0 and r.max() <= sensor.max_range
    assert (scan.range_image[:4] == 0).mean() > 0.25  # the lowest beams hit the ego vehicle behind and ahead
    # range noise: a flat road patch has small residuals around a smooth profile along each column
    road = (scan.label_image & 0xFFFF) == LABELS["road"]
    col = np.argmax(road.sum(axis=0))
    rows = np.flatnonzero(road[:, col])
    resid = np.diff(scan.range_image[rows, col], 2)
    assert 0.005 < np.median(np.abs(resid)) < 0.2


def test_moving_cars_move_and_parked_cars_stay():
    scene = generate_scene(SceneConfig(moving_cars=6.0), seed=4, frames=10)
    moving = (scene.label == LABELS["moving-car"]) & (scene.shape == CAR_BODY)
    parked = scene.label == LABELS["car"]
    assert moving.any() and parked.any()
    step = scene.at_frame(5) - scene.at_frame(0)
    assert (np.abs(step[moving, 0]) > 2.0).all() and (step[parked] == 0).all()
    sim = Simulator("hdl64e-kitti", scene, seed=4)
    poses = [sim.sensor_pose(f) for f in (0, 5)]
    assert np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3]) == pytest.approx(5.0, rel=0.02)


@pytest.mark.parametrize("name", ["hdl32e", "vlp16", "os1-64", "os1-128"])
def test_other_sensors(name):
    """Same code, other beam patterns: every row gets points (when projected back with the sensor itself)."""
    sensor = get_sensor(name)
    scan = simulate_scan(name, seed=0)
    assert scan.range_image.shape == (sensor.beams, sensor.width)
    assert len(np.unique(scan.rows)) == sensor.beams
    image = project(scan.points, sensor).range
    assert (image > 0).any(axis=1).all()
    r = scan.range_image[scan.range_image > 0]
    assert 2.0 < np.median(r) < 30.0 and r.max() <= sensor.max_range
    assert 0.5 < (scan.range_image > 0).mean() < 0.98
