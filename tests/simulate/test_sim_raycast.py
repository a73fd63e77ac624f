"""Ray casting: exact ranges on analytic shapes and the ground, and culling that never loses a hit."""
import numpy as np
import pytest

from flashsr.simulate import raycast
from flashsr.simulate.scene import BOX, CAR_BODY, CAR_CABIN, CYLINDER, SPHERE, TEMPLATES

H, W = 32, 256


def _rays(tilt_deg: float = 0.0) -> raycast.Rays:
    """A 32 x 256 fan from -25 to +5 deg over 360 deg, from emitters 0-0.2 m above the origin."""
    elev = np.radians(np.linspace(-25.0, 5.0, H))
    az = (np.arange(W) + 0.5) * 2 * np.pi / W
    dirs = np.stack(np.broadcast_arrays(np.cos(elev)[:, None] * np.cos(az), np.cos(elev)[:, None] * np.sin(az),
                                        np.sin(elev)[:, None]), axis=-1)
    t = np.radians(tilt_deg)  # pitch the fan to exercise the culling margins
    rot = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    origins = np.zeros((H, 3))
    origins[:, 2] = np.linspace(0.0, 0.2, H)
    return raycast.Rays.build(origins @ rot.T, dirs @ rot.T, elev, az)


def _street(road_z: float = -1e4) -> raycast.Street:
    """A ground far below (no ground hits) unless ``road_z`` is given: a straight-ish wide road."""
    return raycast.Street(road_z, np.array([0.0, 1e5]), 1e5, 1e3, 0.1, np.zeros((0, 2)), 5.0)


def _prims(center, half, yaw, shape, mfp=None, pass_prob=None) -> raycast.Primitives:
    n = len(shape)
    return raycast.Primitives(np.asarray(center, float), np.asarray(half, float), np.asarray(yaw, float),
                              np.asarray(shape), np.zeros(n, np.float32) if mfp is None else mfp,
                              np.zeros(n) if pass_prob is None else pass_prob)


def _cast(rays, prims, street=None):
    return raycast.cast(rays, prims, street or _street(), 120.0, np.random.default_rng(0), pad=0.25)


def _ray_index(rays: raycast.Rays, elev_deg: float, az_deg: float) -> int:
    row = int(np.argmin(np.abs(rays.row_elev - np.radians(elev_deg))))
    col = int(np.argmin(np.abs(np.angle(np.exp(1j * (rays.col_az - np.radians(az_deg)))))))
    return row * W + col


@pytest.mark.parametrize("shape", [BOX, CYLINDER, SPHERE, CAR_BODY, CAR_CABIN])
def test_every_hit_is_on_the_surface_and_the_nearest(shape):
    """Hits lie on the shape's surface (|p|_shape = 1) and no point of the ray before them is inside the shape."""
    rays = _rays()
    prims = _prims([[6.0, 2.0, -0.5]], [[1.5, 1.0, 0.8]], [0.4], [shape])
    hits = _cast(rays, prims)
    got = np.flatnonzero(hits.prim == 0)
    assert len(got) > 50
    row = got // W
    ol, dl = prims.to_local(np.zeros(len(got), int), rays.origins[:, row], rays.dirs[:, got])
    ol, dl = np.stack(ol).astype(np.float64), np.stack(dl).astype(np.float64)

    def inside_measure(p):  # <= 1 inside the unit shape
        if shape == BOX:
            return np.abs(p).max(axis=0)
        if shape == CYLINDER:
            return np.maximum(np.hypot(p[0], p[1]), np.abs(p[2]))
        if shape == SPHERE:
            return np.linalg.norm(p, axis=0)
        planes = TEMPLATES[shape]
        return (planes[:, :3] @ p / planes[:, 3:]).max(axis=0)

    t = hits.t[got].astype(np.float64)
    assert np.allclose(inside_measure(ol + t * dl), 1.0, atol=1e-4)
    for frac in (0.5, 0.9, 0.99):
        assert (inside_measure(ol + frac * t * dl) > 1.0).all()


