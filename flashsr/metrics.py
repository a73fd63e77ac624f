"""Per-frame metrics of range-image super-resolution and the two evaluation protocols (SPEC 4).

Units: ranges, coordinates and MAE in metres, Chamfer distance (CD) in m². Images are ``(H, W)``, clouds
``(N, 3)`` in the sensor frame. Every function takes numpy arrays or torch tensors (all inputs of one call of the
same kind): numpy runs on the CPU with a KD-tree (pykdtree if importable, else scipy's cKDTree) and ``np.unique``;
torch runs on the tensors' device with an exact chunked brute-force nearest neighbour (``torch.cdist`` without
the matmul shortcut, O(N*M): meant for GPUs) and ``torch.unique``. The two paths agree to float32 rounding.
:func:`evaluate_frame` picks the path itself: torch for CUDA tensors, numpy otherwise (CPU tensors converted).

**Protocols** (:func:`evaluate_frame`). Both: prediction in metres, prediction pixels outside 2-80 m set to 0
(ground truth not filtered); MAE on that prediction; then the measured rows ``0::factor`` are copied from the
ground truth into the prediction and both images become clouds.

- ``tulip`` (SPEC 4, for comparison with published numbers): MAE over all ``H*W`` pixels, empty ones included;
  empty pixels (range 0) become points at the origin and take part in CD and voxels (the reference defect,
  kept on purpose).
- ``valid``: MAE over the pixels valid (> 0) in the ground truth; empty pixels are dropped from both clouds.

One rule covers both: under ``tulip`` an empty pixel is a pixel of range 0, under ``valid`` it does not exist.

**Voxels.** A point ``(x, y, z)`` lies in voxel ``(floor(x/s), floor(y/s), floor(z/s))`` (computed as
``floor(x * (1/s))`` in float64), i.e. the grid is anchored at the sensor origin with voxel faces on multiples
of ``s``. IoU depends on this anchoring (shifting the grid by ``s/2`` changes it by a few per cent), so numbers
are only comparable under the same convention. Voxel sets: IoU = |P & G| / |P | G|, precision = |P & G| / |P|,
recall = |P & G| / |G|, F1 = 2|P & G| / (|P| + |G|) (= 2PR/(P+R) where both are defined; 0 when exactly one
set is empty).

**Range bins** (half-open ``[lo, hi)`` metres; default near [0, 30), far [30, 60); the paper gives no code).
MAE of a bin is taken over the pixels whose *ground-truth* range lies in it (the pixel set of the protocol
restricted by GT range). For CD and voxels each cloud is restricted by its *own* range: a GT point by its GT
range, a predicted point by its predicted range (the pixel's value, after copy-back). So a bin's clouds are
"the points within lo-hi m of the sensor", a definition that needs no pixel correspondence, is symmetric in the
two clouds, and penalises a point predicted in the bin where the ground truth has none (restricting by the GT
range of the pixel would make such hallucinations vanish from every bin under ``valid``). Points whose partner
lies just across a bin edge get a larger nearest-neighbour distance there. Under ``tulip`` the origin points
(range 0) belong to a bin that starts at 0. Points beyond the last edge are in no bin (they still count overall).

**Undefined values.** A metric with nothing to average (CD with an empty cloud, precision of an empty
prediction, MAE over no pixels, any metric of two empty sets) is NaN and raises an
:class:`UndefinedMetricWarning`; :func:`aggregate` excludes NaNs from the means and counts them. Bad input
(mismatched shapes, NaN/Inf, negative ground truth) raises ``ValueError`` naming the problem.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import math
import operator
import warnings
from typing import Iterable, Iterator, Mapping, TypeVar

import numpy as np
import torch

from flashsr.projection import clip_range, downsample, unproject
from flashsr.sensors import Sensor

try:
    from pykdtree.kdtree import KDTree as _PyKDTree
except ImportError:  # pragma: no cover - exercised only without the "fast" extra
    _PyKDTree = None
from scipy.spatial import cKDTree

Array = TypeVar("Array", np.ndarray, torch.Tensor)
#: ``name -> (pred mask, gt mask)``: boolean masks selecting the points of each cloud that form a subset.
Subsets = Mapping[str, tuple[Array, Array]]

PROTOCOLS = ("tulip", "valid")
DEFAULT_BINS: dict[str, tuple[float, float]] = {"near": (0.0, 30.0), "far": (30.0, 60.0)}
#: Prediction pixels outside this window (metres) are set to 0 before any metric (FLASH/TULIP keep 2-80 m).
RANGE_WINDOW = (2.0, 80.0)

_PAIRS_PER_CHUNK = 1 << 24  # torch brute force: query-target pairs per cdist call (64 MiB of float32)
_VOXEL_BITS = 21  # bits per axis in a packed voxel key: indices in [-2**20, 2**20)


class UndefinedMetricWarning(RuntimeWarning):
    """A metric had nothing to average (empty cloud, no pixels) and is NaN."""


_WARN_UNDEFINED: contextvars.ContextVar[bool] = contextvars.ContextVar("flashsr_warn_undefined", default=True)


def undefined_metric(what: str) -> float:
    """NaN for a metric with nothing to average, announced by an :class:`UndefinedMetricWarning` (pointing at the
    caller's caller) unless inside :func:`undefined_counted`."""
    if _WARN_UNDEFINED.get():
        warnings.warn(f"{what}: undefined, reported as NaN", UndefinedMetricWarning, stacklevel=3)
    return math.nan


@contextlib.contextmanager
def undefined_counted() -> Iterator[None]:
    """Within the block, in this thread only, undefined metrics are NaN without a warning: for a caller that
    counts the NaNs and reports them itself (``flashsr evaluate``: ``n_undefined`` of :func:`aggregate` in
    ``summary.json`` and a line of ``table.md``), so no second report reaches stderr."""
    token = _WARN_UNDEFINED.set(False)
    try:
        yield
    finally:
        _WARN_UNDEFINED.reset(token)


def _is_torch(a: Array) -> bool:
    return isinstance(a, torch.Tensor)


def _full_bool(like: Array, n: int, value: bool) -> Array:
    if _is_torch(like):
        return torch.full((n,), value, dtype=torch.bool, device=like.device)
    return np.full(n, value)


def _whole(pred: Array, gt: Array) -> dict[str, tuple[Array, Array]]:
    """The subset ``"all"``: every point of both clouds."""
    return {"all": (_full_bool(pred, len(pred), True), _full_bool(gt, len(gt), True))}


def _mean64(a: Array) -> float:
    return float(a.double().mean()) if _is_torch(a) else float(a.mean(dtype=np.float64))


def metric_name(metric: str, subset: str) -> str:
    """Column name of ``metric`` on ``subset``: ``"cd"`` for the whole cloud (``"all"``), else ``"cd_near"``."""
    return metric if subset == "all" else f"{metric}_{subset}"


# --- MAE ---------------------------------------------------------------------------------------------------------

def mae(pred: Array, gt: Array, mask: Array | None = None) -> float:
    """Mean absolute error in metres of ``(H, W)`` images over ``mask`` (all pixels when None); NaN if empty."""
    err = (pred - gt).abs() if _is_torch(pred) else np.abs(pred - gt)
    if mask is not None:
        err = err[mask]
    if math.prod(err.shape) == 0:
        return undefined_metric("MAE over no pixels")
    return _mean64(err)


# --- Chamfer distance --------------------------------------------------------------------------------------------

class NearestNeighbours:
    """Exact nearest-neighbour search in one cloud ``target`` ``(N, 3)``, N > 0, prepared once and queried many
    times, optionally among a subset of the cloud.

    numpy: a KD-tree (pykdtree, whose ``mask`` restricts a query without a rebuild; scipy's cKDTree otherwise,
    rebuilt per subset). torch: chunked brute force on the tensors' device.
    """

    def __init__(self, target: Array):
        self.target = target
        self.backend = "torch" if _is_torch(target) else "pykdtree" if _PyKDTree is not None else "scipy"
        if self.backend == "pykdtree":
            self._tree = _PyKDTree(np.ascontiguousarray(target))
        elif self.backend == "scipy":  # cKDTree slows down badly on many identical points (tulip's origin points)
            unique, self._first = np.unique(target, axis=0, return_index=True)
            self._tree = cKDTree(unique)

    def query(self, queries: Array, among: Array | None = None) -> tuple[Array, Array]:
        """Squared distance (m²) from each query ``(M, 3)`` to its nearest target point and that point's index
        (int64, into the whole target), two ``(M,)`` arrays; only targets where the ``(N,)`` bool mask ``among``
        is True (at least one) are candidates. Among equidistant points any one may be returned."""
        if among is not None and self.backend != "pykdtree":  # search the subset on its own
            d2, idx = NearestNeighbours(self.target[among]).query(queries)
            return d2, (among.nonzero()[:, 0] if self.backend == "torch" else np.flatnonzero(among))[idx]
        if self.backend == "torch":
            if len(queries) == 0:
                return queries.new_zeros(0), torch.zeros(0, dtype=torch.long, device=queries.device)
            step = max(1, _PAIRS_PER_CHUNK // len(self.target))
            mins = [torch.cdist(q, self.target, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1)
                    for q in queries.split(step)]
            return torch.cat([m.values for m in mins]).square(), torch.cat([m.indices for m in mins])
        queries = np.ascontiguousarray(queries, dtype=self.target.dtype)
        if self.backend == "pykdtree":
            mask = None if among is None else np.ascontiguousarray(~among)
            d2, idx = self._tree.query(queries, k=1, sqr_dists=True, mask=mask)
            return d2, idx.astype(np.int64)
        dist, idx = self._tree.query(queries, k=1)
        return dist * dist, self._first[idx]


def _restricted_sq_dist(nearest: tuple[Array, Array], query_in: Array, target_in: Array, queries: Array,
                        search: NearestNeighbours) -> Array:
    """Nearest squared distances from ``queries[query_in]`` to ``search.target[target_in]`` (non-empty), given
    the unrestricted ``nearest = search.query(queries)``: where that neighbour lies in the subset it is also the
    subset's nearest, so only the others are searched again."""
    d2, idx = nearest
    d2 = d2[query_in]
    miss = ~target_in[idx[query_in]]
    if miss.any():
        d2[miss] = search.query(queries[query_in][miss], among=target_in)[0]
    return d2


def _nearest_where_needed(search: NearestNeighbours, queries: Array, needed: Array,
                          same: Array | None) -> tuple[Array, Array]:
    """``search.query(queries)`` for the queries in ``needed`` (``(M,)`` bool) that ``same`` does not mark as
    coinciding with the target point of the same index: those get distance 0 and that index; the rest are
    unused (distance 0, index = own index)."""
    n, todo = len(queries), needed if same is None else needed & ~same
    if _is_torch(queries):
        d2, idx = queries.new_zeros(n), torch.arange(n, device=queries.device)
    else:
        d2, idx = np.zeros(n), np.arange(n)
    d2[todo], idx[todo] = search.query(queries[todo])
    return d2, idx


def chamfer_by_subset(pred: Array, gt: Array, subsets: Subsets, same: Array | None = None) -> dict[str, float]:
    """Chamfer distance (m²) between ``pred[mp]`` and ``gt[mg]`` for each ``name -> (mp, mg)`` of ``subsets``.

    CD = mean over g of min_p |g - p|² + mean over p of min_g |p - g|². One nearest-neighbour search per
    direction serves every subset. ``same``, for clouds of equal length (e.g. both images unprojected with
    ``keep_empty=True``), marks the indices where ``pred[k] == gt[k]`` exactly (e.g. the measured rows): their
    distance is 0 without a search. NaN (with a warning) where either subset is empty.
    """
    if len(pred) == 0 or len(gt) == 0:
        return {name: undefined_metric("Chamfer distance with an empty cloud") for name in subsets}
    in_gt, in_pred = NearestNeighbours(gt), NearestNeighbours(pred)
    needed_p, needed_g = (functools.reduce(operator.or_, masks) for masks in zip(*subsets.values()))
    pred_to_gt = _nearest_where_needed(in_gt, pred, needed_p, same)
    gt_to_pred = _nearest_where_needed(in_pred, gt, needed_g, same)
    out = {}
    for name, (mp, mg) in subsets.items():
        if not (mp.any() and mg.any()):
            out[name] = undefined_metric("Chamfer distance with an empty cloud")
            continue
        to_gt = _restricted_sq_dist(pred_to_gt, mp, mg, pred, in_gt)
        to_pred = _restricted_sq_dist(gt_to_pred, mg, mp, gt, in_pred)
        out[name] = _mean64(to_gt) + _mean64(to_pred)
    return out


def chamfer_distance(pred: Array, gt: Array) -> float:
    """Chamfer distance (m²) between clouds ``(N, 3)`` and ``(M, 3)``; NaN (with a warning) if either is empty."""
    return chamfer_by_subset(pred, gt, _whole(pred, gt))["all"]


# --- voxels ------------------------------------------------------------------------------------------------------

def voxel_keys(points: Array, voxel_size: float = 0.1) -> Array:
    """Packed int64 key ``(N,)`` of the voxel holding each point of ``(N, 3)`` metres (see module docstring).

    Each axis index takes 21 bits, so coordinates must lie within about ``±2**20 * voxel_size`` (±104 km at
    0.1 m); farther points raise ``ValueError``.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if _is_torch(points):
        idx = torch.floor(points[:, :3].double() * (1.0 / voxel_size)).long()
    else:
        idx = np.floor(np.asarray(points[:, :3], dtype=np.float64) * (1.0 / voxel_size)).astype(np.int64)
    half = 1 << (_VOXEL_BITS - 1)
    if len(idx) and (idx.min() < -half or idx.max() >= half):
        raise ValueError(f"points farther than {half * voxel_size:g} m from the origin on an axis cannot be "
                         f"voxelised at {voxel_size} m")
    idx = idx + half
    return (idx[:, 0] << 2 * _VOXEL_BITS) | (idx[:, 1] << _VOXEL_BITS) | idx[:, 2]


def _unique_inverse(keys: Array) -> tuple[Array, Array]:
    if _is_torch(keys):
        return torch.unique(keys, sorted=True, return_inverse=True)
    return np.unique(keys, return_inverse=True)


def _scores(tp: int, n_pred: int, n_gt: int) -> dict[str, float]:
    def ratio(num: float, den: int, what: str) -> float:
        return num / den if den else undefined_metric(what)

    return {"iou": ratio(tp, n_pred + n_gt - tp, "voxel IoU of two empty clouds"),
            "precision": ratio(tp, n_pred, "voxel precision of an empty prediction"),
            "recall": ratio(tp, n_gt, "voxel recall of an empty ground truth"),
            "f1": ratio(2 * tp, n_pred + n_gt, "voxel F1 of two empty clouds")}


def voxel_scores_by_subset(pred: Array, gt: Array, subsets: Subsets,
                           voxel_size: float = 0.1) -> dict[str, dict[str, float]]:
    """Voxel IoU, precision, recall and F1 of ``pred[mp]`` against ``gt[mg]`` for each ``name -> (mp, mg)``.

    Keys are packed and made unique once per cloud; a subset's voxel set is the set of voxels its points occupy.
    """
    up, inv_p = _unique_inverse(voxel_keys(pred, voxel_size))
    ug, inv_g = _unique_inverse(voxel_keys(gt, voxel_size))
    both = len(up) > 0 and len(ug) > 0
    if both:
        searchsorted = torch.searchsorted if _is_torch(up) else np.searchsorted
        pos = searchsorted(ug, up).clip(max=len(ug) - 1)  # where each pred voxel would sit among the gt voxels
        in_gt = ug[pos] == up
    out = {}
    for name, (mp, mg) in subsets.items():
        occ_p, occ_g = _full_bool(up, len(up), False), _full_bool(ug, len(ug), False)
        occ_p[inv_p[mp]] = True
        occ_g[inv_g[mg]] = True
        tp = int((occ_p & in_gt & occ_g[pos]).sum()) if both else 0
        out[name] = _scores(tp, int(occ_p.sum()), int(occ_g.sum()))
    return out


def voxel_scores(pred: Array, gt: Array, voxel_size: float = 0.1) -> dict[str, float]:
    """Voxel ``iou``, ``precision``, ``recall``, ``f1`` of cloud ``pred`` ``(N, 3)`` against ``gt`` ``(M, 3)``."""
    return voxel_scores_by_subset(pred, gt, _whole(pred, gt), voxel_size)["all"]


# --- one frame ---------------------------------------------------------------------------------------------------

def check_bins(bins: Mapping[str, tuple[float, float]]) -> None:
    """Raise ``ValueError`` unless every bin is ``name -> (lo, hi)`` with ``0 <= lo < hi`` and a usable name."""
    for name, edges in bins.items():
        if not name.isidentifier() or name == "all":
            raise ValueError(f"bin name {name!r} must be an identifier other than 'all' (it becomes a column suffix)")
        if len(edges) != 2 or not 0 <= edges[0] < edges[1]:
            raise ValueError(f"bin {name!r} needs edges (lo, hi) with 0 <= lo < hi metres, got {edges}")


def _check_images(pred: Array, gt: Array, sensor: Sensor, factor: int) -> None:
    shape = (sensor.beams, sensor.width)
    for name, img in (("pred", pred), ("gt", gt)):
        if tuple(img.shape) != shape:
            raise ValueError(f"{name} range image has shape {tuple(img.shape)}, sensor {sensor.name!r} needs {shape}")
        finite = torch.isfinite(img) if _is_torch(img) else np.isfinite(img)
        if not finite.all():
            raise ValueError(f"{name} range image has {int((~finite).sum())} NaN/Inf pixels")
    if (gt < 0).any():
        raise ValueError(f"gt range image has {int((gt < 0).sum())} negative pixels (empty must be 0)")
    if factor < 1 or sensor.beams % factor:
        raise ValueError(f"factor {factor} must be positive and divide the {sensor.beams} rows of {sensor.name!r}")


def _on_backend(img: Array, backend: str, device: torch.device) -> Array:
    if backend == "torch":
        return torch.as_tensor(img, device=device)
    return img.detach().cpu().numpy() if _is_torch(img) else np.asarray(img)


def evaluate_frame(pred_range_m: Array, gt_range_m: Array, sensor: Sensor, protocol: str = "tulip",
                   factor: int = 4, *, voxel_size: float = 0.1,
                   bins: Mapping[str, tuple[float, float]] = DEFAULT_BINS,
                   range_window: tuple[float, float] = RANGE_WINDOW, backend: str = "auto") -> dict[str, float]:
    """All metrics of one frame under ``protocol`` (``"tulip"`` or ``"valid"``, see module docstring).

    Args:
        pred_range_m: ``(H, W)`` predicted range, metres (numpy or torch, any finite values).
        gt_range_m: ``(H, W)`` ground-truth range, metres, 0 = empty (numpy or torch).
        sensor: the layout both images use (for unprojection); ``(H, W) == (sensor.beams, sensor.width)``.
        factor: rows ``0::factor`` are the measured input rows, copied from the GT before building clouds.
        voxel_size: voxel edge, metres.
        bins: ``name -> (lo, hi)`` range bins, metres, half-open.
        range_window: prediction pixels outside ``[lo, hi]`` metres are set to 0 (empty) first.
        backend: ``"auto"`` (torch on the device of CUDA tensors, else numpy with a KD-tree: CPU tensors are
            converted, since the torch brute force is far slower there), ``"numpy"`` or ``"torch"`` (on the
            device of ``pred_range_m`` if it is a tensor, else the CPU).

    Returns:
        ``{"mae", "cd", "iou", "precision", "recall", "f1"}`` for the whole frame and the same with suffix
        ``_<bin>`` per bin (e.g. ``"cd_far"``); MAE in metres, CD in m². Undefined values are NaN.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose from {PROTOCOLS}")
    if backend not in ("auto", "numpy", "torch"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'torch', got {backend!r}")
    check_bins(bins)
    device = pred_range_m.device if _is_torch(pred_range_m) else torch.device("cpu")
    if backend == "auto":
        backend = "torch" if device.type != "cpu" else "numpy"
    pred, gt = (_on_backend(img, backend, device) for img in (pred_range_m, gt_range_m))
    _check_images(pred, gt, sensor, factor)
    pred = clip_range(pred, *range_window)

    def counted(r: Array) -> Array:  # the protocol's pixels: all (empty = range 0) or the valid ones
        return r >= 0 if protocol == "tulip" else r > 0

    def in_bin(r: Array, edges: tuple[float, float]) -> Array:
        return (r >= edges[0]) & (r < edges[1])

    out = {"mae": mae(pred, gt, counted(gt))}
    out |= {metric_name("mae", name): mae(pred, gt, counted(gt) & in_bin(gt, edges)) for name, edges in bins.items()}

    downsample(pred, factor)[:] = downsample(gt, factor)  # clip_range returned a fresh image
    # Clouds of all H*W pixels in pixel order (empty ones at the origin); the protocol's pixel sets select points.
    clouds = [unproject(img, sensor, keep_empty=True) for img in (pred, gt)]
    ranges = [img.reshape(-1) for img in (pred, gt)]
    kept = [counted(r) for r in ranges]
    subsets = {"all": tuple(kept)}
    subsets |= {name: tuple(k & in_bin(r, edges) for k, r in zip(kept, ranges)) for name, edges in bins.items()}
    for name, cd in chamfer_by_subset(*clouds, subsets, same=ranges[0] == ranges[1]).items():
        out[metric_name("cd", name)] = cd
    for name, scores in voxel_scores_by_subset(*clouds, subsets, voxel_size).items():
        out |= {metric_name(metric, name): value for metric, value in scores.items()}
    return out


def aggregate(frames: Iterable[Mapping[str, float]]) -> dict:
    """Mean of every metric over frames, NaN (undefined) values excluded.

    Returns:
        ``{"n_frames": int, "mean": {metric: float}, "n_undefined": {metric: int}}``; a metric undefined in every
        frame has mean NaN.
    """
    frames = list(frames)
    names = list(dict.fromkeys(k for f in frames for k in f))
    mean, undefined = {}, {}
    for name in names:
        values = np.array([f.get(name, math.nan) for f in frames], dtype=np.float64)
        defined = values[~np.isnan(values)]
        mean[name] = float(defined.mean()) if len(defined) else math.nan
        undefined[name] = int(len(values) - len(defined))
    return {"n_frames": len(frames), "mean": mean, "n_undefined": undefined}
