"""Sensor effects: range noise, detection model, glass, self-occlusion, ray jitter."""
import numpy as np
import pytest

from flashsr.simulate.noise import (LEGACY_SELF_OCCLUSION, NoiseConfig, apply_returns, detection_prob, glass, occluded,
                                    ray_directions)

CFG = NoiseConfig()


def test_range_noise_and_random_dropout():
    n = 200_000
    rng = np.random.default_rng(0)
    r, inten = apply_returns(np.full(n, 20.0, np.float32), np.full(n, 0.5, np.float32), np.ones(n, np.float32),
                             np.zeros(n, bool), CFG, rng, 0.0, 120.0)
    got = r > 0
    assert got.mean() == pytest.approx(1 - CFG.dropout_prob, abs=1e-3)
    assert r[got].std() == pytest.approx(CFG.range_sigma_m + 20 * CFG.range_sigma_per_m, rel=0.02)
    assert abs(r[got].mean() - 20.0) < 1e-3 and (inten[got] > 0).all() and (inten <= 1).all()


def test_detection_drops_far_dark_and_grazing_targets():
    near, far = detection_prob(np.array([10.0, 90.0]), np.array([0.3, 0.3]), np.array([1.0, 1.0]), CFG)
    assert near > 0.999 and far < 0.5
    steep, grazing = detection_prob(np.array([40.0, 40.0]), np.array([0.25, 0.25]), np.array([1.0, 0.01]), CFG)
    assert steep > 0.9 and grazing < 0.5
    assert detection_prob(np.array([5.0]), np.array([0.0]), np.array([1.0]), CFG)[0] < 1e-6
    r, _ = apply_returns(np.full(1000, 5.0, np.float32), np.zeros(1000, np.float32), np.ones(1000, np.float32),
                         np.zeros(1000, bool), CFG, np.random.default_rng(1), 0.0, 120.0)
    assert (r == 0).all()  # reflectance 0 (dark glass) never returns


def test_glass_acts_per_pane():
    pane = np.repeat([0.05, 0.5, 0.9, -1.0], 100)
    depth, dark = glass(np.zeros(len(pane), bool), pane, CFG, np.random.default_rng(0))
    for value in np.unique(pane):  # every hit on one pane behaves alike
        m = pane == value
        assert len(np.unique(dark[m])) == 1 and len(np.unique(depth[m])) == 1
    assert dark[pane == 0.05].all() and (depth[pane == 0.5] > 0.5).all() and not dark[pane == -1].any()
    car = np.ones(10_000, bool)
    depth, dark = glass(car, np.full(len(car), -1.0), CFG, np.random.default_rng(0))
    assert dark.mean() == pytest.approx(CFG.glass_dropout_prob, abs=0.02) and (depth >= 0.3).all()


def test_self_occlusion_hides_only_low_rear_and_hood_directions():
    """The rectangular table (the first simulator's ego model, now off by default: ``ego_body`` replaces it)."""
    elev = np.radians([-24.0, -18.0, 0.0])
    az = np.radians([180.0, 0.0, 90.0])
    hidden = occluded(elev, az, NoiseConfig(self_occlusion=LEGACY_SELF_OCCLUSION))
    assert hidden.tolist() == [[True, True, False], [True, False, False], [False, False, False]]
    assert not occluded(elev, az, CFG).any()  # default: no table
    per_ray = occluded(elev, np.broadcast_to(az, (3, 3)), NoiseConfig.legacy())  # per-ray azimuths
    assert per_ray.tolist() == hidden.tolist()


def test_ray_jitter_is_small_and_directions_unit():
    elev, az = np.radians(np.linspace(-25, 2, 64)), np.linspace(0, 2 * np.pi, 1024, endpoint=False)
    dirs = ray_directions(elev, az, CFG, np.random.default_rng(0))
    assert dirs.shape == (64, 1024, 3) and dirs.dtype == np.float32
    assert np.allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    el = np.arcsin(dirs[..., 2])
    assert np.degrees(np.std(el - elev[:, None])) == pytest.approx(CFG.ray_jitter_sigma_deg, rel=0.05)