def test_box_range_is_exact():
    """A wall facing the sensor at x = 10 m: the range along each ray is 10 / cos(angle) from its emitter."""
    rays = _rays()
    hits = _cast(rays, _prims([[10.5, 0.0, 0.0]], [[0.5, 8.0, 5.0]], [0.0], [BOX]))
    i = _ray_index(rays, 0.5, 0.0)
    d = rays.dirs[:, i].astype(np.float64)
    assert hits.prim[i] == 0
    assert hits.t[i] == pytest.approx((10.0 - rays.origins[0, i // W]) / d[0], abs=1e-4)
    assert np.allclose(hits.normal[:, i], [-1.0, 0.0, 0.0], atol=1e-5)


def test_nearest_of_overlapping_primitives_wins():
    rays = _rays()
    prims = _prims([[20.0, 0.0, 0.0], [8.0, 0.0, 0.0]], [[0.5, 3.0, 3.0], [0.3, 0.3, 3.0]], [0.0, 0.0],
                   [BOX, CYLINDER])
    hits = _cast(rays, prims)
    i = _ray_index(rays, 0.0, 0.0)
    o, d = rays.origins[:2, i // W].astype(float) - [8.0, 0.0], rays.dirs[:2, i].astype(float)
    a, b, c = d @ d, o @ d, o @ o - 0.09  # the pole's circle, radius 0.3 m
    assert hits.prim[i] == 1 and hits.t[i] == pytest.approx((-b - np.sqrt(b * b - a * c)) / a, abs=1e-4)


@pytest.mark.parametrize("tilt", [0.0, 2.5])
def test_culling_never_loses_a_hit(tilt, monkeypatch):
    """Random clutter of every shape: the culled cast equals a brute-force cast over all (ray, primitive) pairs."""
    rng = np.random.default_rng(5)
    n = 120
    center = np.column_stack([rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(-2, 4, n)])
    half = rng.uniform(0.1, 4.0, (n, 3))
    shape = rng.choice([BOX, CYLINDER, SPHERE, CAR_BODY, CAR_CABIN], n)
    prims = _prims(center, half, rng.uniform(-np.pi, np.pi, n), shape)
    rays = _rays(tilt)
    culled = _cast(rays, prims, _street(-1.7))

    def everything(center, half, yaw, pad):
        p = len(center)
        return (np.full(p, -np.pi / 2), np.full(p, np.pi / 2), np.zeros(p), np.full(p, 2 * np.pi), np.zeros(p))

    monkeypatch.setattr(raycast, "angular_bounds", everything)
    brute = _cast(rays, prims, _street(-1.7))
    assert (culled.prim == brute.prim).all()
    assert np.array_equal(culled.t, brute.t)
    assert (culled.prim >= 0).sum() > 2000


def test_ground_road_kerb_and_sidewalk():
    """Sensor 1.7 m over a road 8 m wide whose centre line is 1 m to the left (right edge at y = -3 m); the
    sidewalks are 0.15 m higher. One ray each: along the road, onto the sidewalk, onto the kerb face, up."""
    elev, az = np.radians([-10.0, -10.0, -28.0, 3.0]), np.radians([0.0, -90.0, -90.0, 0.0])
    dirs = np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)], axis=-1)[None]
    rays = raycast.Rays.build(np.zeros((1, 3)), dirs, np.zeros(1), az)
    street = raycast.Street(-1.7, np.array([0.0, 1e4 + 1.0]), 1e4, 4.0, 0.15, np.zeros((0, 2)), 5.0)
    t, kind, normal = raycast.cast_ground(rays, street, 120.0)
    assert list(kind) == [raycast.ROAD, raycast.RAISED, raycast.CURB, -1]
    assert t[0] == pytest.approx(1.7 / np.sin(np.radians(10.0)), rel=1e-5)
    assert t[1] == pytest.approx(1.55 / np.sin(np.radians(10.0)), rel=1e-5)
    assert t[2] == pytest.approx(3.0 / np.cos(np.radians(28.0)), rel=1e-4)  # the kerb face at y = -3 m
    assert np.allclose(np.abs(normal[:, 2]), [0.0, 1.0, 0.0], atol=1e-3) and t[3] == 120.0


def test_canopy_is_porous_and_returns_from_inside():
    """A 3 m canopy with a 0.3 m mean free path: hits fall inside it, and rays grazing its rim often pass."""
    rays = _rays()
    prims = _prims([[10.0, 0.0, 0.0]], [[3.0, 3.0, 3.0]], [0.0], [SPHERE], mfp=np.array([0.3], np.float32))
    hits = _cast(rays, prims)
    solid = _cast(rays, _prims([[10.0, 0.0, 0.0]], [[3.0, 3.0, 3.0]], [0.0], [SPHERE]))
    both = (hits.prim == 0) & (solid.prim == 0)
    assert ((hits.t[both] - solid.t[both]) >= 0).all() and np.median(hits.t[both] - solid.t[both]) > 0.1
    assert (hits.prim == 0).sum() < (solid.prim == 0).sum()


def test_rays_parallel_to_faces():
    """Exactly axis-parallel rays: inside a slab they still hit, outside they miss (no NaN from 0 * inf)."""
    dirs = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    rays = raycast.Rays.build(np.zeros((1, 3)), dirs, np.zeros(1), np.array([0.0, np.pi / 2]))
    hits = _cast(rays, _prims([[5.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [BOX]))
    assert hits.prim.tolist() == [0, -1] and hits.t[0] == pytest.approx(4.0)
