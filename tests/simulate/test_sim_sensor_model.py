"""The sim-to-real sensor model: firings per revolution, the ego body, the rolling shutter, the crowned road,
per-sequence randomisation, the legacy preset."""
import dataclasses

import numpy as np
import pytest

from flashsr.projection import point_columns
from flashsr.sensors import get_sensor
from flashsr.simulate import NoiseConfig, SceneConfig, Simulator, generate_scene, raycast, realism, simulate_scan
from flashsr.simulate.noise import HDL64E_FIRINGS
from flashsr.simulate.scene import BOX, LABELS

TULIP = get_sensor("kitti-tulip")


@pytest.fixture(scope="module")
def scans():
    """Default and legacy HDL-64E scans of three streets."""
    out = {"new": [], "old": []}
    for seed in range(3):
        out["new"].append(simulate_scan("hdl64e-kitti", seed=seed))
        out["old"].append(simulate_scan("hdl64e-kitti", seed=seed, scene_config=SceneConfig.legacy(),
                                        noise=NoiseConfig.legacy()))
    return out


def test_point_count_like_a_real_hdl64e(scans):
    """~2,130 firings per laser per turn (real KITTI: 115k-125k points); the first simulator cast 1,024 (~59k)."""
    for scan in scans["new"]:
        assert 105_000 < len(scan.points) < 135_000
    for scan in scans["old"]:
        assert 50_000 < len(scan.points) < 65_000
    sims = [Simulator("hdl64e-kitti", generate_scene(SceneConfig(), 0), seed=0, sequence=s) for s in range(4)]
    lo, hi = HDL64E_FIRINGS
    assert all(lo <= s.firings <= hi for s in sims) and len({s.firings for s in sims}) > 1  # per sequence
    assert Simulator("vlp16", generate_scene(SceneConfig(), 0), seed=0).firings is None  # other sensors: per column
    assert Simulator("hdl64e-kitti", generate_scene(SceneConfig(), 0), NoiseConfig(firings_per_rev=1800),
                     seed=0).firings == 1800


def test_several_returns_compete_for_a_pixel(scans):
    """As in real KITTI (71 % of pixels), most TULIP pixels receive two or more points; 'last point wins'."""
    multi = [realism.scan_stats(s.points)["multi"] for s in scans["new"]]
    assert min(multi) > 0.6
    assert max(realism.scan_stats(s.points)["multi"] for s in scans["old"]) < 0.2


def test_ego_body_shadow_is_an_arch_ahead():
    """Ahead of the car the hood hides the lowest lasers over a width that shrinks laser by laser upwards (an arch
    in the image), not a rectangle; nothing above -21 deg ahead is hidden."""
    sim = Simulator("hdl64e-kitti", generate_scene(SceneConfig(), 0), seed=0)
    elev = np.degrees(np.sort(np.radians(sim.sensor.row_elevations_deg())))
    az = np.degrees(np.mod(sim.ray_az + np.pi, 2 * np.pi) - np.pi)
    ahead = np.abs(az) < 45
    width = np.array([np.ptp(az[k][ahead[k] & sim.ego_mask[k]]) if (ahead[k] & sim.ego_mask[k]).any() else 0.0
                      for k in range(len(elev))])  # hidden azimuth span ahead, per laser (ascending elevation)
    hidden = np.flatnonzero(width > 0)
    assert len(hidden) >= 5 and elev[hidden].max() < -21.0
    assert (np.diff(width[hidden]) <= 0.5).all()  # narrower for each higher laser (0.5 deg: sampling)
    assert width[hidden[0]] > 2 * width[hidden[-1]] > 0
    legacy = Simulator("hdl64e-kitti", generate_scene(SceneConfig(), 0), NoiseConfig.legacy(), seed=0)
    legacy_width = [(legacy.ego_mask[k] & (np.abs(np.degrees(np.mod(legacy.ray_az[k] + np.pi, 2 * np.pi) - np.pi))
                                            < 45)).sum() for k in range(len(elev))]
    assert len(set(v for v in legacy_width if v)) == 1  # the old table: the same width for every hidden laser


