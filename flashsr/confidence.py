"""Confidence of every predicted point: the calibrated probability that it lies on a real surface.

A predicted pixel's confidence is read from a small table (:class:`ConfidenceTable`) by what the input says
about it, its *bracket*: the two measured rows around it.

- **bracketed**: both measured rows hold a return; the bin of their relative range jump
  ``|r_a - r_b| / min(r_a, r_b)`` (:func:`flashsr.surface.bracket_jump`) picks the value. Smooth surfaces (ground,
  walls) jump little, depth edges a lot;
- **open**: one of the two is empty (sky, a dark surface, out of range);
- **beyond**: rows outside the input's measured rows (above the top beam or below the bottom one): outside the
  sensor's measured vertical field of view (the output policy drops them unless asked, :mod:`flashsr.infer`).

Each kind has two values: for predictions that agree with the strongest interpolation (``bilinear_skip``, within
:data:`AGREE_TOL`) and for those that depart from it. Two estimators that agree are more often right, and points
that depart from the interpolation are what hurt a robot's odometry most (``benchmarks/README.md``, "Downstream").

The output policy also asks where a point lies: :func:`ground_level` reads a scan's ground level from its
measured points, :func:`near_ground` marks the predicted points close above it and :func:`ground_brackets` the
brackets whose two measured points both lie on it (:mod:`flashsr.infer`).

Measured points have confidence 1. Each value is the fraction of predicted points of that kind that land within
:attr:`ConfidenceTable.tolerance_m` of the true range *and* where the sensor has a return, measured on simulated
scans (never on real ones) by :func:`calibrate`; ``benchmarks/calibrate_confidence.py`` makes the shipped tables
(``flashsr/weights/pretrained.json``, key ``confidence``) and ``tests/test_confidence.py`` checks them against the
real KITTI scans. The table depends on the model, not on the frame, so the confidence costs one interpolation
and one table look-up per pixel.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Mapping

import numpy as np

from flashsr.sensors import Sensor
from flashsr.surface import bracket_jump

#: Lower edges of the jump bins (relative jump; the last bin is open above).
JUMP_EDGES = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)
#: Kinds of output pixel (:func:`bracket_kind`) besides the jump bins ``0..len(JUMP_EDGES)-1``; ``KINDS`` of them
#: have a confidence of their own (the jump bins, open, beyond).
MEASURED, OPEN, BEYOND = -1, len(JUMP_EDGES), len(JUMP_EDGES) + 1
KINDS = BEYOND + 1

#: The kind of the smoothest bracket (the first jump bin: the two measured rows differ by under 5 %).
SMOOTH = 0
#: Ground level of a scan (:func:`ground_level`): this percentile of the heights of its measured points that lie
#: 3-30 m away horizontally.
GROUND_PERCENTILE = 15.0
#: A predicted point lower than this above its scan's ground level counts as ground (:func:`near_ground`).
GROUND_MARGIN_M = 0.3

#: A prediction *departs* from the strongest interpolation where they differ by more than this share of the
#: interpolated range (or where only one of them has a return).
AGREE_TOL = 0.03


@dataclass(frozen=True)
class ConfidenceTable:
    """Probability that a predicted point is right, by its bracket and whether it departs from the interpolation
    (module docstring).

    Attributes:
        agree: one value per kind (the bins of :data:`JUMP_EDGES`, then open, then beyond) for predictions within
            :data:`AGREE_TOL` of the strongest interpolation (``bilinear_skip``).
        depart: the same kinds, for predictions that depart from it.
        tolerance_m: what "right" meant when the table was measured: ``|pred - true| < tolerance_m`` metres.
    """

    agree: tuple[float, ...]
    depart: tuple[float, ...]
    tolerance_m: float = 0.5

    def __post_init__(self) -> None:
        values = (*self.agree, *self.depart)
        if len(self.agree) != KINDS or len(self.depart) != KINDS or not all(0.0 <= v <= 1.0 for v in values):
            raise ValueError(f"a confidence table needs {KINDS} values in [0, 1] for agree and for depart, "
                             f"got {self}")

    @classmethod
    def from_dict(cls, data: Mapping) -> "ConfidenceTable":
        """The inverse of :meth:`to_dict` (catalogue entries)."""
        return cls(tuple(float(v) for v in data["agree"]), tuple(float(v) for v in data["depart"]),
                   float(data.get("tolerance_m", 0.5)))

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def lookup(self, kind: np.ndarray, departs: np.ndarray) -> np.ndarray:
        """The confidence (float32, the shape of ``kind``) of pixels of kind ``kind`` (:func:`bracket_kind`) that
        do or do not depart from the interpolation (bool, same shape); 1 on measured rows."""
        values = np.array([*self.agree, *self.depart, 1.0], np.float32)  # index -1: measured
        return values[np.where(kind == MEASURED, -1, kind + KINDS * departs)]


def departs_from(pred_m: np.ndarray, interp_m: np.ndarray, tol: float = AGREE_TOL) -> np.ndarray:
    """Where a prediction departs from the interpolation (both ``(..., H, W)`` metres): their difference exceeds
    ``tol`` of the interpolated range, or only one of them has a return."""
    with np.errstate(invalid="ignore"):
        return np.where(interp_m > 0, np.abs(pred_m - interp_m) > tol * interp_m, pred_m > 0)


#: The table of the strongest interpolation (``bilinear_skip``, which never departs from itself: its ``depart``
#: values are its ``agree`` ones) on simulated HDL-64E scans (``benchmarks/calibrate_confidence.py
#: bilinear_skip``): used for every model without a table of its own.
DEFAULT_TABLE = ConfidenceTable(agree=(0.832, 0.728, 0.776, 0.707, 0.362, 0.061, 0.012, 0.578, 0.797),
                                depart=(0.832, 0.728, 0.776, 0.707, 0.362, 0.061, 0.012, 0.578, 0.797))


def ground_level(xyz: np.ndarray) -> float | None:
    """Height (m, sensor frame, z up) of the ground under a scan from its measured points ``(N, >=3)`` metres:
    the :data:`GROUND_PERCENTILE` percentile of the heights of the points 3-30 m away horizontally (the ground
    is the largest low surface around a vehicle or robot, whatever the sensor's mounting height); None with fewer
    than 100 such points."""
    xyz = np.asarray(xyz)
    return _ground_level(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))


def _ground_level(z: np.ndarray, horizontal: np.ndarray) -> float | None:
    z = z[(horizontal > 3.0) & (horizontal < 30.0)]
    return float(np.percentile(z, GROUND_PERCENTILE)) if len(z) >= 100 else None


def near_ground(range_m: np.ndarray, sensor: Sensor, factor: int, offset: int = 0,
                margin_m: float = GROUND_MARGIN_M) -> np.ndarray:
    """``(B, H, W)`` bool: the pixels of ``(B, H, W)`` range images in metres on ``sensor``'s rows (measured rows
    ``offset::factor`` filled in; any width: a crop works too) whose point lies less than ``margin_m`` above the
    frame's ground level (:func:`ground_level` of the measured rows' points; ``-sensor.mount_height_m`` where
    they are too few). Heights come from the rows' elevations and emitter heights, so no azimuth is needed."""
    image = np.asarray(range_m, np.float64)
    if image.ndim != 3 or image.shape[1] != sensor.beams:
        raise ValueError(f"expected (B, {sensor.beams}, W) range images for {sensor.name!r}, got {image.shape}")
    z, level = _heights(image, sensor, np.arange(sensor.beams), offset, factor)
    return z < level[:, None, None] + margin_m


