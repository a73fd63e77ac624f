"""Per-pixel error by surface class: where does a model go wrong, on smooth surfaces or across depth edges?

**Pixels.** The predicted pixels of a high-res ``(H, W)`` range image: rows *not* in ``offset::factor`` (the
measured rows; TULIP: offset 0, rows 0, 4, 8, ...) whose ground truth is valid (> 0) and whose two bracketing
measured rows in that column - the measured row just below (``a``, smaller row index) and just above (``b = a +
factor``) - are both valid. Rows before the first measured row and after the last one have only one bracket and
are not classified.

**Classes**, by the relative range jump between the brackets, ``jump = |r_a - r_b| / min(r_a, r_b)`` (float64;
dividing by the nearer range makes the jump symmetric in the two rows and the larger of the two possible
ratios):

- ``smooth``: ``jump < SMOOTH_MAX`` (2 %): the same surface continues between the two beams;
- ``mid``: ``SMOOTH_MAX <= jump <= EDGE_MIN`` (2-10 %): slanted surfaces, e.g. the ground within about 5.5 m;
- ``edge``: ``jump > EDGE_MIN`` (10 %): a depth discontinuity (object boundary) or a surface seen at a grazing
  angle: with KITTI's HDL-64E at factor 4 most of the ground beyond about 5.5 m (``docs/evaluation.md``).

The classes depend on the ground truth only (its measured rows), so every model is scored on the same pixels.

**Error** of a pixel: ``|pred - gt|`` metres on the prediction the MAE of :func:`flashsr.metrics.evaluate_frame`
uses, i.e. the model's raw prediction with pixels outside :data:`flashsr.metrics.RANGE_WINDOW` (2-80 m) set to 0
first: a dropped pixel costs its full ground-truth range. Per class: the pixel count ``n`` and its ``fraction`` of
the classified pixels, the median and mean ``|error|`` (m) and ``within_1pct``, the fraction of pixels with
``|error| <= WITHIN_FRACTION * gt`` (1 % of the ground-truth range). Only valid-GT pixels take part, so the
numbers are the same under both protocols.

**Pooling.** :class:`SurfaceStats` pools pixels over frames: the median is the median of all pooled pixels of a
class (not a mean of per-frame medians), the mean is the mean over all pooled pixels, ``within_1pct`` the fraction
of all pooled pixels. Counts, sums and the within-1 % count are exact. For the median a class keeps its errors
(float32, 4 bytes a pixel; a KITTI frame has about 26,000 classified pixels) up to :data:`EXACT_LIMIT` pixels
(16 MB, several hundred KITTI frames); beyond that they are folded into a log-spaced histogram
(:data:`HIST_REL_WIDTH` = 0.1 % wide bins from :data:`HIST_MIN_M` to :data:`HIST_MAX_M`, everything below in one
bin), and the median is interpolated within its bin: off by at most 0.1 % of the exact pooled median plus 0.1 mm.
``median_exact`` says which.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import torch

from flashsr.metrics import RANGE_WINDOW, undefined_metric
from flashsr.projection import clip_range
from flashsr.sensors import check_factor_offset

#: Relative jump ``|r_a - r_b| / min(r_a, r_b)`` below which a pixel is ``smooth``.
SMOOTH_MAX = 0.02
#: Relative jump above which a pixel is ``edge``; ``SMOOTH_MAX <= jump <= EDGE_MIN`` is ``mid``.
EDGE_MIN = 0.10
#: ``within_1pct`` counts pixels with ``|error| <= WITHIN_FRACTION * gt``.
WITHIN_FRACTION = 0.01
#: Class names in the order of their codes in :func:`surface_classes` (0, 1, 2); -1 is "not classified".
CLASSES = ("smooth", "mid", "edge")
UNCLASSIFIED = -1
#: Pixels per class whose errors :class:`SurfaceStats` keeps for an exact median before using the histogram.
EXACT_LIMIT = 1 << 22
#: Median histogram: bins of relative width HIST_REL_WIDTH from HIST_MIN_M to HIST_MAX_M metres (one bin below,
#: errors above in the last bin).
HIST_MIN_M, HIST_MAX_M, HIST_REL_WIDTH = 1e-4, 1e4, 1e-3
_EDGES = np.concatenate([[0.0], HIST_MIN_M * (1.0 + HIST_REL_WIDTH) ** np.arange(
    math.ceil(math.log(HIST_MAX_M / HIST_MIN_M) / math.log1p(HIST_REL_WIDTH)) + 1)])


def _numpy(a) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def _check_rows(shape: tuple[int, ...], factor: int, offset: int) -> None:
    if len(shape) != 2:
        raise ValueError(f"range image must be (H, W), got shape {shape}")
    check_factor_offset(factor, offset, shape[0])


def bracket_jump(measured_m) -> np.ndarray:
    """Relative range jump ``|r_a - r_b| / min(r_a, r_b)`` between consecutive measured rows of ``(..., M, W)``
    metres (numpy or torch) -> ``(..., M-1, W)`` float64; NaN where either row is empty (<= 0)."""
    m = _numpy(measured_m).astype(np.float64)
    r_a, r_b = m[..., :-1, :], m[..., 1:, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        jump = np.abs(r_a - r_b) / np.minimum(r_a, r_b)
    return np.where((r_a > 0) & (r_b > 0), jump, np.nan)


def edge_pixels(low_m, factor: int, offset: int = 0, threshold: float = EDGE_MIN) -> np.ndarray:
    """Predicted pixels that lie across a depth jump of the input: ``(..., h, W)`` measured rows in metres ->
    ``(..., factor*h, W)`` bool, True on the rows strictly between two measured rows whose
    :func:`bracket_jump` exceeds ``threshold`` (the edge remedy of :class:`flashsr.infer.Upsampler`)."""
    jump = bracket_jump(low_m)
    gap = np.nan_to_num(jump, nan=0.0) > threshold  # (..., h-1, W)
    h = gap.shape[-2] + 1
    out = np.zeros((*gap.shape[:-2], h * factor, gap.shape[-1]), dtype=bool)
    stop = offset + (h - 1) * factor
    for j in range(1, factor):
        out[..., offset + j:stop:factor, :] = gap
    return out


def surface_classes(gt_range_m, factor: int, offset: int = 0) -> np.ndarray:
    """Surface class of every pixel of a ``(H, W)`` ground-truth range image in metres (numpy or torch).

    Returns an int8 ``(H, W)`` array: -1 (not classified: a measured row, an invalid GT pixel, a missing or
    invalid bracketing measured row), 0 ``smooth``, 1 ``mid``, 2 ``edge`` (module docstring).
    """
    gt = _numpy(gt_range_m)
    _check_rows(gt.shape, factor, offset)
    out = np.full(gt.shape, UNCLASSIFIED, dtype=np.int8)
    measured = gt[offset::factor]  # (M, W)
    if factor == 1 or len(measured) < 2:
        return out
    jump = bracket_jump(measured)
    gap = np.where(jump < SMOOTH_MAX, 0, np.where(jump > EDGE_MIN, 2, 1)).astype(np.int8)
    gap[np.isnan(jump)] = UNCLASSIFIED
    stop = offset + (len(measured) - 1) * factor  # the last measured row
    for j in range(1, factor):  # the j-th row after each measured row a, for all gaps at once
        rows = slice(offset + j, stop, factor)
        out[rows] = np.where(gt[rows] > 0, gap, UNCLASSIFIED)
    return out


def _histogram(values: np.ndarray) -> np.ndarray:
    idx = np.searchsorted(_EDGES, values, side="right") - 1
    return np.bincount(np.clip(idx, 0, len(_EDGES) - 2), minlength=len(_EDGES) - 1).astype(np.int64)


def _histogram_median(hist: np.ndarray) -> float:
    """The mean of the two middle values (ranks ``(n-1)//2`` and ``n//2``), each placed inside its own bin by its
    rank among the bin's values, so each is off by less than its bin's width."""
    cum = np.cumsum(hist)
    n = int(cum[-1])

    def at_rank(k: int) -> float:
        b = int(np.searchsorted(cum, k, side="right"))  # the first bin holding more than k values
        before = int(cum[b - 1]) if b else 0
        lo, hi = _EDGES[b], _EDGES[b + 1]
        return float(lo + (k - before + 0.5) / hist[b] * (hi - lo))

    return (at_rank((n - 1) // 2) + at_rank(n // 2)) / 2


class SurfaceStats:
    """Pools per-pixel errors by surface class over frames (module docstring); :meth:`add` a frame at a time,
    then :meth:`result`."""

    def __init__(self, exact_limit: int = EXACT_LIMIT) -> None:
        self.exact_limit = exact_limit
        self.n = np.zeros(len(CLASSES), dtype=np.int64)
        self.sum = np.zeros(len(CLASSES), dtype=np.float64)
        self.within = np.zeros(len(CLASSES), dtype=np.int64)
        self._values: list[list[np.ndarray]] = [[] for _ in CLASSES]
        self._hist: list[np.ndarray | None] = [None for _ in CLASSES]

    def add(self, pred_range_m, gt_range_m, factor: int, offset: int = 0, *, classes: np.ndarray | None = None,
            range_window: tuple[float, float] = RANGE_WINDOW) -> None:
        """Add one frame: raw prediction and ground truth ``(H, W)`` metres (numpy or torch); ``classes`` from
        :func:`surface_classes` (computed here when None) saves the work when several models share a frame."""
        pred, gt = _numpy(pred_range_m), _numpy(gt_range_m)
        if pred.shape != gt.shape:
            raise ValueError(f"pred shape {pred.shape} != gt shape {gt.shape}")
        if not np.isfinite(pred).all():
            raise ValueError(f"pred range image has {int((~np.isfinite(pred)).sum())} NaN/Inf pixels")
        if classes is None:
            classes = surface_classes(gt, factor, offset)
        elif classes.shape != gt.shape:
            raise ValueError(f"classes shape {classes.shape} != gt shape {gt.shape}")
        pred = clip_range(pred.astype(np.float64), *range_window)  # what the MAE sees: outside the window -> 0
        gt = gt.astype(np.float64)
        for c in range(len(CLASSES)):
            sel = classes == c
            err, g = np.abs(pred[sel] - gt[sel]), gt[sel]
            self.n[c] += len(err)
            self.sum[c] += err.sum()
            self.within[c] += int((err <= WITHIN_FRACTION * g).sum())
            if self._hist[c] is not None:
                self._hist[c] += _histogram(err)
                continue
            self._values[c].append(err.astype(np.float32))
            if self.n[c] > self.exact_limit:  # too many to keep: fold into the histogram from now on
                self._hist[c] = _histogram(np.concatenate(self._values[c]))
                self._values[c] = []

    def merge(self, other: "SurfaceStats") -> None:
        """Add the frames pooled in ``other`` (e.g. by another process), as if they had been :meth:`add`-ed here
        after this one's: the same counts and pixels; each class's error sum is ``other``'s added to this one's."""
        self.n += other.n
        self.sum += other.sum
        self.within += other.within
        for c in range(len(CLASSES)):
            if other._hist[c] is not None and self._hist[c] is None:
                self._hist[c] = _histogram(np.concatenate(self._values[c] or [np.zeros(0, np.float32)]))
                self._values[c] = []
            if self._hist[c] is not None:
                self._hist[c] += (other._hist[c] if other._hist[c] is not None
                                  else _histogram(np.concatenate(other._values[c] or [np.zeros(0, np.float32)])))
                continue
            self._values[c] += other._values[c]
            if self.n[c] > self.exact_limit:
                self._hist[c] = _histogram(np.concatenate(self._values[c]))
                self._values[c] = []

    def result(self) -> dict[str, dict[str, float]]:
        """``{class: {"n", "fraction", "median_abs_m", "mean_abs_m", "within_1pct", "median_exact"}}``;
        a class without pixels has NaN statistics (with an :class:`UndefinedMetricWarning`)."""
        total = int(self.n.sum())
        out = {}
        for c, name in enumerate(CLASSES):
            n = int(self.n[c])
            row = {"n": n, "fraction": n / total if total else undefined_metric("surface fraction of no pixels")}
            if n == 0:
                nan = undefined_metric(f"surface class {name!r} error over no pixels")
                row |= {"median_abs_m": nan, "mean_abs_m": nan, "within_1pct": nan, "median_exact": True}
            else:
                exact = self._hist[c] is None
                median = (float(np.median(np.concatenate(self._values[c]).astype(np.float64))) if exact
                          else _histogram_median(self._hist[c]))
                row |= {"median_abs_m": median, "mean_abs_m": float(self.sum[c] / n),
                        "within_1pct": float(self.within[c] / n), "median_exact": exact}
            out[name] = row
        return out


def surface_stats(pred_range_m, gt_range_m, factor: int, offset: int = 0, *, classes: np.ndarray | None = None,
                  range_window: tuple[float, float] = RANGE_WINDOW) -> dict[str, dict[str, float]]:
    """Per-class statistics of one frame (see :meth:`SurfaceStats.add` and :meth:`SurfaceStats.result`)."""
    stats = SurfaceStats()
    stats.add(pred_range_m, gt_range_m, factor, offset, classes=classes, range_window=range_window)
    return stats.result()


def format_medians(result: Mapping[str, Mapping[str, float]], digits: int = 3) -> str:
    """``"smooth 0.012, mid 0.085, edge 1.234 m"``: the median |error| of each class (``n/a`` without pixels)."""
    def number(v: float) -> str:
        return "n/a" if v is None or math.isnan(v) else f"{v:.{digits}f}"

    return ", ".join(f"{name} {number(result[name]['median_abs_m'])}" for name in CLASSES) + " m"