@pytest.mark.real
def test_ego_body_matches_the_real_shadows(real_data):
    """Laser x 1-degree azimuth bins that are empty in all six real KITTI scans with native point order against the
    simulated ego mask: intersection over union >= 0.6 (fitted: 0.72; the old rectangle table: about 0.5)."""
    from flashsr.projection import rings_from_scan_order
    files = sorted((real_data / "kitti-hdl64").glob("kitti_*.bin"))
    assert len(files) == 6
    edges = np.linspace(-180, 180, 361)
    counts = np.zeros((64, 360))
    for f in files:
        p = np.fromfile(f, dtype=np.float32).reshape(-1, 4).astype(np.float64)
        rings = rings_from_scan_order(p)
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        counts += np.array([np.histogram(az[rings == k], edges)[0] for k in range(64)])
    real = (counts == 0)[::-1]  # rings count from the top laser; rows here ascend

    def iou(noise):
        sim = Simulator("hdl64e-kitti", generate_scene(SceneConfig(), 0), noise, seed=0)
        az = np.degrees(np.mod(sim.ray_az + np.pi, 2 * np.pi) - np.pi)
        b = np.clip(np.digitize(az, edges) - 1, 0, 359)
        mask = np.array([np.bincount(b[k], sim.ego_mask[k], 360) / np.bincount(b[k], minlength=360) > 0.5
                         for k in range(64)])
        return (mask & real).sum() / (mask | real).sum()

    new, old = iou(NoiseConfig(ego_jitter_m=0.0)), iou(NoiseConfig.legacy())
    assert new > 0.6 and new > old + 0.1, (new, old)


def test_culling_with_moving_origins_never_loses_a_hit(monkeypatch):
    """Per-ray origin offsets (the rolling shutter): the culled cast equals brute force over all pairs."""
    rng = np.random.default_rng(3)
    h, w = 24, 300
    elev = np.radians(np.linspace(-25.0, 5.0, h))
    az = (np.arange(w) + 0.5) * 2 * np.pi / w
    dirs = np.stack(np.broadcast_arrays(np.cos(elev)[:, None] * np.cos(az), np.cos(elev)[:, None] * np.sin(az),
                                        np.sin(elev)[:, None]), axis=-1)
    origins = np.zeros((h, 3))
    origins[:, 2] = 0.15
    offsets = np.zeros((h, w, 3))
    offsets[..., 0] = (np.mod(az + np.pi, 2 * np.pi) / (2 * np.pi) - 0.5) * 1.5  # 1.5 m per sweep, seam behind
    rays = raycast.Rays.build(origins, dirs, elev, az, offsets)
    n = 150
    center = np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(-2, 3, n)])
    prims = raycast.Primitives(center, rng.uniform(0.03, 3.0, (n, 3)), rng.uniform(-np.pi, np.pi, n),
                               rng.choice([0, 1, 2, 3, 4], n), np.zeros(n, np.float32), np.zeros(n))
    street = raycast.Street(-1.7, np.array([0.0, 1e5]), 1e5, 1e3, 0.1, np.zeros((0, 2)), 5.0)
    culled = raycast.cast(rays, prims, street, 120.0, np.random.default_rng(0), pad=0.25)

    def everything(center, half, yaw, pad):
        p = len(center)
        return (np.full(p, -np.pi / 2), np.full(p, np.pi / 2), np.zeros(p), np.full(p, 2 * np.pi), np.zeros(p))

    monkeypatch.setattr(raycast, "angular_bounds", everything)
    brute = raycast.cast(rays, prims, street, 120.0, np.random.default_rng(0), pad=0.25)
    assert (culled.prim == brute.prim).all() and np.array_equal(culled.t, brute.t)
    assert (culled.prim >= 0).sum() > 1000


def test_rolling_shutter_leaves_a_seam_behind():
    """A wall 10 m behind the car: with the sensor moving 1 m per sweep (starting at the rear, azimuth -180 deg,
    posed at mid-sweep) the wall is seen ~0.5 m nearer just right of the seam (the sweep's start) and ~0.5 m
    farther just left of it (its end), as in raw KITTI scans (1.1 m in the SemanticKITTI frame)."""
    scene = generate_scene(SceneConfig(), seed=0)
    ego = scene.config.lead_m()
    wall = dataclasses.replace(
        scene, center=np.array([[ego - 10.5, 0.0, 3.0]]), half=np.array([[0.5, 30.0, 3.0]]), yaw=np.zeros(1),
        velocity=np.zeros((1, 3)), shape=np.array([BOX]), surface=np.zeros(1, np.int64),
        label=np.array([LABELS["building"]]), instance=np.zeros(1, np.int64), reflectance=np.full(1, 0.5, np.float32))
    seams = {}
    for shutter in (True, False):
        scan = Simulator("hdl64e-kitti", wall, NoiseConfig(rolling_shutter=shutter), seed=0).scan(0)
        p = scan.points[(scan.labels & 0xFFFF) == LABELS["building"]]
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        x = -p[:, 0]
        seams[shutter] = np.median(x[(az > 170) & (az < 179.5)]) - np.median(x[(az < -170) & (az > -179.5)])
    # the sensor's x when it fires at azimuth a: (a + 180) / 360 - 0.5 m, so ~+-0.486 m at +-175 deg (the street's
    # curve alone turns the wall a little: that part is the same with and without the shutter)
    assert seams[True] - seams[False] == pytest.approx(0.972, abs=0.05)
    assert abs(seams[False]) < 0.1