def ground_brackets(low_m: np.ndarray, sensor: Sensor, factor: int, offset: int = 0,
                    margin_m: float = GROUND_MARGIN_M) -> np.ndarray:
    """``(B, factor*h, W)`` bool: the predicted pixels of *ground brackets*, whose two measured points (of
    ``(B, h, W)`` measured rows in metres, rows ``offset::factor`` of ``sensor``) both lie less than ``margin_m``
    above the frame's ground level (as in :func:`near_ground`). On a ground bracket an interpolated point lies on
    the ground whatever the range jump: its error runs along the ground, not off it."""
    low = np.asarray(low_m, np.float64)
    h = low.shape[-2] if low.ndim == 3 else 0
    if low.ndim != 3 or offset + factor * (h - 1) >= sensor.beams:
        raise ValueError(f"expected (B, h, W) measured rows {offset}::{factor} of {sensor.name!r}, got {low.shape}")
    z, level = _heights(low, sensor, np.arange(offset, sensor.beams, factor)[:h], 0, 1)
    ground = (low > 0) & (z < level[:, None, None] + margin_m)
    return on_brackets(np.zeros((len(low), factor * h, low.shape[-1]), bool), ground[:, :-1] & ground[:, 1:],
                        factor, offset)


def ground_levels(low_m: np.ndarray, sensor: Sensor, factor: int, offset: int = 0) -> np.ndarray:
    """``(B,)`` metres: the ground level of each frame of ``(B, h, W)`` measured rows ``offset::factor`` of
    ``sensor`` (:func:`ground_level` of their points; ``-sensor.mount_height_m`` where they are too few)."""
    low = np.asarray(low_m, np.float64)
    return _heights(low, sensor, np.arange(offset, sensor.beams, factor)[:low.shape[-2]], 0, 1)[1]


