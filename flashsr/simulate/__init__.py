"""Built-in LiDAR simulator: procedural streets ray-cast with any sensor's beam pattern.

Typical use::

    from flashsr.simulate import simulate_scan
    scan = simulate_scan("hdl64e-kitti", seed=0)          # one frame
    scan.points   # (N, 4) float32 x, y, z, intensity (sensor frame, metres; KITTI .bin layout)
    scan.labels   # (N,) uint32 SemanticKITTI labels (instance << 16 | class)

For sequences build the scene once and step through frames with :class:`Simulator` (what ``flashsr simulate``
does). The sensor model follows the real KITTI HDL-64E (``NoiseConfig``: ~2,130 firings per laser per turn, so
several returns compete for each image pixel; the ego car and roof rack as solids; the rolling shutter of the
sweep; mount pitch) and the streets are randomised per sequence (``SceneConfig``); ``NoiseConfig.legacy()`` with
``SceneConfig.legacy()`` is the first simulator, bit for bit. :mod:`flashsr.simulate.realism` scores scans
against real ones (``benchmarks/bench_sim_realism.py``). Every random draw comes from a stream of ``(seed, sequence, purpose, index)`` (see
:func:`flashsr.simulate.scene.rng_stream`), so the same seed gives the same bytes and any frame can be made alone.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from flashsr.projection import point_columns
from flashsr.sensors import Sensor, get_sensor
from flashsr.simulate import raycast
from flashsr.simulate.noise import NoiseConfig, apply_returns, draw_calibration, glass, occluded, ray_directions
from flashsr.simulate.scene import (BOX, CABIN, CYLINDER, FACADE, LABELS, POROUS, RETRO, SPHERE, VEGETATION, Scene,
                                    SceneConfig, facade_panes, generate_scene, ground_surface, rng_stream)

__all__ = ["LABELS", "NoiseConfig", "Scene", "SceneConfig", "SimScan", "Simulator", "generate_scene",
           "ray_azimuths", "simulate_scan"]


@dataclass
class SimScan:
    """One simulated scan.

    Attributes:
        points: ``(N, 4)`` float32 ``x, y, z, intensity`` in the sensor frame (metres, intensity 0-1), in native
            order: laser by laser from the top beam, each sweeping azimuth up from 0 (like KITTI files).
        labels: ``(N,)`` uint32 ``instance << 16 | class`` (SemanticKITTI ids, :data:`LABELS`).
        rows: ``(N,)`` int64 image row of each point (``sensor.row0`` order).
        range_image: ``(H, W)`` float32 metres in the sensor's own layout, 0 = no return.
        label_image: ``(H, W)`` uint32 labels of ``range_image`` (0 where empty).
        pose: ``(4, 4)`` float64 sensor-to-world transform (world of :meth:`Scene.to_world`, z up).
    """

    points: np.ndarray
    labels: np.ndarray
    rows: np.ndarray
    range_image: np.ndarray
    label_image: np.ndarray
    pose: np.ndarray


@lru_cache(maxsize=32)
def ray_azimuths(sensor: Sensor) -> np.ndarray:
    """Azimuth ``atan2(y, x)`` of the ray cast for each column, ``(W,)`` radians in ``[0, 2 pi)``: the centre of the
    azimuth range that :func:`flashsr.projection.point_columns` puts into that column (so every ray lands in its
    own column), kept a quarter step away from 0 where the column allows it, so that jitter never moves a ray
    across the start of a ring."""
    def columns(a: np.ndarray) -> np.ndarray:
        return point_columns(np.cos(a), np.sin(a), sensor)

    step = 2 * np.pi / sensor.width
    fine = (np.arange(16 * sensor.width) + 0.5) * (step / 16)
    col = columns(fine)
    mean = np.arctan2(np.bincount(col, np.sin(fine), sensor.width), np.bincount(col, np.cos(fine), sensor.width))
    # a column that no direction maps to (TULIP's convention has one) keeps its nominal direction
    nominal = (np.arange(sensor.width) + 0.5) * step
    centre = np.mod(np.where(np.bincount(col, minlength=sensor.width) > 0, mean, nominal), 2 * np.pi)
    near_zero = np.minimum(centre, 2 * np.pi - centre) < step / 4
    moved = np.mod(centre + np.where(near_zero, step / 4, 0.0), 2 * np.pi)
    return np.where(columns(moved) == columns(centre), moved, centre)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix ``(3, 3)`` about unit ``axis`` by ``angle`` radians."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _mount_rotation(slope: np.ndarray, roll: float, pitch: float) -> np.ndarray:
    """Sensor rotation ``(3, 3)`` in a level frame along the heading: the vehicle follows the road gradient
    ``slope`` ``(2,)`` (in that frame), the sensor adds roll and pitch (radians)."""
    normal = np.array([-slope[0], -slope[1], 1.0]) / np.hypot(1.0, np.hypot(*slope))
    axis = np.cross([0.0, 0.0, 1.0], normal)
    follow = _rotation(axis / max(np.linalg.norm(axis), 1e-12), np.arccos(normal[2])) if np.any(axis) else np.eye(3)
    return follow @ _rotation(np.array([0.0, 1.0, 0.0]), pitch) @ _rotation(np.array([1.0, 0.0, 0.0]), roll)


@dataclass
class _Pose:
    """The sensor at one frame: ``street`` ``(3,)`` street coordinates (along, lateral, height above the road,
    metres), ``world`` ``(2,)`` world x, y, ``heading`` radians and ``to_local`` ``(2, 2)`` world -> sensor-centred
    rotation of horizontal vectors."""

    street: np.ndarray
    world: np.ndarray
    heading: float
    to_local: np.ndarray


class Simulator:
    """Casts one sensor's scans in a :class:`Scene`, frame by frame.

    Args:
        sensor: a :class:`Sensor` or a built-in name.
        scene: from :func:`generate_scene`.
        noise: sensor effects (defaults: :class:`NoiseConfig`).
        seed, sequence: select the random streams (sensor calibration and per-frame noise).

    Attributes (fixed for the sequence): ``firings`` rays per beam per scan (None: one per image column),
    ``ray_az`` ``(H, W')`` radians and ``ego_mask`` ``(H, W')`` bool (rays hidden by the vehicle), both with
    rows in ascending elevation.
    """

    def __init__(self, sensor: Sensor | str, scene: Scene, noise: NoiseConfig | None = None, *, seed: int = 0,
                 sequence: int = 0) -> None:
        self.sensor = get_sensor(sensor)
        self.scene = scene
        self.noise = noise or NoiseConfig()
        self.seed, self.sequence = seed, sequence
        self.calib = draw_calibration(self.sensor.beams, self.sensor.mount_height_m, self.noise,
                                      rng_stream(seed, sequence, 4))
        extra = rng_stream(seed, sequence, 8)  # the unit's firing grid and the ego body (own stream)
        elev = np.radians(self.sensor.row_elevations_deg())
        self._order = np.argsort(elev, kind="stable")  # sorted position -> image row
        self._elev = elev[self._order]
        self._heights = self.sensor.row_heights_m()[self._order]
        h = self.sensor.beams
        self.firings = self.noise.firings(self.sensor.name, self.sensor.width, extra)
        if self.firings is None:  # one ray per image column, at the column's centre
            self._az = ray_azimuths(self.sensor)
            ray_az = np.broadcast_to(self._az, (h, len(self._az)))
        else:  # each laser fires on a grid of `firings` azimuths, shifted by its own phase
            step = 2 * np.pi / self.firings
            self._az = (np.arange(self.firings) + 0.5) * step
            # (within a quarter step, so that no ray comes near azimuth 0, where a beam's sweep starts)
            phase = extra.uniform(-0.25, 0.25, h) * step if self.noise.azimuth_phase else np.zeros(h)
            ray_az = np.mod(self._az[None, :] + phase[:, None], 2 * np.pi)
        self._ray_az = self.ray_az = ray_az  # (H, W') azimuth of every ray, rows in sorted position
        w = ray_az.shape[1]
        self._trig = (np.cos(ray_az).astype(np.float32), np.sin(ray_az).astype(np.float32))
        # native point order: top beam first, each beam sweeping azimuth up from 0 (flat ray index)
        sweep = np.argsort(ray_az, axis=1, kind="stable")
        self._native_order = (np.arange(h)[::-1, None] * w + sweep[::-1]).ravel()
        self.max_range = min(self.sensor.max_range, scene.config.max_range_m or np.inf)
        self._pad = float(np.abs(self._heights).max()) + 0.05
        self._shift = None
        if self.noise.rolling_shutter and scene.config.ego_speed_m:
            # the sweep runs from the rear (atan2 = -pi) with increasing azimuth; the pose is the mid-sweep one
            frac = np.mod(ray_az + np.pi, 2 * np.pi) / (2 * np.pi) - 0.5
            self._shift = np.zeros((h, w, 3), np.float32)
            self._shift[..., 0] = frac * scene.config.ego_speed_m
        hidden = occluded(self._elev, ray_az, self.noise)  # vehicle body: "hit" at 0.1 m, no return
        if self.noise.ego_body:
            hidden |= self._ego_shadow(extra)
        self.ego_mask = hidden.reshape(h, w)
        self._blocked = np.where(hidden.ravel(), 0.1, np.inf).astype(np.float32)

    def _ego_shadow(self, rng: np.random.Generator) -> np.ndarray:
        """``(H, W')`` bool: the rays (sorted rows, nominal directions, each from its emitter) that hit the ego
        body (``noise.ego_body``, each solid shifted by this sequence's ``ego_jitter_m`` draw)."""
        shapes = {"box": BOX, "cylinder": CYLINDER, "sphere": SPHERE}
        body = np.array([[float(v) for v in solid[1:7]] for solid in self.noise.ego_body])
        kind = np.array([shapes[str(solid[0])] for solid in self.noise.ego_body])
        center = body[:, :3] + rng.normal(0.0, self.noise.ego_jitter_m, (len(body), 3)) * (self.noise.ego_jitter_m > 0)
        el = (self._elev + self.calib.beam_offset[self._order])[:, None]
        az = self._ray_az
        dirs = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)
        origins = np.zeros((len(el), 3))
        origins[:, 2] = self._heights
        rays = raycast.Rays.build(origins, dirs, self._elev, self._az)
        n = len(body)
        prims = raycast.Primitives(center, np.abs(body[:, 3:]), np.zeros(n), kind, np.zeros(n, np.float32),
                                   np.zeros(n))
        far = raycast.Street(-1e4, np.array([0.0, 1e6]), 1e6, 1.0, 0.0, np.zeros((0, 2)), 0.0)
        hits = raycast.cast(rays, prims, far, 10.0, rng, self._pad)
        return (hits.prim >= 0).reshape(rays.shape)

    def _pose(self, frame: int) -> _Pose:
        """Where the sensor is at ``frame``: the ego drives its lane at ``ego_speed_m`` per frame."""
        cfg = self.scene.config
        street = np.array([cfg.lead_m() + frame * cfg.ego_speed_m, -cfg.ego_lane_offset_m, self.calib.height_m])
        world, heading = self.scene.to_world(street[None])
        c, s = np.cos(heading[0]), np.sin(heading[0])
        return _Pose(street, world[0, :2], float(heading[0]), np.array([[c, s], [-s, c]]))

    def _rays(self, rotation: np.ndarray, slope: np.ndarray,
              rng: np.random.Generator) -> tuple[raycast.Rays, np.ndarray, np.ndarray]:
        """Rays in the sensor-centred street frame, plus the sensor-frame origins ``(H, 3)`` and unit dirs
        ``(H, W, 3)`` (float32). ``rotation``: sensor to sensor-centred frame; ``slope`` ``(2,)`` the road's
        gradient in that frame."""
        az = self._az if self.firings is None else self._trig
        dirs = ray_directions(self._elev + self.calib.beam_offset[self._order], az, self.noise, rng)
        origins = np.zeros((len(dirs), 3))
        origins[:, 2] = self._heights
        shear = np.array([[1, 0, 0], [0, 1, 0], [-slope[0], -slope[1], 1.0]])  # z -> height above the road
        m = (shear @ rotation).astype(np.float32)
        offsets = None if self._shift is None else self._shift @ m.T
        return raycast.Rays.build(origins @ m.T, dirs @ m.T, self._elev, self._az, offsets), origins, dirs

    def _primitives(self, frame: int, pose: _Pose) -> tuple[raycast.Primitives, np.ndarray]:
        """Scene primitives near the sensor, in the sensor-centred frame, and their scene indices."""
        scene = self.scene
        center = scene.at_frame(frame)
        idx = np.flatnonzero(np.abs(center[:, 0] - pose.street[0]) < self.max_range + 60.0)
        world, heading = scene.to_world(center[idx])
        local = np.column_stack([(world[:, :2] - pose.world) @ pose.to_local.T, world[:, 2] - pose.street[2]])
        surface = scene.surface[idx]
        prims = raycast.Primitives(local, scene.half[idx], scene.yaw[idx] + heading - pose.heading, scene.shape[idx],
                                   np.where(surface == VEGETATION, self.noise.canopy_mean_free_path_m, 0.0),
                                   np.where(surface == POROUS, self.noise.fence_pass_prob, 0.0))
        return prims, idx

    def _street(self, pose: _Pose) -> raycast.Street:
        """The ground (road, kerbs, cross streets) in the sensor-centred frame."""
        scene, cfg = self.scene, self.scene.config
        cross = scene.cross_streets[np.abs(scene.cross_streets - pose.street[0]) < self.max_range + 20.0]
        phi = cross / scene.radius
        outward = np.sign(scene.radius) * np.column_stack([np.sin(phi), -np.cos(phi)])
        half = cfg.street_width_m / 2
        road_z = -pose.street[2] + scene.crown * min((pose.street[1] / half) ** 2, 1.0)  # crown under the ego
        return raycast.Street(road_z, pose.to_local @ (np.array([0.0, scene.radius]) - pose.world),
                              scene.radius, half, cfg.curb_height_m, outward @ pose.to_local.T,
                              cfg.cross_street_width_m / 2, scene.crown)

    def _returns(self, hits: raycast.Hits, rays: raycast.Rays, pose: _Pose, street: raycast.Street,
                 scene_idx: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Range ``(H*W,)`` (0 = none), intensity and label (uint32) per ray from the nearest hits."""
        scene, w = self.scene, rays.shape[1]
        sid = np.where(hits.prim >= 0, scene_idx[np.maximum(hits.prim, 0)], -1)  # scene primitive, -1: none
        obj = np.maximum(sid, 0)
        ground = (hits.prim <= raycast.ROAD) & (hits.prim >= raycast.CURB)
        t = np.where(np.isfinite(hits.t), hits.t, 0.0)
        surface = np.where(sid >= 0, scene.surface[obj], -1)
        label = np.where(sid >= 0, scene.label[obj] | (scene.instance[obj] << 16), 0)
        reflectance = np.where(sid >= 0, scene.reflectance[obj], np.float32(0.0))
        g = np.flatnonzero(ground)
        o = rays.ray_origins(g)
        px, py = (o[k] + t[g] * rays.dirs[k, g] for k in range(2))
        label[g], reflectance[g] = ground_surface(scene.config, pose.street[0] + street.along(px, py),
                                                  street.lateral(px, py), street.cross_offset(px, py),
                                                  hits.prim[g] != raycast.ROAD)
        pane = np.full(len(t), -1.0)
        f = np.flatnonzero(surface == FACADE)
        (lx, ly, lz), (hx, hy, hz) = hits.local[:, f], scene.half[obj[f]].T
        pane[f] = facade_panes(np.where(np.abs(ly) >= np.abs(lx), lx * hx, ly * hy), (lz + 1) * hz, obj[f])
        depth, dark = glass((surface == CABIN) & (hits.normal[2] < 0.7), pane, self.noise, rng)
        cos_inc = np.abs((hits.normal * rays.dirs).sum(axis=0)) / np.linalg.norm(rays.dirs, axis=0)
        reflectance = np.where(dark | ((sid < 0) & ~ground), 0.0, reflectance)
        r, intensity = apply_returns(t + depth, reflectance, cos_inc, surface == RETRO, self.noise, rng,
                                     self.sensor.min_range, self.max_range)
        return r, intensity, np.where(r > 0, label, 0).astype(np.uint32)

    def _orientation(self, frame: int, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
        """Sensor rotation ``(3, 3)`` in the sensor-centred frame at ``frame`` (road gradient, mount tilt and this
        frame's wobble) and the road gradient ``(2,)`` in that frame."""
        slope = pose.to_local @ self.scene.slope
        wobble = rng_stream(self.seed, self.sequence, 6, frame).normal(0.0, self.noise.wobble_sigma_deg, 2)
        roll, pitch = np.radians(wobble)
        pitch += np.radians(self.noise.mount_pitch_deg)
        follow = slope
        if self.scene.crown:  # the car stands on the cambered road: it rolls with the surface under it
            half = self.scene.config.street_width_m / 2
            u = float(np.clip(pose.street[1], -half, half))
            follow = slope + np.array([0.0, -2 * self.scene.crown * u / half ** 2])
        return _mount_rotation(follow, self.calib.roll + roll, self.calib.pitch + pitch), slope

    def sensor_pose(self, frame: int) -> np.ndarray:
        """Sensor-to-world transform ``(4, 4)`` at ``frame`` (world: x, y of :meth:`Scene.to_world`, z up)."""
        pose = self._pose(frame)
        world = np.eye(4)
        world[:3, :3] = _rotation(np.array([0.0, 0.0, 1.0]), pose.heading) @ self._orientation(frame, pose)[0]
        world[:3, 3] = [*pose.world, pose.street[2] + float(self.scene.slope @ pose.world)]
        return world

    def scan(self, frame: int = 0) -> SimScan:
        """Simulate frame ``frame`` (>= 0)."""
        rng = rng_stream(self.seed, self.sequence, 5, frame)
        pose = self._pose(frame)
        rotation, slope = self._orientation(frame, pose)
        rays, origins, dirs = self._rays(rotation, slope, rng)
        prims, scene_idx = self._primitives(frame, pose)
        street = self._street(pose)
        hits = raycast.cast(rays, prims, street, self.max_range, rng, self._pad, self._blocked)
        r, intensity, label = self._returns(hits, rays, pose, street, scene_idx, rng)

        h, w = rays.shape
        ray = self._native_order[r[self._native_order] > 0]
        pos = ray // w
        xyz = origins[pos] + r[ray, None].astype(np.float64) * dirs.reshape(h * w, 3)[ray]
        # image column: the ray's own with one ray per column, else where the point falls (as projecting it would)
        col = ray % w if self.firings is None else point_columns(xyz[:, 0], xyz[:, 1], self.sensor)
        rows = self._order[pos]
        width = self.sensor.width
        winner = np.full(h * width, -1, np.int64)  # several firings per pixel: the last in native order wins
        np.maximum.at(winner, rows * width + col, np.arange(len(ray)))
        filled = np.flatnonzero(winner >= 0)
        image = np.zeros(h * width, np.float32)
        label_image = np.zeros(h * width, np.uint32)
        image[filled], label_image[filled] = r[ray[winner[filled]]], label[ray[winner[filled]]]
        image, label_image = image.reshape(h, width), label_image.reshape(h, width)
        points = np.concatenate([xyz, intensity[ray, None]], axis=1).astype(np.float32)
        return SimScan(points, label[ray], rows.astype(np.int64), image, label_image, self.sensor_pose(frame))


def simulate_scan(sensor: Sensor | str = "hdl64e-kitti", seed: int = 0, frame: int = 0, *,
                  scene_config: SceneConfig | None = None, noise: NoiseConfig | None = None,
                  sequence: int = 0) -> SimScan:
    """One scan of frame ``frame`` of sequence ``sequence`` (same result as the CLI's file for that frame)."""
    scene = generate_scene(scene_config or SceneConfig(), seed, sequence, frame + 1)
    return Simulator(sensor, scene, noise, seed=seed, sequence=sequence).scan(frame)
