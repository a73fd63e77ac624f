"""Points <-> range images, beam down-sampling and the network-space transform.

Conventions (SPEC 2): a range image is ``(H, W)`` float32 metres with 0 for "no return". Rows follow
``sensor.row0``; columns follow ``sensor.azimuth``. Points are ``(N, >=3)`` float32 ``x, y, z[, intensity, ...]``
in the sensor frame, metres.

Every function here is vectorised; none loops over points.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np
import torch

from flashsr.io import ScanFileError
from flashsr.sensors import Sensor, check_factor_offset

Array = TypeVar("Array", np.ndarray, torch.Tensor)

#: Range scale of the ``"log"`` network space: ``y = log1p(r / NETWORK_SCALE)`` (TULIP/FLASH).
NETWORK_SCALE = 80.0
#: Range scale of the ``"linear"`` network space: ``y = r / LINEAR_SCALE`` (LiDAR-SR).
LINEAR_SCALE = 100.0
#: Network-space encodings of ranges: ``"log"`` (TULIP/FLASH, the default) and ``"linear"`` (LiDAR-SR).
ENCODINGS = ("log", "linear")


@dataclass
class RangeImage:
    """Result of :func:`project`.

    Attributes:
        range: ``(H, W)`` float32 metres, 0 where empty.
        index: ``(H, W)`` int64 index of the point that filled each pixel, -1 where empty.
        intensity: ``(H, W)`` float32 intensity of that point (4th column), or None when not asked for.
    """

    range: np.ndarray
    index: np.ndarray
    intensity: np.ndarray | None = None


def _xyz64(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x, y, z`` of ``(N, >=3)`` points as three contiguous float64 ``(N,)`` arrays (one strided cast per column:
    casting the ``(N, 3)`` slice at once is several times slower)."""
    return tuple(np.asarray(points[:, i], dtype=np.float64) for i in range(3))  # type: ignore[return-value]