def _heights(image: np.ndarray, sensor: Sensor, rows: np.ndarray, offset: int,
             factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Heights (m) of the points of ``(B, len(rows), W)`` range images on ``sensor``'s ``rows``, and each frame's
    ground level ``(B,)`` from the rows ``offset::factor`` of the image (the measured ones)."""
    elev = np.radians(sensor.row_elevations_deg())[rows][:, None]
    z = image * np.sin(elev) + sensor.row_heights_m()[rows][:, None]
    horizontal = image * np.cos(elev)
    levels = []
    for b in range(len(image)):
        valid = image[b, offset::factor] > 0
        level = _ground_level(z[b, offset::factor][valid], horizontal[b, offset::factor][valid])
        levels.append(-sensor.mount_height_m if level is None else level)
    return z, np.asarray(levels)


def bracket_kind(low_m: np.ndarray, factor: int, offset: int = 0) -> np.ndarray:
    """Kind of every output pixel from ``(..., h, W)`` measured rows in metres -> ``(..., factor*h, W)`` int8:
    ``-1`` measured row, ``0..len(JUMP_EDGES)-1`` the jump bin of a bracketed pixel, ``OPEN`` a bracket with an
    empty row, ``BEYOND`` a row outside the measured ones."""
    low = np.asarray(low_m)
    h, w = low.shape[-2:]
    jump = bracket_jump(low)  # (..., h-1, W), NaN where a row is empty
    gap = np.digitize(np.nan_to_num(jump, nan=0.0), JUMP_EDGES[1:]).astype(np.int8)
    gap[np.isnan(jump)] = OPEN
    out = np.full((*low.shape[:-2], factor * h, w), BEYOND, np.int8)
    out[..., offset::factor, :] = MEASURED
    return on_brackets(out, gap, factor, offset)


def on_brackets(out: np.ndarray, between: np.ndarray, factor: int, offset: int) -> np.ndarray:
    """``out`` ``(..., factor*h, W)`` with ``between`` ``(..., h-1, W)`` (one value per pair of consecutive measured
    rows ``offset::factor``) written on the ``factor - 1`` predicted rows between each pair."""
    stop = offset + between.shape[-2] * factor
    for j in range(1, factor):
        out[..., offset + j:stop:factor, :] = between
    return out


def calibrate(samples: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], factor: int,
              offset: int = 0, *, tolerance_m: float = 0.5,
              min_count: int = 50) -> tuple[ConfidenceTable, dict[str, int]]:
    """Measure a table from ``(low (h, W), prediction (H, W), interpolation (H, W), truth (H, W))`` range images
    in metres (a model's prediction of simulated scans, the strongest interpolation's, and the full scans): per
    kind and agreement, the share of predicted points (> 0) that have a true return within ``tolerance_m``. A
    cell seen fewer than ``min_count`` times takes its ``agree`` value (a ``depart`` cell) or the next smaller
    jump bin's (an ``agree`` jump bin; open, beyond: 0). Returns the table and the points counted per cell."""
    cells = 2 * KINDS
    hits, seen = np.zeros(cells), np.zeros(cells)
    for low, pred, interp, truth in samples:
        kind = bracket_kind(low, factor, offset)
        cell = kind + KINDS * departs_from(pred, interp)
        predicted = (pred > 0) & (kind != MEASURED)
        right = predicted & (truth > 0) & (np.abs(pred - truth) < tolerance_m)
        seen += np.bincount(cell[predicted], minlength=cells)
        hits += np.bincount(cell[right], minlength=cells)
    share = np.divide(hits, seen, out=np.zeros(cells), where=seen >= min_count)
    for k in range(1, len(JUMP_EDGES)):
        if seen[k] < min_count:
            share[k] = share[k - 1]
    for k in range(KINDS):
        if seen[KINDS + k] < min_count:
            share[KINDS + k] = share[k]
    names = [f"jump>={e}" for e in JUMP_EDGES] + ["open", "beyond"]
    table = ConfidenceTable(tuple(round(float(v), 3) for v in share[:KINDS]),
                            tuple(round(float(v), 3) for v in share[KINDS:]), tolerance_m)
    counts = dict(zip([f"{n} agree" for n in names] + [f"{n} depart" for n in names], seen.astype(int).tolist()))
    return table, counts
