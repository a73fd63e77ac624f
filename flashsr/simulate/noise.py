"""Sensor effects: beam jitter, mount pose, self-occlusion, dropouts, range noise and intensity.

A hit (range, surface normal, primitive) becomes a return or not through a small physical model:
received power ~ reflectance * cos(incidence)^0.5 / range^2, so a target is detected with probability
``1 / (1 + (r / r50)^6)`` where ``r50 = detection_range_m * sqrt(reflectance / 0.2 * cos^0.5)``. Dark paint, far
surfaces and grazing ground therefore drop out; glass (car and facade windows, :func:`glass`) is dark or returns
from behind the pane; a small uniform dropout rate remains. Ranges get Gaussian noise ``sigma = range_sigma_m +
range_sigma_per_m * r``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


#: The first simulator's self-occlusion table (az_from, az_to, elev_below) degrees: rectangular blocks.
LEGACY_SELF_OCCLUSION = (
    (153.0, 180.0, -17.5), (-180.0, -153.0, -17.5), (-76.0, -55.0, -19.0), (-22.0, 30.0, -22.8),
    (132.0, 153.0, -23.5), (-153.0, -135.0, -23.5))

#: KITTI's car and roof rack seen from its HDL-64E, fitted to the shadows in the real scans (lasers x 0.5 deg
#: azimuth bins empty in all six scans of two places; intersection-over-union 0.72, the rectangle table 0.52):
#: (shape, cx, cy, cz, hx, hy, hz) in the sensor frame, metres.
KITTI_EGO_BODY: tuple[tuple, ...] = (
    ("sphere", 1.809, 0.0, -1.193, 0.829, 1.038, 0.511),    # bonnet and windscreen: the arch ahead
    ("sphere", 0.366, -1.014, -0.282, 0.214, 0.13, 0.078),   # something on the right of the rack
    ("cylinder", -1.039, 0.368, -0.458, 0.069, 0.069, 0.3),  # rear rack posts
    ("cylinder", -1.039, -0.368, -0.458, 0.069, 0.069, 0.3),
    ("sphere", -1.705, 0.0, -0.803, 0.62, 0.978, 0.265),     # rear roof edge and tailgate
    ("cylinder", -0.755, 0.904, -0.681, 0.101, 0.101, 0.3),  # rear corners
    ("cylinder", -0.755, -0.904, -0.681, 0.101, 0.101, 0.3),
)

#: Firings per revolution of KITTI's HDL-64E at 10 Hz (0.1686-0.1707 deg mean step in the real scans, per-sequence
#: spin-rate spread around it) and the sensors it applies to with ``firings_per_rev="auto"``.
HDL64E_FIRINGS = (2090.0, 2170.0)
HDL64E_SENSORS = ("hdl64e-kitti", "kitti-tulip", "kitti-rangenet")


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor-effect parameters (angles in degrees, lengths in metres).

    Attributes:
        range_sigma_m, range_sigma_per_m: range noise ``sigma = a + b * r``.
        beam_offset_sigma_deg: fixed per-beam elevation error of a sensor unit (drawn once per sequence).
        ray_jitter_sigma_deg: per-ray elevation and azimuth noise.
        tilt_sigma_deg: fixed roll and pitch of the mount; wobble_sigma_deg: per-frame roll/pitch (suspension).
        height_sigma_m: per-sequence deviation of the mount height from ``sensor.mount_height_m``.
        detection_range_m: range at which a normal-incidence target of reflectance 0.2 is seen half the time.
        dropout_prob: uniform random dropout; glass_dropout_prob: chance that a car window gives no return.
        intensity_sigma: relative (log-normal) intensity noise.
        canopy_mean_free_path_m: tree canopies and hedges return from an exponentially distributed depth with this
            mean; rays that get through unhit pass on. fence_pass_prob: chance that a ray passes a fence.
        self_occlusion: directions hidden by the vehicle, as ``(az_from, az_to, elev_below)`` degrees (azimuth
            ``atan2(y, x)``, ``az_from < az_to``); rays there give no return. Rectangular blocks of the image:
            the simulator's first, coarse model of the KITTI car (:data:`LEGACY_SELF_OCCLUSION`); now ``()``
            by default, replaced by ``ego_body``.
        ego_body: the ego vehicle and roof rack as solids in the sensor frame, ``(shape, cx, cy, cz, hx, hy,
            hz)`` each (shape ``"box"``, ``"cylinder"`` (vertical) or ``"sphere"`` (ellipsoid); centre and
            half-extents in metres; z up from the sensor origin). Every ray is cast against them from its own
            emitter (heights, elevation offsets and all), once per sequence; rays that hit give no return, so the
            shadow's outline in the image follows from the geometry (the hood makes the arch in the lowest rows
            ahead). The default :data:`KITTI_EGO_BODY` was fitted to the shadows of the real KITTI scans (hood,
            boot, roof-rack posts, a box on the right, rear corners); ``()`` for a free-standing sensor.
        ego_jitter_m: per-sequence random shift (Gaussian sigma, metres, each axis) of each ego solid: domain
            randomisation of the mount position.
        firings_per_rev: laser firings per revolution, i.e. rays per beam per scan: ``(lo, hi)`` drawn uniformly
            once per sequence (spin-rate variation), one number, ``None`` for one ray per image column (the first
            simulator's choice), or ``"auto"``: the HDL-64E's 2,090-2,170 (what the real KITTI scans show, about
            0.169 deg per firing at 10 Hz) for the HDL-64E sensors (``hdl64e-kitti``, ``kitti-tulip``,
            ``kitti-rangenet``) and one per column for the others. With more firings than columns several
            returns fall into one pixel; the sensor-layout image keeps the last one in native point order (as
            ``project(order="last")`` does).
        azimuth_phase: with ``firings_per_rev``, each laser fires on its own azimuth grid, shifted by a random
            fraction (up to a quarter) of a firing step per sequence (the per-laser rotational offsets of a real
            unit), so the beams do not sample the same azimuths.
        rolling_shutter: the sensor moves on during the 0.1 s sweep (``SceneConfig.ego_speed_m`` per frame); each
            ray starts where the sensor is when it fires and the points stay in that instantaneous sensor frame,
            as in raw (not motion-compensated) KITTI scans: the sweep runs with increasing azimuth ``atan2(y,
            x)`` from the rear (``-180`` deg) and the frame's pose is the one when it faces forward, so the scene
            shows a seam behind the car (up to 1 m at 10 m/s; 1.1 m in the real SemanticKITTI frame).
        mount_pitch_deg: mean pitch of the sensor relative to the road (positive: nose down, so the road ahead
            appears higher), added to the drawn ``tilt_sigma_deg``; tilt makes the empty rows of the uniform
            image swing across azimuth.
    """

    range_sigma_m: float = 0.012
    range_sigma_per_m: float = 0.0002
    beam_offset_sigma_deg: float = 0.03
    ray_jitter_sigma_deg: float = 0.005
    tilt_sigma_deg: float = 0.3
    wobble_sigma_deg: float = 0.05
    height_sigma_m: float = 0.02
    detection_range_m: float = 70.0
    dropout_prob: float = 0.003
    glass_dropout_prob: float = 0.3
    intensity_sigma: float = 0.15
    canopy_mean_free_path_m: float = 0.3
    fence_pass_prob: float = 0.5
    self_occlusion: tuple[tuple[float, float, float], ...] = ()
    ego_body: tuple[tuple, ...] = KITTI_EGO_BODY
    ego_jitter_m: float = 0.02
    firings_per_rev: tuple[float, float] | float | str | None = "auto"
    azimuth_phase: bool = True
    rolling_shutter: bool = True
    mount_pitch_deg: float = 0.6

    def to_dict(self) -> dict:
        """Plain-data form (for ``simulation.json``)."""
        return dataclasses.asdict(self)

    @classmethod
    def legacy(cls, **changes) -> "NoiseConfig":
        """The sensor model before the sim-to-real work: one ray per column, rectangular self-occlusion, no
        ego motion (bit-identical scans to that simulator with ``SceneConfig.legacy()``)."""
        return cls(**{**dict(self_occlusion=LEGACY_SELF_OCCLUSION, ego_body=(), ego_jitter_m=0.0,
                             firings_per_rev=None, azimuth_phase=False, rolling_shutter=False,
                             mount_pitch_deg=0.0), **changes})

    def firings(self, sensor_name: str, width: int, rng: np.random.Generator | None) -> int | None:
        """Rays per beam for one sequence of ``sensor_name`` (None: one per column); draws from ``rng`` for a
        range."""
        value = self.firings_per_rev
        if value == "auto":
            value = HDL64E_FIRINGS if sensor_name in HDL64E_SENSORS else None
        elif isinstance(value, str):
            raise ValueError(f"firings_per_rev must be 'auto', a number, [lo, hi] or null, got {value!r}")
        if value is None:
            return None
        lo, hi = (value, value) if np.isscalar(value) else value
        n = lo if hi <= lo or rng is None else rng.uniform(lo, hi)
        return max(int(round(n)), 1)


