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
        self_occlusion: directions hidden by the vehicle and roof rack, as ``(az_from, az_to, elev_below)``
            degrees (azimuth ``atan2(y, x)``, ``az_from < az_to``); rays there give no return. The defaults are
            read off the shadows in the real KITTI scans (boot, hood, a roof-rack mast on the right, the rear
            corners); use ``()`` for a free-standing sensor.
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
    self_occlusion: tuple[tuple[float, float, float], ...] = (
        (153.0, 180.0, -17.5), (-180.0, -153.0, -17.5), (-76.0, -55.0, -19.0), (-22.0, 30.0, -22.8),
        (132.0, 153.0, -23.5), (-153.0, -135.0, -23.5))

    def to_dict(self) -> dict:
        """Plain-data form (for ``simulation.json``)."""
        return dataclasses.asdict(self)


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
    ``az (W,)`` (radians), each ray turned by its own Gaussian elevation and azimuth jitter (to first order: the
    jitter is ~1e-4 rad, so the neglected terms are ~1e-8)."""
    ce, se = np.cos(elev).astype(np.float32)[:, None], np.sin(elev).astype(np.float32)[:, None]
    ca, sa = np.cos(az).astype(np.float32)[None, :], np.sin(az).astype(np.float32)[None, :]
    de, da = np.float32(np.radians(cfg.ray_jitter_sigma_deg)) * rng.standard_normal((2, len(elev), len(az)),
                                                                                    np.float32)
    cos_el, sin_el = ce - de * se, se + de * ce
    return np.stack([cos_el * (ca - da * sa), cos_el * (sa + da * ca), sin_el], -1)


def occluded(elev: np.ndarray, az: np.ndarray, cfg: NoiseConfig) -> np.ndarray:
    """``(H, W)`` bool: directions (row elevations ``(H,)``, column azimuths ``(W,)``, radians) hidden by the
    vehicle (``cfg.self_occlusion``)."""
    el_deg = np.degrees(elev)[:, None]
    az_deg = np.degrees(np.mod(az + np.pi, 2 * np.pi) - np.pi)[None, :]
    hidden = np.zeros((len(elev), len(az)), bool)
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
