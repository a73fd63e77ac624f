"""Sim-to-real statistics of HDL-64E scans in the TULIP 64x1024 image (what the super-resolution models see).

:func:`scan_stats` turns one scan (points in native order or not) into a dict of numbers; :func:`profiles`
gives the per-row empty-fraction curve and the per-column ego-occlusion profile that the distances in
:func:`compare` are measured on. ``benchmarks/bench_sim_realism.py`` prints them for the real KITTI scans and
for simulated ones; ``tests/simulate/test_sim_realism.py`` checks that the simulator stays close.

Statistics (all over the ``kitti-tulip`` 64 x 1024 image, ``order="last"``, exactly as the training data):

- ``points``: points in the scan.
- ``empty``: fraction of empty pixels.
- ``row_l1``: mean over rows of ``|empty fraction of the row - real mean of that row|`` (needs the real mean
  profile; see :func:`compare`).
- ``run_mean``: mean length (pixels along azimuth) of the runs of empty pixels in rows 8-63 (above the ego
  vehicle); ``run_long``: fraction of those empty pixels that lie in runs of 32 or more (long straight gaps);
  ``run_diag``: fraction of run ends that continue one row up or down in the next column (staircases).
- ``multi``: fraction of pixels that two or more points fall into (collisions that "last point wins" settles).
- ``ego_cols``: fraction of columns where ``k >= 2`` (the ego vehicle's shadow), ``k`` being the number of
  consecutive empty rows counted up from row 3 (capped at 13; rows 0-2 lie below every laser's ground return
  and are empty in real KITTI scans anyway); ``ego_l1``: mean over columns of ``|k - k_real|`` with ``k_real``
  the real mean (the shape and place of the shadow);
  ``ego_step1``: the same profile median-filtered over 9 columns (so single empty pixels do not count): among
  the places where it changes next to the shadow (``k >= 2`` on one side), the fraction of changes by exactly one
  row (an arch climbs row by row, a rectangular block jumps).
- ``jump_smooth`` / ``jump_mid`` / ``jump_edge``: relative range change between pixels 4 rows apart (both
  filled; what 4x vertical super-resolution has to bridge): < 2 %, 2-10 %, > 10 % of such pairs.
- ``median_m``, ``near``, ``far``: median range of filled pixels and the fractions of them at 0-30 m / 30-60 m.
"""
from __future__ import annotations

import re

import numpy as np
from scipy.ndimage import median_filter

from flashsr.projection import point_columns, point_rows, project
from flashsr.sensors import get_sensor

TULIP = get_sensor("kitti-tulip")
EGO_ROW0 = 3  # rows 0-2 (below -23.9 deg seen from the origin) are empty in real KITTI scans anyway
EGO_ROWS = 13  # the ego profile counts empty rows from EGO_ROW0 up to this many
RUN_ROW0 = 8  # run statistics start above the ego vehicle's shadow
LONG_RUN = 32

#: Statistic names in table order.
NAMES = ("points", "empty", "row_l1", "run_mean", "run_long", "run_diag", "multi", "ego_cols", "ego_l1",
         "ego_step1", "jump_smooth", "jump_mid", "jump_edge", "median_m", "near", "far")


