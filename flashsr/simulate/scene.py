"""Procedural street scenes made of analytic primitives.

Scenes are laid out in *street coordinates*, metres: ``x`` = arc length along the street's centre line, ``y`` =
lateral offset (left positive), ``z`` = height above the local road surface. The centre line is a circular arc of
signed radius ``Scene.radius`` (> 0 turns left), so views along the street close like on real roads;
:meth:`Scene.to_world` maps street coordinates to the world plane. The road's gentle slope is not part of the
geometry: the simulator applies it as a shear of the rays (``z_world = z + slope . (x, y)``), which keeps every
object upright and the road at ``z = 0``.

Every primitive is a unit shape (box, vertical cylinder, sphere or a car template, see :data:`TEMPLATES`) scaled by
``half`` (half-extents), turned by ``yaw`` about z and moved to ``center``; moving ones add ``velocity * frame``.
Labels use the SemanticKITTI class ids (:data:`LABELS`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

# Shapes of unit primitives (local coordinates in [-1, 1]^3).
BOX, CYLINDER, SPHERE, CAR_BODY, CAR_CABIN = range(5)

# Convex templates as half-spaces ``n . p <= d`` (rows ``nx, ny, nz, d``) in unit coordinates.
_S2 = np.sqrt(0.5)
TEMPLATES: dict[int, np.ndarray] = {
    # box with chamfered vertical corners (rounded plan view) and sloped hood / boot edges
    CAR_BODY: np.array([
        [1, 0, 0, 1], [-1, 0, 0, 1], [0, 1, 0, 1], [0, -1, 0, 1], [0, 0, 1, 1], [0, 0, -1, 1],
        [_S2, _S2, 0, 1.25 * _S2], [_S2, -_S2, 0, 1.25 * _S2], [-_S2, _S2, 0, 1.6 * _S2], [-_S2, -_S2, 0, 1.6 * _S2],
        [0.45, 0, 0.89, 1.0], [-0.3, 0, 0.95, 1.0],
    ], dtype=np.float64),
    # cabin with raked windscreen and rear window, and sides leaning in (tumblehome)
    CAR_CABIN: np.array([
        [1, 0, 0.35, 0.65], [-1, 0, 0.25, 0.75], [0, 1, 0.15, 0.85], [0, -1, 0.15, 0.85], [0, 0, 1, 1], [0, 0, -1, 1],
    ], dtype=np.float64),
}

# Surface behaviours: how a hit turns into a return. FACADE: window panes (:func:`facade_panes`, noise.glass);
# VEGETATION: a volume returning from a random depth; POROUS: a fence that lets some rays through; RETRO:
# retro-reflective (signs); CABIN: car windows except the roof.
SOLID, FACADE, VEGETATION, POROUS, RETRO, CABIN = range(6)

#: SemanticKITTI class ids used for labels (``.label`` files keep ``instance << 16 | class``).
LABELS: dict[str, int] = {
    "unlabeled": 0, "car": 10, "road": 40, "sidewalk": 48, "building": 50, "fence": 51, "other-structure": 52,
    "vegetation": 70, "trunk": 71, "terrain": 72, "pole": 80, "traffic-sign": 81, "person": 30,
    "moving-car": 252, "moving-person": 254, "bicycle": 11, "other-vehicle": 20, "other-object": 99,
}


@dataclass(frozen=True)
class SceneConfig:
    """Statistics of the generated streets. Lengths in metres; ``(lo, hi)`` pairs are uniform ranges; densities
    are expected counts per 100 m of street on each side (``moving_cars``: per lane).

    Street: ``street_width_m`` kerb to kerb, ``sidewalk_width_m``, ``curb_height_m``, ``slope_max`` (largest
    gradient), ``curve_radius_m`` (log-uniform, either direction; raised for sequences so long that the arc would
    close on itself), ``cross_street_spacing_m`` (mean) and
    ``cross_street_width_m``. Lots: ``setback_m`` (sidewalk to facade), ``building_width_m`` /
    ``building_height_m`` / ``building_depth_m``, ``building_gap_prob`` (open lot), ``recess_prob`` (per facade
    part), ``fence_prob`` (fence, wall or hedge on the property line), ``background_distance_m`` (second row of
    buildings). Objects: ``parked_cars``, ``moving_cars``, ``trees``, ``bushes``, ``poles``, ``pedestrians``,
    ``clutter`` (street furniture on the sidewalk: bins, bollards, cabinets, parked bicycles, planters), of which
    ``van_prob`` of the parked cars are vans. Ego: ``ego_speed_m`` per frame, ``ego_lane_offset_m`` right of the
    centre line. ``max_range_m``: drop returns beyond this (None: the sensor's own limit).

    Per-sequence randomisation (each sequence draws its own values, from its own stream): ``road_crown_m`` (the
    road surface's drop from the centre line to the gutters, parabolic, so the street is cambered and a car in
    its lane rolls by ~0.3-1 deg; ``(0, 0)``: flat) and ``density_jitter`` (a log-uniform factor on every object
    density above, so some streets are crowded and some empty; ``(1, 1)``: none).

    The defaults are tuned so that simulated HDL-64E scans match the real KITTI urban scans in
    ``shared/data/real/kitti-hdl64`` (``benchmarks/bench_sim_realism.py``; tests/simulate).
    :meth:`legacy` gives the first simulator's streets.
    """

    street_width_m: float = 9.0
    sidewalk_width_m: float = 2.0
    curb_height_m: float = 0.13
    setback_m: tuple[float, float] = (0.3, 3.0)
    building_width_m: tuple[float, float] = (8.0, 28.0)
    building_height_m: tuple[float, float] = (7.0, 18.0)
    building_depth_m: tuple[float, float] = (8.0, 14.0)
    building_gap_prob: float = 0.05
    recess_prob: float = 0.4
    background_distance_m: tuple[float, float] = (12.0, 25.0)
    cross_street_spacing_m: float = 140.0
    cross_street_width_m: float = 9.0
    parked_cars: float = 6.0
    moving_cars: float = 1.5
    trees: float = 20.0
    bushes: float = 25.0
    poles: float = 4.0
    pedestrians: float = 3.0
    fence_prob: float = 0.6
    slope_max: float = 0.03
    curve_radius_m: tuple[float, float] = (150.0, 800.0)
    ego_speed_m: float = 1.0
    ego_lane_offset_m: float = 1.5
    max_range_m: float | None = None
    clutter: float = 8.0
    van_prob: float = 0.15
    road_crown_m: tuple[float, float] = (0.0, 0.0)
    density_jitter: tuple[float, float] = (0.7, 1.4)

    @classmethod
    def legacy(cls, **changes) -> "SceneConfig":
        """The streets of the first simulator (flat roads, no clutter, fixed densities)."""
        return cls(**{**dict(parked_cars=6.0, trees=14.0, bushes=15.0, poles=4.0, pedestrians=3.0, clutter=0.0,
                             van_prob=0.0, road_crown_m=(0.0, 0.0), density_jitter=(1.0, 1.0)), **changes})

    def lead_m(self) -> float:
        """Street length before the ego's first and after its last position (beyond any return), metres."""
        return max(self.max_range_m or 0.0, 120.0) + 10.0

    def to_dict(self) -> dict:
        """Plain-data form (for ``simulation.json``)."""
        return dataclasses.asdict(self)


@dataclass
class Scene:
    """A street scene: arrays of primitives (length ``P``) plus the road layout.

    Attributes:
        center, half: ``(P, 3)`` float64 metres (street coordinates; ``half`` = half-extents of the unit shape).
        yaw: ``(P,)`` radians about z. velocity: ``(P, 3)`` metres per frame.
        shape, surface, label, instance: ``(P,)`` int (shape id, surface behaviour, SemanticKITTI class, instance).
        reflectance: ``(P,)`` float32 in 0-1.
        slope: ``(2,)`` world gradient of the road ``dz/dx, dz/dy`` (dimensionless).
        radius: signed radius of the street's centre line, metres (> 0: turns left).
        length_m: the street runs from x = 0 to ``length_m``; cross_streets: ``(C,)`` x of cross-street centres.
        config: the :class:`SceneConfig` it came from (the ego starts at ``x = config.lead_m()``).
    """

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    shape: np.ndarray
    surface: np.ndarray
    label: np.ndarray
    instance: np.ndarray
    reflectance: np.ndarray
    slope: np.ndarray
    radius: float
    length_m: float
    cross_streets: np.ndarray
    config: SceneConfig
    crown: float = 0.0
    density: float = 1.0

    def __len__(self) -> int:
        return len(self.shape)

    def at_frame(self, frame: int) -> np.ndarray:
        """Centres ``(P, 3)`` in street coordinates at ``frame`` (moving ones advanced by ``velocity * frame``)."""
        return self.center + self.velocity * frame

    def to_world(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Street coordinates ``(n, 3)`` -> world points ``(n, 3)`` (z unchanged: height above the road) and the
        street's heading there ``(n,)`` radians. The street starts at the world origin heading +x and bends
        around ``(0, radius)``."""
        phi = xyz[:, 0] / self.radius
        r = self.radius - xyz[:, 1]
        return np.stack([r * np.sin(phi), self.radius - r * np.cos(phi), xyz[:, 2]], axis=1), phi


@dataclass
class _Builder:
    """Accumulates primitives as lists of rows; :meth:`build` stacks them into a :class:`Scene`."""

    rng: np.random.Generator
    cfg: SceneConfig
    rows: list[tuple] = field(default_factory=list)
    next_instance: int = 1

    def add(self, shape: int, center, half, *, label: str, surface: int = SOLID, reflectance: float = 0.3,
            yaw: float = 0.0, velocity=(0.0, 0.0, 0.0), instance: int = 0) -> None:
        self.rows.append((shape, tuple(center), tuple(half), yaw, tuple(velocity), surface, LABELS[label],
                          instance, reflectance))

    def box(self, x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, **kw) -> None:
        """Upright axis-aligned box from its extents (any corner order)."""
        self.add(BOX, ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2),
                 (abs(x1 - x0) / 2, abs(y1 - y0) / 2, abs(z1 - z0) / 2), **kw)

    def instance_id(self) -> int:
        self.next_instance += 1
        return self.next_instance - 1

    def build(self, slope: np.ndarray, radius: float, length_m: float, cross: np.ndarray, config: SceneConfig,
              crown: float = 0.0, density: float = 1.0) -> Scene:
        shape, center, half, yaw, vel, surface, label, inst, refl = zip(*self.rows)
        return Scene(np.array(center, float), np.array(half, float), np.array(yaw, float), np.array(vel, float),
                     np.array(shape, np.int64), np.array(surface, np.int64), np.array(label, np.int64),
                     np.array(inst, np.int64), np.clip(np.array(refl, np.float32), 0.02, 1.0), slope, radius,
                     length_m, cross, config, crown, density)


def _poisson_positions(rng: np.random.Generator, per_100m: float, x0: float, x1: float) -> np.ndarray:
    """Sorted uniform positions in ``[x0, x1)`` with ``per_100m`` expected per 100 m."""
    n = rng.poisson(max(per_100m, 0.0) * (x1 - x0) / 100.0)
    return np.sort(rng.uniform(x0, x1, n))


def _free(x: float, cross: np.ndarray, margin: float) -> bool:
    """True when ``x`` is at least ``margin`` metres from every cross street."""
    return not len(cross) or bool(np.min(np.abs(cross - x)) > margin)


def _add_car(b: _Builder, x: float, y: float, heading: float, speed: float, van: bool = False) -> None:
    """A car (chamfered body + raked cabin, ~4.4 x 1.8 x 1.5 m) with its centre line at ``(x, y)``; a van is
    ~5.2 x 2.0 x 2.1 m."""
    rng = b.rng
    if van:
        length, width, height = rng.uniform(4.8, 5.8), rng.uniform(1.9, 2.05), rng.uniform(1.9, 2.4)
        clearance, belt = rng.uniform(0.2, 0.32), rng.uniform(1.05, 1.2)
    else:
        length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.40, 1.65)
        clearance, belt = rng.uniform(0.18, 0.3), rng.uniform(0.85, 1.0)
    c, s = np.cos(heading), np.sin(heading)
    vel = (speed * c, speed * s, 0.0)
    kw = dict(yaw=heading, velocity=vel, instance=b.instance_id(), label="moving-car" if speed else "car")
    b.add(CAR_BODY, (x, y, (clearance + belt) / 2), (length / 2, width / 2, (belt - clearance) / 2),
          reflectance=rng.uniform(0.05, 0.4), **kw)
    back = rng.uniform(-0.15, -0.05) * length  # cabin sits a little behind the centre
    b.add(CAR_CABIN, (x + back * c, y + back * s, (belt + height) / 2),
          (0.3 * length, width / 2 - 0.05, (height - belt) / 2), surface=CABIN, reflectance=0.08, **kw)


def _add_tree(b: _Builder, x: float, y: float) -> None:
    """Trunk (cylinder) with a canopy (ellipsoid) whose bottom is above any sensor, at 2.2-3.5 m."""
    rng = b.rng
    trunk_h, radius = rng.uniform(2.2, 3.5), rng.uniform(1.2, 3.2)
    b.add(CYLINDER, (x, y, trunk_h / 2 + 0.3), (rng.uniform(0.1, 0.25),) * 2 + (trunk_h / 2 + 0.3,),
          label="trunk", reflectance=rng.uniform(0.2, 0.35))
    height = radius * rng.uniform(0.7, 1.1)
    b.add(SPHERE, (x, y, trunk_h + height), (radius, radius, height), label="vegetation", surface=VEGETATION,
          reflectance=rng.uniform(0.3, 0.5))


def _add_pole(b: _Builder, x: float, y: float, side: float) -> None:
    rng = b.rng
    if rng.random() < 0.5:  # street lamp with an arm over the road
        h = rng.uniform(5.0, 8.0)
        b.add(CYLINDER, (x, y, h / 2), (0.08, 0.08, h / 2), label="pole", reflectance=0.25)
        b.box(x - 0.08, x + 0.08, y, y - side * 1.5, h - 0.15, h, label="pole", reflectance=0.25)
    else:  # sign post
        h = rng.uniform(2.2, 3.0)
        b.add(CYLINDER, (x, y, h / 2), (0.04, 0.04, h / 2), label="pole", reflectance=0.25)
        b.box(x - 0.01, x + 0.01, y - 0.3, y + 0.3, h, h + 0.6, label="traffic-sign", surface=RETRO,
              reflectance=0.6)


def _add_pedestrian(b: _Builder, x: float, y: float, speed: float) -> None:
    """Stack of legs (cylinder), torso (cylinder) and head (sphere), ~1.7 m tall."""
    rng = b.rng
    scale = rng.uniform(0.9, 1.1)
    kw = dict(velocity=(speed, 0.0, 0.0), instance=b.instance_id(), label="moving-person" if speed else "person",
              reflectance=rng.uniform(0.15, 0.45))
    b.add(CYLINDER, (x, y, 0.43 * scale), (0.17, 0.12, 0.43 * scale), **kw)
    b.add(CYLINDER, (x, y, 1.15 * scale), (0.22, 0.15, 0.29 * scale), **kw)
    b.add(SPHERE, (x, y, 1.58 * scale), (0.1, 0.1, 0.12), **kw)


def _add_clutter(b: _Builder, x: float, y: float, side: float) -> None:
    """One piece of street furniture on the sidewalk at ``(x, y)``: a wheelie bin, a bollard, a utility cabinet,
    a parked bicycle or a planter with a shrub."""
    rng = b.rng
    kind = rng.choice(5, p=[0.3, 0.2, 0.15, 0.2, 0.15])
    yaw = rng.uniform(-0.3, 0.3)
    if kind == 0:
        hx, hy, h = rng.uniform(0.25, 0.4), rng.uniform(0.25, 0.4), rng.uniform(0.9, 1.2)
        b.add(BOX, (x, y, h / 2), (hx, hy, h / 2), yaw=yaw, label="other-object", reflectance=rng.uniform(0.1, 0.5))
    elif kind == 1:
        h = rng.uniform(0.7, 1.1)
        b.add(CYLINDER, (x, y, h / 2), (0.08, 0.08, h / 2), label="pole", reflectance=rng.uniform(0.2, 0.5))
    elif kind == 2:
        h = rng.uniform(1.0, 1.5)
        b.add(BOX, (x, y, h / 2), (rng.uniform(0.3, 0.6), rng.uniform(0.15, 0.3), h / 2), yaw=yaw,
              label="other-structure", reflectance=rng.uniform(0.2, 0.45))
    elif kind == 3:
        b.add(BOX, (x, y, 0.5), (0.85, 0.05, 0.5), yaw=yaw, label="bicycle", reflectance=rng.uniform(0.1, 0.4))
    else:
        r = rng.uniform(0.3, 0.6)
        b.add(CYLINDER, (x, y, 0.3), (r, r, 0.3), label="other-structure", reflectance=0.3)
        b.add(SPHERE, (x, y, 0.6 + 0.5 * r), (r * 1.2, r * 1.2, r), label="vegetation", surface=VEGETATION,
              reflectance=rng.uniform(0.3, 0.5))


def _add_boundary(b: _Builder, x0: float, x1: float, y: float) -> None:
    """Fence, wall or hedge along a property line at lateral position ``y``."""
    rng = b.rng
    kind = rng.choice(3, p=[0.3, 0.2, 0.5])
    if kind == 0:
        b.box(x0, x1, y - 0.03, y + 0.03, 0.0, rng.uniform(1.0, 2.0), label="fence", surface=POROUS, reflectance=0.35)
    elif kind == 1:
        b.box(x0, x1, y - 0.15, y + 0.15, 0.0, rng.uniform(0.5, 2.2), label="other-structure", reflectance=0.3)
    else:
        b.box(x0, x1, y - 0.5, y + 0.5, 0.0, rng.uniform(0.8, 2.0), label="vegetation", surface=VEGETATION,
              reflectance=0.4)


def _add_building(b: _Builder, x0: float, x1: float, front: float, side: float) -> None:
    """A building on ``[x0, x1]`` whose facade is ``front`` metres from the street axis, split into parts with
    different setbacks (recesses) and heights."""
    rng, cfg = b.rng, b.cfg
    depth, height = rng.uniform(*cfg.building_depth_m), rng.uniform(*cfg.building_height_m)
    cuts = np.sort(rng.uniform(x0, x1, rng.integers(0, 3)))
    edges = np.concatenate([[x0], cuts, [x1]])
    refl = rng.uniform(0.3, 0.65)
    for a, c in zip(edges[:-1], edges[1:]):
        recess = rng.uniform(0.5, 3.0) if rng.random() < cfg.recess_prob else 0.0
        y0 = side * (front + recess)
        b.box(a, c, y0, y0 + side * depth, 0.0, height * rng.uniform(0.85, 1.0), label="building", surface=FACADE,
              reflectance=refl)


def _street_side(b: _Builder, side: float, x0: float, x1: float, cross: np.ndarray) -> None:
    """Sidewalk, kerb-side objects, front yards, buildings and background on one side (``side`` = +1: left) of the
    street piece ``[x0, x1)``."""
    rng, cfg = b.rng, b.cfg
    curb, walk = cfg.street_width_m / 2, cfg.street_width_m / 2 + cfg.sidewalk_width_m
    cw = cfg.cross_street_width_m / 2 + cfg.sidewalk_width_m
    x = x0
    while x < x1:  # lots: a building or an open yard, behind a front yard and a property boundary
        width = rng.uniform(*cfg.building_width_m)
        if not _free(x + width / 2, cross, cw + width / 2):
            x += 4.0
            continue
        front = walk + rng.uniform(*cfg.setback_m)
        if rng.random() < cfg.fence_prob:
            _add_boundary(b, x + rng.uniform(0.0, 1.5), x + width - rng.uniform(0.0, 1.5), side * (walk + 0.3))
        if rng.random() >= cfg.building_gap_prob:
            _add_building(b, x, x + width, front, side)
        x += width + rng.uniform(0.0, 2.0)
    x = x0
    while x < x1:  # background buildings, so that gaps do not look into the void
        width = rng.uniform(15.0, 50.0)
        if _free(x + width / 2, cross, cfg.cross_street_width_m / 2 + width / 2):
            y = side * rng.uniform(*cfg.background_distance_m)
            b.box(x, x + width, y, y + side * 12.0, 0.0, rng.uniform(6.0, 25.0), label="building", surface=FACADE,
                  reflectance=rng.uniform(0.3, 0.65))
        x += width + rng.uniform(0.0, 10.0)
    for px in _poisson_positions(rng, cfg.poles, x0, x1):
        if _free(px, cross, cw):
            _add_pole(b, px, side * (curb + 0.4), side)
    for tx in _poisson_positions(rng, cfg.trees, x0, x1):
        if _free(tx, cross, cw + 2.0):
            _add_tree(b, tx, side * rng.uniform(curb + 0.8, walk + 3.0))
    for bx in _poisson_positions(rng, cfg.bushes, x0, x1):
        if _free(bx, cross, cw + 1.0):
            radius = rng.uniform(0.5, 1.5)
            b.add(SPHERE, (bx, side * rng.uniform(walk + 0.8, walk + 4.0), radius * 0.6),
                  (radius, radius, radius * rng.uniform(0.6, 1.0)), label="vegetation", surface=VEGETATION,
                  reflectance=rng.uniform(0.3, 0.5))
    for px in _poisson_positions(rng, cfg.pedestrians, x0, x1):
        _add_pedestrian(b, px, side * rng.uniform(curb + 0.5, walk - 0.3), rng.choice([0.0, 0.14, -0.14]))
    if cfg.clutter > 0:  # (no draw when off: the first simulator's streams stay as they were)
        for cx in _poisson_positions(rng, cfg.clutter, x0, x1):
            if _free(cx, cross, cw):
                _add_clutter(b, cx, side * rng.uniform(curb + 0.3, walk - 0.2), side)
    spacing = 100.0 / max(cfg.parked_cars, 1e-6)  # mean; at least 5 m (a car and a gap)
    x = x0 + rng.uniform(0.0, spacing)
    while x < x1:  # parked cars along the kerb, mostly facing the traffic direction
        if _free(x, cross, cfg.cross_street_width_m / 2 + 3.0):
            van = cfg.van_prob > 0 and rng.random() < cfg.van_prob
            _add_car(b, x, side * (curb - 1.0), 0.0 if rng.random() < 0.7 else np.pi, 0.0, van)
        x += 5.0 + rng.exponential(max(spacing - 5.0, 1e-6))


def _traffic(b: _Builder, x0: float, x1: float, ego_x: float) -> None:
    """Moving cars: the ego's lane (+x, at ego speed, so none runs into the ego) and the oncoming lane."""
    cfg = b.cfg
    for lane, heading in ((-cfg.ego_lane_offset_m, 0.0), (cfg.ego_lane_offset_m, np.pi)):
        for x in _poisson_positions(b.rng, cfg.moving_cars, x0, x1):
            if heading == 0.0 and abs(x - ego_x) < 12.0:
                continue
            _add_car(b, x, lane, heading, cfg.ego_speed_m if heading == 0.0 else b.rng.uniform(0.6, 1.4))


def rng_stream(seed: int, sequence: int, kind: int, index: int = 0) -> np.random.Generator:
    """Independent generator for one purpose (``kind`` >= 1) of one sequence; e.g. per street tile or per frame,
    so that any frame can be made alone and a resumed run draws the same numbers."""
    return np.random.default_rng([seed, sequence, kind, index])


TILE_M = 100.0  # the street is made in tiles with their own random streams


def generate_scene(config: SceneConfig, seed: int, sequence: int = 0, frames: int = 1) -> Scene:
    """A gently curving street long enough for ``frames`` ego positions, with cross streets, buildings, cars,
    trees, bushes, poles, pedestrians, fences, walls and hedges. The ground itself (road, kerbs, raised sidewalks
    and yards) is analytic (see :func:`ground_surface` and ``raycast.Street``).

    The street is built in 100 m tiles, each from its own stream of ``(seed, sequence)``, so a longer sequence
    extends the scene without changing its start.
    """
    ego_x = config.lead_m()
    n_tiles = int(np.ceil((2 * ego_x + max(frames - 1, 0) * config.ego_speed_m) / TILE_M))
    extra = rng_stream(seed, sequence, 7)  # per-sequence randomisation (its own stream)
    crown = float(extra.uniform(*config.road_crown_m))
    lo, hi = config.density_jitter
    density = float(np.exp(extra.uniform(np.log(lo), np.log(hi))))
    built = config if density == 1.0 else dataclasses.replace(
        config, **{k: getattr(config, k) * density for k in ("parked_cars", "trees", "bushes", "poles",
                                                              "pedestrians", "clutter")})
    cross = []
    for i in range(n_tiles + 1):  # one tile more: the last tile's lots already respect the next cross street
        rng = rng_stream(seed, sequence, 1, i)
        cross.extend(rng.uniform(i * TILE_M, (i + 1) * TILE_M, rng.poisson(TILE_M / config.cross_street_spacing_m)))
    cross = np.sort(np.array(cross, dtype=float))
    b = _Builder(rng_stream(seed, sequence, 2, 0), built)
    for i in range(n_tiles):
        b.rng = rng_stream(seed, sequence, 2, i)  # each tile its own stream
        x0, x1 = i * TILE_M, (i + 1) * TILE_M
        for side in (-1.0, 1.0):
            _street_side(b, side, x0, x1, cross)
        _traffic(b, x0, x1, ego_x)
    rng = rng_stream(seed, sequence, 3)
    slope = rng.uniform(-config.slope_max, config.slope_max, 2) * np.array([1.0, 0.3])
    lo, hi = config.curve_radius_m
    radius = np.exp(rng.uniform(np.log(lo), np.log(hi)))
    radius = max(radius, (n_tiles * TILE_M + 2 * ego_x) / (2 * np.pi))  # the arc never comes back into view
    return b.build(slope, float(radius * rng.choice([-1.0, 1.0])), n_tiles * TILE_M, cross, config, crown, density)


def road_paint(config: SceneConfig, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Lane markings at street points ``(x, y)`` ``(n,)`` m: dashed centre line and solid edge lines (bool)."""
    edge = np.abs(np.abs(y) - (config.street_width_m / 2 - 0.3)) < 0.06
    centre = (np.abs(y) < 0.06) & (np.mod(x, 9.0) < 3.0)
    return edge | centre


def facade_panes(u: np.ndarray, z: np.ndarray, building: np.ndarray) -> np.ndarray:
    """Window panes on the face of primitive ``building`` (any int id) at ``u`` (m along the face) and ``z`` (m above
    the ground), all ``(n,)``: a grid 2.6 m wide, one row per 3 m storey.

    Returns a per-pane pseudo-random value in ``[0, 1)`` (the same for every hit on one pane, so that a pane
    behaves as a whole) and -1 on the wall.
    """
    window = (np.mod(u, 2.6) < 1.3) & (np.mod(z, 3.0) > 0.9) & (np.mod(z, 3.0) < 2.4)
    value = np.mod(np.sin(np.floor(u / 2.6) * 12.9898 + np.floor(z / 3.0) * 78.233 + building * 37.719) * 43758.5453,
                   1.0)
    return np.where(window, value, -1.0)


def ground_surface(config: SceneConfig, x: np.ndarray, y: np.ndarray, cross_offset: np.ndarray,
                   raised: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SemanticKITTI class and reflectance ``(n,)`` of ground hits at street points ``(x, y)`` m.

    ``cross_offset`` is each point's distance to the nearest cross-street centre line (m) and ``raised`` marks hits
    off the road (sidewalks, kerbs, yards): within a sidewalk width of a road they are sidewalk, farther out
    terrain (grass); road hits get lane markings.
    """
    walk = config.sidewalk_width_m
    sidewalk = (np.abs(y) < config.street_width_m / 2 + walk) | (cross_offset < config.cross_street_width_m / 2 + walk)
    label = np.where(raised, np.where(sidewalk, LABELS["sidewalk"], LABELS["terrain"]), LABELS["road"])
    reflectance = np.where(raised, np.where(sidewalk, 0.42, 0.38), np.where(road_paint(config, x, y), 0.7, 0.28))
    return label, reflectance