def point_columns(x: np.ndarray, y: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Column of each point, ``(N,)`` int64 in ``[0, W)``, from its ``x, y`` (metres)."""
    w = sensor.width
    if sensor.azimuth == "tulip":
        h = np.degrees(np.arctan2(x, y))
        col = (-np.trunc((h - 90.0) / (360.0 / w))).astype(np.int64) + w // 2
        col[col >= w] -= w
        col[col < 0] += w  # only reachable for odd widths
        return col
    yaw = -np.arctan2(y, x)
    col = np.floor(0.5 * (yaw / np.pi + 1.0) * w).astype(np.int64)
    return np.clip(col, 0, w - 1)


def column_azimuths(sensor: Sensor) -> np.ndarray:
    """Azimuth of each column as ``atan2(y, x)`` in radians, ``(W,)`` float64 (inverse of :func:`point_columns`)."""
    col = np.arange(sensor.width, dtype=np.float64)
    if sensor.azimuth == "tulip":
        h = np.radians(-(col + 1 - sensor.width // 2) * 360.0 / sensor.width + 90.0)  # h = atan2(x, y)
        return np.pi / 2 - h
    yaw = ((col + 0.5) / sensor.width * 2.0 - 1.0) * np.pi
    return -yaw


#: A scan with a larger share of its points outside a sensor's vertical field of view is another sensor's scan
#: (measured on the real scans of shared/data/real: 0-6 % for the matching sensor, 16-44 % for a VLP-16, Ouster,
#: nuScenes or HDL-32E scan taken for KITTI's HDL-64E).
MAX_OUTSIDE_FOV = 0.12
#: Fewest points of a scan that is judged at all: fewer are no LiDAR rotation (the sparsest real scan in
#: shared/data/real, a 16-laser VLP-16 one, holds 18,154), and scoring one would weigh a few points like a frame.
MIN_SCAN_POINTS = 100


def outside_fov(points: np.ndarray, sensor: Sensor) -> float:
    """Share of the points (beyond 0.5 m) whose elevation lies outside ``sensor``'s vertical field of view: its
    row elevations widened by half a row at either end (plus 0.5 deg for emitter offsets)."""
    x, y, z = _xyz64(points)
    dist = np.hypot(x, y)
    keep = np.hypot(dist, z) > 0.5
    elev = np.degrees(np.arctan2(z[keep], dist[keep]))
    rows = sensor.row_elevations_deg()
    margin = (rows.max() - rows.min()) / max(sensor.beams - 1, 1) / 2 + 0.5
    return float(((elev < rows.min() - margin) | (elev > rows.max() + margin)).mean()) if len(elev) else 0.0


def check_sensor_fit(points: np.ndarray, sensor: Sensor, path: "str | Path") -> None:
    """Refuse (:class:`~flashsr.io.ScanFileError`) a scan whose points do not fit ``sensor``'s field of view
    (:func:`outside_fov` above :data:`MAX_OUTSIDE_FOV`): a scan of another sensor gives numbers without meaning;
    and one of fewer than :data:`MIN_SCAN_POINTS` points (an empty array, from the API, passes: it up-samples to
    nothing)."""
    if 0 < len(points) < MIN_SCAN_POINTS:
        raise ScanFileError(path, f"only {len(points)} points: too few for a LiDAR rotation (a scan needs at least "
                                  f"{MIN_SCAN_POINTS})")
    share = outside_fov(points, sensor)
    if share > MAX_OUTSIDE_FOV:
        rows = sensor.row_elevations_deg()
        raise ScanFileError(path, f"{share:.0%} of its points lie outside the vertical field of view of sensor "
                                  f"{sensor.name} ({rows.min():+.1f}..{rows.max():+.1f} deg): a scan of another "
                                  "sensor? pass its --sensor (flashsr sensors), and a model trained for it")


def point_rows(points: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Row of each point, ``(N,)`` int64, -1 for points outside the vertical FOV."""
    return _rows(points, sensor)


#: Rows of a uniform sensor are computed in float32, whose elevations are within ~1e-5 rows of float64's; points
#: closer than this (in rows) to a rounding boundary are computed again in float64.
ROUNDING_MARGIN = 1e-3


def _rows(points: np.ndarray, sensor: Sensor,
          xyz: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """:func:`point_rows`; ``xyz``: the float64 columns of ``points`` when the caller has them already."""
    h = sensor.beams
    if sensor.vertical != "bins" and not sensor.is_table:
        return _bottom_to_rows(_uniform_rows(points, sensor), sensor)
    x, y, z = xyz if xyz is not None else _xyz64(points)
    dist = np.hypot(x, y)
    elev = np.degrees(np.arctan2(z, dist))
    if sensor.vertical == "bins":
        fov = sensor.fov_up_deg - sensor.fov_down_deg
        top = np.floor((1.0 - (elev - sensor.fov_down_deg) / fov) * h).astype(np.int64)
        top = np.clip(top, 0, h - 1)  # RangeNet++ clamps points outside the FOV onto the edge rows
        return top if sensor.row0 == "top" else h - 1 - top
    table = np.sort(np.asarray(sensor.elevations_deg))
    if sensor.beam_heights_m is not None:
        elev = _elevation_from_emitters(z, dist, elev, table, sensor)
    return _bottom_to_rows(_nearest_beam(elev, table), sensor)


def _uniform_rows(points: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Rows counted from the bottom, ``round((elev - fov_down) / step)`` (SPEC 2.1), equal to the float64 formula:
    float32 for all points (3x cheaper), float64 for those within :data:`ROUNDING_MARGIN` of a boundary."""
    step = (sensor.fov_up_deg - sensor.fov_down_deg) / (sensor.beams - 1)

    def position(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        return (np.degrees(np.arctan2(z, np.hypot(x, y))) - sensor.fov_down_deg) / step

    u = position(*(np.asarray(points[:, i], dtype=np.float32) for i in range(3)))
    bottom = np.round(u).astype(np.float64)
    near = np.flatnonzero(np.abs(u - np.floor(u) - 0.5) < ROUNDING_MARGIN)
    if len(near):
        bottom[near] = np.round(position(*(np.asarray(points[near, i], dtype=np.float64) for i in range(3))))
    with np.errstate(invalid="ignore"):  # NaN coordinates: an invalid row, -1 below, as in float64
        return bottom.astype(np.int64)


def _bottom_to_rows(bottom: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Rows counted from the bottom -> the sensor's rows (``row0``), -1 outside ``[0, beams)``."""
    h = sensor.beams
    bottom[(bottom < 0) | (bottom >= h)] = -1
    if sensor.row0 == "top":
        bottom = np.where(bottom >= 0, h - 1 - bottom, -1)
    return bottom


def _nearest_beam(elev: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Index into the ascending ``table`` of the nearest elevation; -1 beyond half a gap past either end."""
    mids = 0.5 * (table[1:] + table[:-1])
    idx = np.searchsorted(mids, elev)
    lo_gap = table[1] - table[0] if len(table) > 1 else 1.0
    hi_gap = table[-1] - table[-2] if len(table) > 1 else 1.0
    idx[(elev < table[0] - lo_gap / 2) | (elev > table[-1] + hi_gap / 2)] = -1
    return idx


def _elevation_from_emitters(z: np.ndarray, dist: np.ndarray, elev: np.ndarray, table: np.ndarray,
                             sensor: Sensor, iterations: int = 2) -> np.ndarray:
    """Elevation of each point seen from the emitter of its nearest beam, degrees ``(N,)``.

    Heights change by millimetres between neighbouring beams (and ~8 cm between the HDL-64E's two blocks), so
    two fixed-point iterations from the height-free elevation settle every point. Points beyond the table's ends
    start from the edge beam, so close returns of the top lasers (seen from the origin they appear well above the
    top beam) are not lost.
    """
    heights = np.asarray(sensor.beam_heights_m)[np.argsort(np.asarray(sensor.elevations_deg))]
    mids = 0.5 * (table[1:] + table[:-1])
    seen = elev
    for _ in range(iterations):
        seen = np.degrees(np.arctan2(z - heights[np.searchsorted(mids, seen)], dist))
    return seen


def project(points: np.ndarray, sensor: Sensor, *, order: Literal["last", "closest"] = "last",
            intensity: bool = False, rows: np.ndarray | None = None) -> RangeImage:
    """Project a point cloud to a range image.

    Args:
        points: ``(N, >=3)`` x, y, z metres (+ intensity in column 3 if ``intensity``).
        sensor: the target layout.
        order: which point keeps a pixel hit by several: ``"last"`` (the last in file order; TULIP/FLASH) or
            ``"closest"`` (RangeNet++).
        intensity: also return the winning points' intensity image.
        rows: optional ``(N,)`` int row per point (e.g. :func:`rows_from_rings`), -1 to drop; by default rows come
            from each point's elevation (:func:`point_rows`).

    Points farther than ``sensor.max_range`` get range 0: with ``order="last"`` they are still written and so can
    blank a pixel exactly as TULIP's code does; with ``"closest"`` they are dropped. Points nearer than
    ``sensor.min_range``, non-finite points and points outside the vertical FOV are dropped.

    Returns:
        :class:`RangeImage` with ``(H, W)`` range (float32 metres), index (int64, -1 empty) and optional intensity.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < (4 if intensity else 3):
        raise ValueError(f"points must be (N, {'>=4' if intensity else '>=3'}), got shape {points.shape}")
    x, y, z = _xyz64(points)
    rows = _rows(points, sensor, (x, y, z)) if rows is None else np.asarray(rows, dtype=np.int64)
    if rows.shape != (len(x),):
        raise ValueError(f"rows must have shape ({len(x)},), got {rows.shape}")
    cols = point_columns(x, y, sensor)
    heights = sensor.row_heights_m()
    z_rel = z - heights[np.maximum(rows, 0)] if sensor.beam_heights_m is not None else z
    rng = np.sqrt(x * x + y * y + z_rel * z_rel)
    far = rng > sensor.max_range
    keep = (rows >= 0) & np.isfinite(rng) & (rng > sensor.min_range)
    if order == "closest":
        keep &= ~far
    elif order != "last":
        raise ValueError(f"order must be 'last' or 'closest', got {order!r}")
    rng[far] = 0.0
    idx = np.flatnonzero(keep)
    if order == "closest":
        idx = idx[np.argsort(-rng[idx], kind="stable")]  # farthest first, so the closest is written last
    pix = rows[idx] * sensor.width + cols[idx]
    winner = np.full(sensor.beams * sensor.width, -1, dtype=np.int64)
    np.maximum.at(winner, pix, np.arange(len(idx)))  # position of the last write to each pixel
    filled = winner >= 0
    winner[filled] = idx[winner[filled]]
    image = np.zeros(sensor.beams * sensor.width, dtype=np.float32)
    image[filled] = rng[winner[filled]]
    winner[image == 0] = -1
    shape = (sensor.beams, sensor.width)
    inten = None
    if intensity:
        inten = np.zeros(sensor.beams * sensor.width, dtype=np.float32)
        hit = winner >= 0
        inten[hit] = points[winner[hit], 3]
        inten = inten.reshape(shape)
    return RangeImage(image.reshape(shape), winner.reshape(shape), inten)


def pixel_directions(sensor: Sensor) -> np.ndarray:
    """Unit ray direction of every pixel, ``(H, W, 3)`` float64, so that ``point = range * dir`` (+ beam height)."""
    def build() -> np.ndarray:
        elev = np.radians(sensor.row_elevations_deg())[:, None]
        az = column_azimuths(sensor)[None, :]
        return np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev) * np.ones_like(az)],
                        axis=-1)

    return sensor.derived("dirs", build)


def pixel_offsets(sensor: Sensor) -> np.ndarray:
    """Emitter position of every pixel, ``(H, W, 3)`` float64: ``(0, 0, row height)`` (zeros without heights)."""
    def build() -> np.ndarray:
        offsets = np.zeros((sensor.beams, sensor.width, 3))
        offsets[..., 2] = sensor.row_heights_m()[:, None]
        return offsets  # complete before Sensor.derived publishes it

    return sensor.derived("offsets", build)


def unproject(range_image: Array, sensor: Sensor, *, keep_empty: bool = False) -> Array:
    """Range image ``(H, W)`` metres -> points ``(N, 3)`` (float32 for numpy; the input's dtype for torch).

    Works on numpy arrays and torch tensors (on any device). ``keep_empty=False`` returns only pixels with range
    > 0, in row-major order; ``keep_empty=True`` returns all ``H*W`` pixels, empty ones at the origin (TULIP's
    evaluation does this).
    """
    if tuple(range_image.shape) != (sensor.beams, sensor.width):
        raise ValueError(f"range image shape {tuple(range_image.shape)} does not match sensor {sensor.name!r} "
                         f"({sensor.beams}, {sensor.width})")
    dirs = pixel_directions(sensor)
    offset = pixel_offsets(sensor)
    if isinstance(range_image, torch.Tensor):
        dirs_t = torch.as_tensor(dirs, dtype=range_image.dtype, device=range_image.device)
        off_t = torch.as_tensor(offset, dtype=range_image.dtype, device=range_image.device)
        pts = range_image[..., None] * dirs_t + off_t * (range_image[..., None] > 0)
        return pts.reshape(-1, 3) if keep_empty else pts[range_image > 0]
    r = np.asarray(range_image, dtype=np.float64)
    if keep_empty:
        return (r[..., None] * dirs + offset * (r[..., None] > 0)).astype(np.float32).reshape(-1, 3)
    hit = np.flatnonzero(r > 0)  # only the returns: the empty pixels cost nothing
    return (r.reshape(-1)[hit, None] * dirs.reshape(-1, 3)[hit] + offset.reshape(-1, 3)[hit]).astype(np.float32)


def downsample(image: Array, factor: int = 4, offset: int = 0) -> Array:
    """Keep rows ``offset::factor`` of ``(..., H, W)`` (beam down-sampling; TULIP uses rows 0, 4, ..., 60)."""
    check_factor_offset(factor, offset, image.shape[-2])
    return image[..., offset::factor, :]


def check_encoding(encoding: str) -> str:
    """``encoding`` if it is one of :data:`ENCODINGS`, else ``ValueError``."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown range encoding {encoding!r}; use one of {ENCODINGS}")
    return encoding


def to_network(range_m: Array, encoding: str = "log") -> Array:
    """Metres -> network space: ``"log"`` ``log1p(r / 80)`` (TULIP/FLASH) or ``"linear"`` ``r / 100`` (LiDAR-SR);
    numpy (float32) or torch. Empty pixels (0) stay 0 in both."""
    linear = check_encoding(encoding) == "linear"
    if isinstance(range_m, torch.Tensor):
        return range_m / LINEAR_SCALE if linear else torch.log1p(range_m / NETWORK_SCALE)
    r = np.asarray(range_m, dtype=np.float32)
    return r / np.float32(LINEAR_SCALE) if linear else np.log1p(r / np.float32(NETWORK_SCALE))


def from_network(y: Array, encoding: str = "log") -> Array:
    """Network space -> metres, the inverse of :func:`to_network` (``80 * expm1(y)`` or ``100 * y``)."""
    linear = check_encoding(encoding) == "linear"
    if isinstance(y, torch.Tensor):
        if linear:
            return y * LINEAR_SCALE
        if torch.onnx.is_in_onnx_export():  # ONNX has no Expm1; exp - 1 differs by float rounding only
            return NETWORK_SCALE * (torch.exp(y) - 1)
        return NETWORK_SCALE * torch.expm1(y)
    v = np.asarray(y, dtype=np.float32)
    return v * np.float32(LINEAR_SCALE) if linear else np.float32(NETWORK_SCALE) * np.expm1(v)


def clip_range(range_m: Array, min_range: float = 2.0, max_range: float = 80.0) -> Array:
    """Set pixels outside ``[min_range, max_range]`` metres to 0 (empty); FLASH/TULIP keep 2-80 m."""
    bad = (range_m < min_range) | (range_m > max_range)
    if isinstance(range_m, torch.Tensor):
        return torch.where(bad, torch.zeros_like(range_m), range_m)
    return np.where(bad, np.zeros_like(range_m), range_m)


def rings_from_scan_order(points: np.ndarray) -> np.ndarray:
    """Laser ring of each point from the sensor's native point order, ``(N,)`` int64.

    KITTI velodyne files store the scan laser by laser, top laser first, each ring sweeping azimuth upwards from
    about 0; a new ring starts wherever ``atan2(y, x)`` crosses 0 from below (SPEC 2.3). This needs no angle
    model, but only holds for files that were not re-ordered or filtered.
    """
    az = np.arctan2(points[:, 1], points[:, 0])
    return np.concatenate([[0], np.cumsum((az[:-1] < 0) & (az[1:] >= 0))]).astype(np.int64)


def rows_from_rings(rings: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Image rows for ring ids counted top laser first (ring 0 = highest beam), in ``sensor.row0`` order.

    Raises ``ValueError`` when the number of rings differs from ``sensor.beams`` (file re-ordered or filtered).
    """
    n = int(rings.max()) + 1 if len(rings) else 0
    if n != sensor.beams or rings.min() < 0:
        raise ValueError(f"found {n} rings in the point order but sensor {sensor.name!r} has {sensor.beams} beams; "
                         "the file is not in native laser order, use angle-based rows instead")
    return rings if sensor.row0 == "top" else sensor.beams - 1 - rings
