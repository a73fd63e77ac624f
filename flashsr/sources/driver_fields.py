"""The per-point fields a ROS LiDAR driver publishes, for an up-sampled cloud: ``ring`` (the laser of the dense
layout) and ``time`` (seconds from the rotation's start), and the organised layout (``height`` = rows).

Drivers number lasers as flashsr's sensor tables number rows: Velodyne ``ring`` 0 is the lowest laser, as row 0 of
the ``vlp16``/``vlp32c`` tables; Ouster ``ring`` 0 is the top beam, as row 0 of the ``os*`` tables (checked on the
shared bags). So the ring of a point of the dense layout is its row there:

- a measured point of a low-res input keeps its laser: ring ``r`` becomes row ``r * factor + offset``; with
  ``drop_beams`` (a high-res input thinned) the input's ring is already a row of the dense layout;
- a predicted point: the row it was predicted on (its elevation on the dense layout, :func:`point_rows`).

``time``: a measured point's own time minus the earliest measured time; a predicted point gets the mean time of
the measured points of its column (interpolated over the columns that have none), so it shares the time of the
lasers fired at that azimuth, as the driver's own points do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flashsr.projection import point_columns, point_rows
from flashsr.sensors import Sensor


@dataclass(frozen=True)
class DenseCloud:
    """An up-sampled cloud with its driver fields.

    Attributes:
        points: ``(M, C)`` float32, the last column the confidence (the up-sampler's output).
        ring: ``(M,)`` uint16 laser of the dense layout.
        time_s: ``(M,)`` float32 seconds from the rotation's start, or None when the input had no point times.
        rows: the dense layout's row count (an organised cloud's height).
        columns: its columns (an organised cloud's width).
        column: ``(M,)`` int64 column of each point on the dense layout.
    """

    points: np.ndarray
    ring: np.ndarray
    time_s: np.ndarray | None
    rows: int
    columns: int
    column: np.ndarray


def _column_times(column: np.ndarray, time_s: np.ndarray, width: int) -> np.ndarray:
    """``(width,)`` mean time of each column's points, interpolated (clamped at the ends) where a column has none."""
    count = np.bincount(column, minlength=width)
    total = np.bincount(column, weights=time_s, minlength=width)
    have = np.flatnonzero(count)
    return np.interp(np.arange(width), have, total[have] / count[have])


def dense_fields(dense: np.ndarray, measured: int, ring: np.ndarray, time_s: np.ndarray | None, sensor: Sensor,
                 factor: int, offset: int = 0, *, high_res_input: bool = False) -> DenseCloud:
    """The ring and time of every point of an up-sampled cloud (module docstring).

    Args:
        dense: ``(M, C)`` float32 up-sampler output: the ``measured`` input points first, then the predicted ones.
        ring: ``(measured,)`` the input points' lasers; ``time_s``: their absolute times (s), or None.
        sensor: the dense layout the cloud was up-sampled onto; ``factor``, ``offset``: the up-sampler's.
        high_res_input: the input was a high-res scan thinned with ``drop_beams`` (its rings are dense rows).
    """
    if len(ring) != measured or (time_s is not None and len(time_s) != measured):
        raise ValueError(f"{measured} measured points but {len(ring)} rings"
                         + ("" if time_s is None else f" and {len(time_s)} times"))
    rows = np.empty(len(dense), np.int64)
    rows[:measured] = ring if high_res_input else np.asarray(ring, np.int64) * factor + offset
    rows[measured:] = point_rows(dense[measured:], sensor)
    if (rows[measured:] < 0).any():
        raise ValueError("a predicted point lies outside the dense layout's vertical field of view")
    column = point_columns(dense[:, 0].astype(np.float64), dense[:, 1].astype(np.float64), sensor)
    times = None
    if time_s is not None and measured:
        relative = np.asarray(time_s, np.float64) - np.min(time_s)
        times = np.empty(len(dense), np.float32)
        times[:measured] = relative
        times[measured:] = _column_times(column[:measured], relative, sensor.width)[column[measured:]]
    return DenseCloud(dense, rows.astype(np.uint16), times, sensor.beams, sensor.width, column)


def organise(cloud: DenseCloud) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The cloud as an organised image, row ``ring``, column :attr:`DenseCloud.column`: ``(points (H*W, C),
    time (H*W,) or None, ring (H*W,))`` in row-major order, NaN points (time 0) where no point fell; where two
    points fall on one pixel the first one is kept (measured points come first)."""
    h, w = cloud.rows, cloud.columns
    pixel = cloud.ring.astype(np.int64) * w + cloud.column
    first = np.unique(pixel, return_index=True)[1]
    points = np.full((h * w, cloud.points.shape[1]), np.nan, np.float32)
    points[pixel[first]] = cloud.points[first]
    times = None
    if cloud.time_s is not None:
        times = np.zeros(h * w, np.float32)
        times[pixel[first]] = cloud.time_s[first]
    return points, times, np.repeat(np.arange(h, dtype=np.uint16), w)