@dataclass(frozen=True)
class Calibration:
    """One sensor unit on one vehicle (fixed for a sequence).

    ``beam_offset`` ``(H,)`` radians per row (row order), ``roll``/``pitch`` radians, ``height_m`` metres above
    the road.
    """

    beam_offset: np.ndarray
    roll: float
    pitch: float
    height_m: float


def draw_calibration(beams: int, mount_height_m: float, cfg: NoiseConfig, rng: np.random.Generator) -> Calibration:
    """Draw a unit's per-beam elevation offsets, mount tilt and height."""
    offset = np.radians(rng.normal(0.0, cfg.beam_offset_sigma_deg, beams))
    roll, pitch = np.radians(rng.normal(0.0, cfg.tilt_sigma_deg, 2))
    return Calibration(offset, float(roll), float(pitch), mount_height_m + float(rng.normal(0, cfg.height_sigma_m)))


def ray_directions(elev: np.ndarray, az: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """Unit sensor-frame ray directions ``(H, W, 3)`` float32 for row elevations ``elev (H,)`` and column azimuths
    ``az (W,)`` or per-ray azimuths ``(H, W)`` (radians; or their ``(cos, sin)`` as float32 arrays), each ray turned
    by its own Gaussian elevation and azimuth jitter (to first order: the jitter is ~1e-4 rad, so the neglected
    terms are ~1e-8)."""
    ce, se = np.cos(elev).astype(np.float32)[:, None], np.sin(elev).astype(np.float32)[:, None]
    if isinstance(az, tuple):  # precomputed (cos, sin) float32
        ca, sa = az
    else:
        az = az if az.ndim == 2 else az[None, :]
        ca, sa = np.cos(az).astype(np.float32), np.sin(az).astype(np.float32)
    de, da = np.float32(np.radians(cfg.ray_jitter_sigma_deg)) * rng.standard_normal((2, len(elev), ca.shape[-1]),
                                                                                    np.float32)
    cos_el, sin_el = ce - de * se, se + de * ce
    return np.stack([cos_el * (ca - da * sa), cos_el * (sa + da * ca), sin_el], -1)


def occluded(elev: np.ndarray, az: np.ndarray, cfg: NoiseConfig) -> np.ndarray:
    """``(H, W)`` bool: directions (row elevations ``(H,)``, column azimuths ``(W,)`` or per ray ``(H, W)``,
    radians) hidden by the vehicle (``cfg.self_occlusion``)."""
    el_deg = np.degrees(elev)[:, None]
    az_deg = np.degrees(np.mod(az + np.pi, 2 * np.pi) - np.pi)
    az_deg = az_deg if az_deg.ndim == 2 else az_deg[None, :]
    hidden = np.zeros((len(elev), az_deg.shape[-1]), bool)
    for az_from, az_to, below in cfg.self_occlusion:
        hidden |= (az_deg >= az_from) & (az_deg <= az_to) & (el_deg < below)
    return hidden


def detection_prob(r: np.ndarray, reflectance: np.ndarray, cos_inc: np.ndarray, cfg: NoiseConfig) -> np.ndarray:
    """Chance of a return from range ``r`` m, reflectance 0-1 and incidence cosine (all ``(n,)``)."""
    r50_sq = cfg.detection_range_m ** 2 * (reflectance / 0.2) * np.sqrt(cos_inc)
    x = r * r / np.maximum(r50_sq, 1e-6)
    return 1.0 / (1.0 + x * x * x)


def glass(car_window: np.ndarray, pane: np.ndarray, cfg: NoiseConfig,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What glass does to hits ``(n,)``: returns ``(extra_depth_m, dark)``.

    Car windows (``car_window`` bool) are dark with ``cfg.glass_dropout_prob``, else show the seats 0.3-1.5 m
    behind. Facade panes (``pane`` value in ``[0, 1)`` per pane, -1 on walls) act per pane: dark (10%), showing the
    room 0.5-4.5 m behind (70%) or reflecting like the wall (20%).
    """
    dark = (pane >= 0) & (pane < 0.1)
    depth = np.zeros(len(pane), np.float32)
    room = np.flatnonzero((pane >= 0.1) & (pane < 0.8))
    depth[room] = 0.5 + 4.0 * np.mod(pane[room] * 7.3, 1.0)
    car = np.flatnonzero(car_window)
    dark[car] = rng.random(len(car)) < cfg.glass_dropout_prob
    depth[car] = rng.uniform(0.3, 1.5, len(car))
    return depth, dark


def apply_returns(r: np.ndarray, reflectance: np.ndarray, cos_inc: np.ndarray, retro: np.ndarray,
                  cfg: NoiseConfig, rng: np.random.Generator, min_range: float,
                  max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn hits into returns.

    Args:
        r: ``(n,)`` hit ranges, metres (finite). reflectance (0 = dark, never returns), cos_inc: ``(n,)``.
        retro: ``(n,)`` bool, retro-reflective (signs: bright at any angle).

    Returns:
        ``(range, intensity)``: ``(n,)`` float32; range 0 where there is no return, intensity in 0-1.
    """
    n = len(r)
    keep = rng.random(n, np.float32) < detection_prob(r, reflectance, cos_inc, cfg) * (1.0 - cfg.dropout_prob)
    keep &= reflectance > 0
    noise = rng.standard_normal((2, n), np.float32)
    r = r + noise[0] * (cfg.range_sigma_m + cfg.range_sigma_per_m * r)
    keep &= (r > min_range) & (r <= max_range)
    shade = np.where(retro, 1.0, 0.6 + 0.4 * cos_inc)
    intensity = np.clip(reflectance * shade * np.exp(cfg.intensity_sigma * noise[1]), 0.0, 1.0)
    return np.where(keep, r, 0.0).astype(np.float32), np.where(keep, intensity, 0.0).astype(np.float32)