def test_crowned_road_is_hit_on_its_surface():
    """Rays onto a road 8 m wide whose surface drops 0.1 m from the centre line to the kerbs: hits lie on
    ``z = road_z - 0.1 (u / 4)^2`` and the kerb beyond is still found."""
    n = 400
    el = np.radians(np.linspace(-30.0, -4.0, n))
    az = np.radians(np.linspace(-80.0, 80.0, n))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)[None]
    rays = raycast.Rays.build(np.zeros((1, 3)), dirs, np.zeros(1), az)
    street = raycast.Street(-1.7, np.array([0.0, 1e4 + 1.0]), 1e4, 4.0, 0.15, np.zeros((0, 2)), 5.0, crown=0.1)
    t, kind, normal = raycast.cast_ground(rays, street, 120.0)
    road = kind == raycast.ROAD
    assert road.sum() > 50 and (kind == raycast.RAISED).any()
    p = t[road] * rays.dirs[:, road]
    u = street.lateral(p[0], p[1])
    assert np.allclose(p[2], street.road_height(u), atol=2e-4)
    assert (street.road_height(u) < -1.7 + 1e-6).all() and street.road_height(np.array([4.0]))[0] == pytest.approx(-1.8)
    flat = raycast.cast_ground(rays, dataclasses.replace(street, crown=0.0), 120.0)[0]
    assert (t[road] >= flat[road] - 1e-4).all()  # the crowned surface lies below the flat one


def test_per_sequence_randomisation_is_reproducible():
    """Density, firings and ego jitter are drawn per (seed, sequence): the same pair gives the same draws and
    bytes; other sequences differ."""
    cfg = SceneConfig()
    a, b = generate_scene(cfg, 3, sequence=1), generate_scene(cfg, 3, sequence=1)
    assert a.density == b.density and np.array_equal(a.center, b.center)
    dens = {generate_scene(cfg, 3, sequence=s).density for s in range(6)}
    assert len(dens) == 6 and all(cfg.density_jitter[0] <= d <= cfg.density_jitter[1] for d in dens)
    s1, s2 = (Simulator("hdl64e-kitti", a, seed=3, sequence=1) for _ in range(2))
    assert s1.firings == s2.firings and np.array_equal(s1.ego_mask, s2.ego_mask)
    assert s1.scan(2).points.tobytes() == s2.scan(2).points.tobytes()
    assert generate_scene(SceneConfig.legacy(), 3).density == 1.0
    labels = set(np.unique(a.label).tolist())
    assert LABELS["other-object"] in labels or LABELS["bicycle"] in labels  # street clutter
    assert not {LABELS["other-object"], LABELS["bicycle"]} & set(np.unique(generate_scene(SceneConfig.legacy(),
                                                                                         3).label).tolist())


def test_legacy_preset_is_the_first_simulator():
    """``NoiseConfig.legacy()`` casts one ray per column at the column centres with the rectangle table."""
    sim = Simulator("hdl64e-kitti", generate_scene(SceneConfig.legacy(), 0), NoiseConfig.legacy(), seed=0)
    assert sim.firings is None and sim.ray_az.shape == (64, 1024)
    cols = point_columns(np.cos(sim.ray_az[0]), np.sin(sim.ray_az[0]), TULIP)
    assert (cols == np.arange(1024)).mean() > 0.998  # (TULIP's convention has one column no direction maps to)
    scan = sim.scan(0)
    assert (scan.range_image > 0).sum() == len(scan.points)


@pytest.mark.real
def test_realism_statistics_move_toward_real_kitti(real_data, scans):
    """The default simulator is closer to the real KITTI scans than the first one on the statistics this work
    targets (benchmarks/bench_sim_realism.py prints all of them), and close in absolute terms."""
    files = sorted((real_data / "kitti-hdl64").glob("*.bin"))
    real = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
    stats = realism.compare(real, {k: [s.points for s in v] for k, v in scans.items()},
                            [realism.place_of(f.name) for f in files])
    mean = {k: {s: float(np.mean(v)) for s, v in d.items()} for k, d in stats.items()}
    real_m, new, old = mean["real"], mean["new"], mean["old"]
    for key in ("points", "multi", "ego_cols", "ego_l1", "run_mean", "run_diag"):
        assert abs(new[key] - real_m[key]) < abs(old[key] - real_m[key]), (key, real_m[key], old[key], new[key])
    assert abs(new["points"] / real_m["points"] - 1) < 0.1 and abs(new["multi"] - real_m["multi"]) < 0.08
    assert new["ego_l1"] < 0.6 * old["ego_l1"]
    for key in ("empty", "jump_smooth", "jump_mid", "jump_edge"):  # the realism the old simulator had is kept
        assert abs(new[key] - real_m[key]) < 0.06, (key, real_m[key], new[key])