def profiles(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(row_empty (H,), ego_k (W,))``: empty fraction per row and the count of consecutive empty rows from
    row :data:`EGO_ROW0` up per column (capped at :data:`EGO_ROWS`) of a ``(H, W)`` range image (row 0 =
    bottom)."""
    empty = image == 0
    low = empty[EGO_ROW0:EGO_ROW0 + EGO_ROWS]
    k = np.where(low.all(axis=0), EGO_ROWS, np.argmin(low, axis=0))
    return empty.mean(axis=1), k.astype(np.float64)


def _runs(empty: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of True along each row (not wrapped): ``(row, start, length)`` arrays."""
    h, w = empty.shape
    pad = np.zeros((h, w + 2), bool)
    pad[:, 1:-1] = empty
    d = np.diff(pad.astype(np.int8), axis=1)
    rs, cs = np.nonzero(d == 1)
    re, ce = np.nonzero(d == -1)  # both in row-major order, so starts and ends pair up
    return rs, cs, ce - cs


def scan_stats(points: np.ndarray, real_rows: np.ndarray | None = None,
               real_ego: np.ndarray | None = None) -> dict[str, float]:
    """Statistics of one scan ``(N, >=3)`` (see the module docstring). ``real_rows`` ``(64,)`` and ``real_ego``
    ``(1024,)`` are the real mean profiles (from :func:`profiles`) for ``row_l1`` and ``ego_l1`` (NaN without)."""
    image = project(points, TULIP).range
    h, w = image.shape
    empty = image == 0
    row_empty, k = profiles(image)
    out = {"points": float(len(points)), "empty": float(empty.mean())}
    out["row_l1"] = float(np.abs(row_empty - real_rows).mean()) if real_rows is not None else np.nan

    upper = empty[RUN_ROW0:]
    row, start, length = _runs(upper)
    out["run_mean"] = float(length.mean()) if len(length) else 0.0
    out["run_long"] = float(length[length >= LONG_RUN].sum() / max(length.sum(), 1))
    end = start + length  # first filled column after the run (may be w: the run ends at the image edge)
    inside = (end < w) & (length >= 2)
    r, c = row[inside] + RUN_ROW0, end[inside]
    up = empty[np.minimum(r + 1, h - 1), c] & (r + 1 < h)
    down = empty[np.maximum(r - 1, 0), c] & (r >= 1)
    out["run_diag"] = float((up | down).mean()) if len(r) else 0.0

    xyz = np.asarray(points[:, :3], np.float64)
    rows = point_rows(xyz, TULIP)
    cols = point_columns(xyz[:, 0], xyz[:, 1], TULIP)
    ok = rows >= 0
    count = np.bincount(rows[ok] * w + cols[ok], minlength=h * w)
    out["multi"] = float((count >= 2).mean())

    out["ego_cols"] = float((k >= 2).mean())
    out["ego_l1"] = float(np.abs(k - real_ego).mean()) if real_ego is not None else np.nan
    ks = median_filter(k, size=9, mode="wrap")
    dk = np.diff(ks)
    change = (dk != 0) & ((ks[:-1] >= 2) | (ks[1:] >= 2))
    out["ego_step1"] = float((np.abs(dk[change]) == 1).mean()) if change.any() else 0.0

    a, b = image[:-4], image[4:]
    both = (a > 0) & (b > 0)
    rel = np.abs(a - b)[both] / np.minimum(a, b)[both]
    out["jump_smooth"] = float((rel < 0.02).mean())
    out["jump_mid"] = float(((rel >= 0.02) & (rel <= 0.10)).mean())
    out["jump_edge"] = float((rel > 0.10).mean())

    v = image[image > 0]
    out["median_m"] = float(np.median(v))
    out["near"] = float((v < 30).mean())
    out["far"] = float(((v >= 30) & (v < 60)).mean())
    return out


def real_profiles(scans: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Mean row-empty and ego profiles of ``scans`` (the real reference)."""
    rows, egos = zip(*(profiles(project(p, TULIP).range) for p in scans))
    return np.mean(rows, axis=0), np.mean(egos, axis=0)


def place_of(name: str) -> str:
    """The recording a scan file belongs to: its name without the trailing frame number
    (``kitti_raw_seqA_0000000003.bin`` -> ``kitti_raw_seqA``)."""
    return re.sub(r"[_-]?\d+$", "", name.rsplit(".", 1)[0].split(".")[0])


def compare(real: list[np.ndarray], sims: dict[str, list[np.ndarray]],
            places: list[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Statistics of the real scans and of each named list of simulated scans.

    Returns ``{name: {stat: (n,) values}}`` with ``"real"`` first; the real scans' ``row_l1`` / ``ego_l1`` are
    leave-one-place-out (each real scan against the mean of the scans of the other ``places``, e.g. from
    :func:`place_of`; without ``places`` each scan is its own place), so they show the real spread between
    streets rather than between consecutive frames.
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    real_imgs = [profiles(project(p, TULIP).range) for p in real]
    rows = np.array([r for r, _ in real_imgs])
    egos = np.array([e for _, e in real_imgs])
    places = np.array(places if places is not None else [str(i) for i in range(len(real))])
    per = []
    for i, p in enumerate(real):
        others = places != places[i]
        per.append(scan_stats(p, rows[others].mean(axis=0), egos[others].mean(axis=0)))
    out["real"] = {k: np.array([s[k] for s in per]) for k in NAMES}
    for name, scans in sims.items():
        stats = [scan_stats(p, rows.mean(axis=0), egos.mean(axis=0)) for p in scans]
        out[name] = {k: np.array([s[k] for s in stats]) for k in NAMES}
    return out


def distance(stats: dict[str, np.ndarray], real: dict[str, np.ndarray], names=NAMES) -> dict[str, float]:
    """Per statistic: ``|sim mean - real mean| / real spread`` where the spread is the real standard deviation
    floored at 5 % of the real mean's magnitude (the real scans come from three places); for the distances
    ``row_l1`` and ``ego_l1`` the sim mean itself over the same floor of the real leave-one-out value."""
    out = {}
    for k in names:
        r = real[k]
        scale = max(float(np.std(r)), 0.05 * abs(float(np.mean(r))), 1e-9)
        if k in ("row_l1", "ego_l1"):
            out[k] = float(max(np.mean(stats[k]) - np.mean(r), 0.0) / scale)
        else:
            out[k] = float(abs(np.mean(stats[k]) - np.mean(r)) / scale)
    return out
