"""Confidence of every predicted point: the calibrated probability that it lies on a real surface.

A predicted pixel's confidence is read from a small table (:class:`ConfidenceTable`) by what the input says
about it, its *bracket*: the two measured rows around it.

- **bracketed**: both measured rows hold a return; the bin of their relative range jump
  ``|r_a - r_b| / min(r_a, r_b)`` (:func:`flashsr.surface.bracket_jump`) picks the value. Smooth surfaces (ground,
  walls) jump little, depth edges a lot;
- **open**: one of the two is empty (sky, a dark surface, out of range);
- **beyond**: rows outside the input's measured rows (above the top beam or below the bottom one): outside the
  sensor's measured vertical field of view (the output policy drops them unless asked, :mod:`flashsr.infer`).

Measured points have confidence 1. Each value is the fraction of predicted points of that kind that land within
:attr:`ConfidenceTable.tolerance_m` of the true range *and* where the sensor has a return, measured on simulated
scans (never on real ones) by :func:`calibrate`; ``benchmarks/calibrate_confidence.py`` makes the shipped tables
(``flashsr/weights/pretrained.json``, key ``confidence``) and ``tests/test_confidence.py`` checks them against the
real KITTI scans. The table depends on the model, not on the frame, so the confidence costs one table look-up
per pixel.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Mapping

import numpy as np

from flashsr.surface import bracket_jump

#: Lower edges of the jump bins (relative jump; the last bin is open above).
JUMP_EDGES = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)
#: Kinds of output pixel (:func:`bracket_kind`) besides the jump bins ``0..len(JUMP_EDGES)-1``.
MEASURED, OPEN, BEYOND = -1, len(JUMP_EDGES), len(JUMP_EDGES) + 1


@dataclass(frozen=True)
class ConfidenceTable:
    """Probability that a predicted point is right, by its bracket (module docstring).

    Attributes:
        jump: one value per bin of :data:`JUMP_EDGES`.
        open: a bracket with one empty row.
        beyond: rows outside the input's measured rows.
        tolerance_m: what "right" meant when the table was measured: ``|pred - true| < tolerance_m`` metres.
    """

    jump: tuple[float, ...]
    open: float
    beyond: float
    tolerance_m: float = 0.5

    def __post_init__(self) -> None:
        values = (*self.jump, self.open, self.beyond)
        if len(self.jump) != len(JUMP_EDGES) or not all(0.0 <= v <= 1.0 for v in values):
            raise ValueError(f"a confidence table needs {len(JUMP_EDGES)} jump values and open/beyond in [0, 1], "
                             f"got {self}")

    @classmethod
    def from_dict(cls, data: Mapping) -> "ConfidenceTable":
        """The inverse of :meth:`to_dict` (catalogue entries, checkpoint metadata)."""
        return cls(tuple(float(v) for v in data["jump"]), float(data["open"]), float(data["beyond"]),
                   float(data.get("tolerance_m", 0.5)))

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def lookup(self, kind: np.ndarray) -> np.ndarray:
        """The confidence (float32, same shape) of pixels of kind ``kind`` (:func:`bracket_kind`)."""
        return np.array([*self.jump, self.open, self.beyond, 1.0], np.float32)[kind]  # index -1: measured


#: The table of the strongest interpolation (``bilinear_skip``) on simulated HDL-64E scans
#: (``benchmarks/calibrate_confidence.py bilinear_skip``, 24 scans): used for every model without a table of its own.
DEFAULT_TABLE = ConfidenceTable(jump=(0.832, 0.728, 0.776, 0.707, 0.362, 0.061, 0.012), open=0.578, beyond=0.797)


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
    for j in range(1, factor):
        out[..., offset + j:offset + (h - 1) * factor:factor, :] = gap
    return out


def confidence_image(low_m: np.ndarray, factor: int, offset: int = 0,
                     table: ConfidenceTable = DEFAULT_TABLE) -> np.ndarray:
    """``(..., h, W)`` measured rows in metres -> ``(..., factor*h, W)`` float32 confidence: 1 on the measured
    rows, the table's value of each predicted pixel's kind (:func:`bracket_kind`) elsewhere."""
    return table.lookup(bracket_kind(low_m, factor, offset))


def calibrate(samples: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], factor: int, offset: int = 0, *,
              tolerance_m: float = 0.5, min_count: int = 50) -> tuple[ConfidenceTable, dict[str, int]]:
    """Measure a table from ``(low (h, W), prediction (H, W), truth (H, W))`` range images in metres (a model's
    prediction of simulated scans and the full scans): per kind, the share of predicted points (> 0) that have a
    true return within ``tolerance_m``. A kind seen fewer than ``min_count`` times takes the value of the next
    smaller jump bin (``open``, ``beyond``: 0). Returns the table and the number of predicted points per kind."""
    kinds = len(JUMP_EDGES) + 2
    hits, seen = np.zeros(kinds), np.zeros(kinds)
    for low, pred, truth in samples:
        kind = bracket_kind(low, factor, offset)
        predicted = (pred > 0) & (kind != MEASURED)
        right = predicted & (truth > 0) & (np.abs(pred - truth) < tolerance_m)
        seen += np.bincount(kind[predicted], minlength=kinds)
        hits += np.bincount(kind[right], minlength=kinds)
    share = np.divide(hits, seen, out=np.zeros(kinds), where=seen >= min_count)
    for k in range(1, len(JUMP_EDGES)):
        if seen[k] < min_count:
            share[k] = share[k - 1]
    names = [f"jump>={e}" for e in JUMP_EDGES] + ["open", "beyond"]
    table = ConfidenceTable(tuple(round(float(v), 3) for v in share[:len(JUMP_EDGES)]),
                            round(float(share[OPEN]), 3), round(float(share[BEYOND]), 3), tolerance_m)
    return table, dict(zip(names, seen.astype(int).tolist()))
