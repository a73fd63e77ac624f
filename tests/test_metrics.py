"""Metrics against slow obvious references (Python loops, sets of voxel tuples), hand-made known answers, both
protocols on a tiny image, torch path == numpy path, and bad-input errors."""
import contextlib
import math
import warnings
from unittest import mock

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from flashsr import metrics
from flashsr.data import load_range_image
from flashsr.metrics import (UndefinedMetricWarning, aggregate, chamfer_by_subset, chamfer_distance,
                             evaluate_frame, voxel_keys, voxel_scores, voxel_scores_by_subset)
from flashsr.projection import unproject
from flashsr.sensors import Sensor, get_sensor

BACKENDS = ["pykdtree", "scipy", "torch"]
TINY = Sensor("tiny", 8, 4, fov_up_deg=2.0, fov_down_deg=-24.8)  # rows 0 and 4 are measured at factor 4
NEAR = {"near": (0.0, 30.0)}  # for images without far points (a far bin would be undefined)


# --- slow references ---------------------------------------------------------------------------------------------

def brute_chamfer(pred, gt) -> float:
    def one_way(a, b):
        return sum(min(sum((float(x) - float(y)) ** 2 for x, y in zip(pa, pb)) for pb in b) for pa in a) / len(a)
    return one_way(gt, pred) + one_way(pred, gt)


def voxel_set(points, size) -> set:
    return {tuple(math.floor(float(c) * (1.0 / size)) for c in p) for p in points}  # the documented floor(x*(1/s))


def brute_voxels(pred, gt, size) -> dict:
    p, g = voxel_set(pred, size), voxel_set(gt, size)
    tp = len(p & g)
    prec, rec = tp / len(p), tp / len(g)
    return {"iou": tp / len(p | g), "precision": prec, "recall": rec,
            "f1": 2 * prec * rec / (prec + rec) if prec + rec else 0.0}


# --- strategies and helpers --------------------------------------------------------------------------------------

coord = st.one_of(st.floats(-3, 3, width=32), st.sampled_from([0.0, 0.25, 1.0, -0.5]))  # duplicates happen
cloud = st.integers(1, 30).flatmap(lambda n: arrays(np.float32, (n, 3), elements=coord))


def as_backend(backend, *arrays_):
    """Arrays as torch tensors for the torch path, numpy otherwise (``pykdtree``/``scipy`` picked by patching)."""
    return [torch.from_numpy(np.asarray(a)) for a in arrays_] if backend == "torch" else list(arrays_)


def kdtree(backend):
    return mock.patch.object(metrics, "_PyKDTree", None) if backend == "scipy" else contextlib.nullcontext()


# --- Chamfer -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=40, deadline=None)
@given(pred=cloud, gt=cloud)
def test_chamfer_matches_brute_force(backend, pred, gt):
    with kdtree(backend):
        got = chamfer_distance(*as_backend(backend, pred, gt))
    assert got == pytest.approx(brute_chamfer(pred, gt), rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=40, deadline=None)
@given(data=st.data(), pred=cloud, gt=cloud)
def test_chamfer_subsets_match_brute_force(backend, data, pred, gt):
    mp = data.draw(arrays(bool, len(pred)))
    mg = data.draw(arrays(bool, len(gt)))
    with kdtree(backend), warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedMetricWarning)
        t_pred, t_gt, t_mp, t_mg = as_backend(backend, pred, gt, mp, mg)
        got = chamfer_by_subset(t_pred, t_gt, {"s": (t_mp, t_mg)})["s"]
    if mp.any() and mg.any():
        assert got == pytest.approx(brute_chamfer(pred[mp], gt[mg]), rel=1e-5, abs=1e-9)
    else:
        assert math.isnan(got)


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=30, deadline=None)
@given(data=st.data(), gt=cloud)
def test_chamfer_same_points_skip_search(backend, data, gt):
    """Pixel-aligned clouds where ``same`` marks coinciding points give the brute-force answer."""
    n = len(gt)
    pred = data.draw(arrays(np.float32, (n, 3), elements=coord))
    same = data.draw(arrays(bool, n))
    pred[same] = gt[same]
    mp, mg = data.draw(arrays(bool, n)), data.draw(arrays(bool, n))
    with kdtree(backend), warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedMetricWarning)
        args = as_backend(backend, pred, gt, mp, mg, same)
        got = chamfer_by_subset(args[0], args[1], {"s": (args[2], args[3])}, same=args[4])["s"]
    if mp.any() and mg.any():
        assert got == pytest.approx(brute_chamfer(pred[mp], gt[mg]), rel=1e-5, abs=1e-9)


def test_chamfer_known_answers():
    a = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    assert chamfer_distance(a, a) == 0.0
    assert chamfer_distance(a[:1], a[:1] + [0, 3, 0]) == pytest.approx(18.0)  # 9 each way
    assert chamfer_distance(a, a[:1]) == pytest.approx(0.5)  # gt->pred 0; pred->gt (0 + 1) / 2


def test_chamfer_empty_cloud_is_nan_with_warning():
    a = np.ones((3, 3), np.float32)
    with pytest.warns(UndefinedMetricWarning, match="empty cloud"):
        assert math.isnan(chamfer_distance(a[:0], a))


# --- voxels ------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["numpy", "torch"])
@settings(max_examples=40, deadline=None)
@given(data=st.data(), pred=cloud, gt=cloud, size=st.sampled_from([0.1, 0.5, 1.3]))
def test_voxel_subsets_match_python_sets(backend, data, pred, gt, size):
    mp = data.draw(arrays(bool, len(pred)))
    mg = data.draw(arrays(bool, len(gt)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedMetricWarning)
        t_pred, t_gt, t_mp, t_mg = as_backend(backend, pred, gt, mp, mg)
        got = voxel_scores_by_subset(t_pred, t_gt, {"all": (t_mp | True, t_mg | True), "s": (t_mp, t_mg)}, size)
    assert got["all"] == pytest.approx(brute_voxels(pred, gt, size))
    if mp.any() and mg.any():
        assert got["s"] == pytest.approx(brute_voxels(pred[mp], gt[mg], size))


def test_voxel_known_answers():
    centres = (np.array([[0, 0, 0], [1, 2, -3], [-4, 5, 6]], np.float32) + 0.5) * 0.5  # voxel centres, size 0.5
    same = voxel_scores(centres, centres, 0.5)
    assert same == {"iou": 1.0, "precision": 1.0, "recall": 1.0, "f1": 1.0}
    shifted = voxel_scores(centres + [0.5, 0, 0], centres, 0.5)
    assert shifted == {"iou": 0.0, "precision": 0.0, "recall": 0.0, "f1": 0.0}
    half = voxel_scores(centres[:2], centres, 0.5)  # 2 of 3 voxels
    assert half == pytest.approx({"iou": 2 / 3, "precision": 1.0, "recall": 2 / 3, "f1": 0.8})


def test_voxel_grid_anchored_at_origin():
    keys = voxel_keys(np.array([[0.0, 0.0, 0.0], [0.099, 0.0, 0.0], [-0.001, 0.0, 0.0]], np.float32), 0.1)
    assert keys[0] == keys[1] != keys[2]  # faces on multiples of the voxel size; floor, not round


def test_voxel_empty_prediction():
    gt = np.ones((4, 3), np.float32)
    with pytest.warns(UndefinedMetricWarning, match="precision"):
        got = voxel_scores(gt[:0], gt)
    assert got["iou"] == 0.0 and got["recall"] == 0.0 and got["f1"] == 0.0 and math.isnan(got["precision"])
    with pytest.warns(UndefinedMetricWarning):
        assert all(math.isnan(v) for v in voxel_scores(gt[:0], gt[:0]).values())


def test_voxel_keys_reject_far_points_and_bad_size():
    with pytest.raises(ValueError, match="cannot be voxelised"):
        voxel_keys(np.array([[2e5, 0, 0]], np.float32), 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_keys(np.zeros((1, 3), np.float32), 0.0)


# --- protocols on a tiny image -----------------------------------------------------------------------------------

def tiny_pair():
    """GT 10 m with one empty pixel and one far pixel; prediction 1 m off, one pixel < 2 m, one > 80 m.

    Errors after clipping: (1,0) 0 (both empty), (3,2) 10, (5,3) 10, the other 29 pixels 1 (sum 49).
    """
    gt = np.full((8, 4), 10.0, np.float32)
    gt[1, 0], gt[2, 1] = 0.0, 40.0
    pred = gt + 1
    pred[3, 2], pred[5, 3] = 1.0, 100.0
    return pred, gt


@pytest.mark.parametrize("protocol, mae, mae_near", [("tulip", 49 / 32, 48 / 31), ("valid", 49 / 31, 48 / 30)])
def test_protocol_mae_known(protocol, mae, mae_near):
    got = evaluate_frame(*tiny_pair(), TINY, protocol)
    assert got["mae"] == pytest.approx(mae)
    assert got["mae_near"] == pytest.approx(mae_near)
    assert got["mae_far"] == pytest.approx(1.0)


def test_protocols_differ_by_origin_points():
    """A prediction that fills the one empty GT pixel: ``valid`` sees one extra point, ``tulip`` also an origin
    point in the GT cloud (range 10 m from every predicted point)."""
    gt = np.full((8, 4), 10.0, np.float32)
    gt[1, 0] = 0.0
    pred = np.full_like(gt, 10.0)
    pts = unproject(pred, TINY)
    d2 = float(((pts[4] - np.delete(pts, 4, axis=0)) ** 2).sum(1).min())  # pixel (1, 0) is point 4
    n = 32
    valid = evaluate_frame(pred, gt, TINY, "valid", bins=NEAR)
    tulip = evaluate_frame(pred, gt, TINY, "tulip", bins=NEAR)
    assert valid["mae"] == 0.0 and tulip["mae"] == pytest.approx(10 / 32)  # valid: GT-empty pixels do not count
    assert valid["cd"] == pytest.approx(d2 / n, rel=1e-5)  # gt->pred 0; the extra point once
    assert tulip["cd"] == pytest.approx(100.0 / n + min(d2, 100.0) / n, rel=1e-5)
    assert valid["precision"] == pytest.approx(31 / 32) and valid["recall"] == 1.0
    assert tulip["recall"] == pytest.approx(31 / 32)  # the GT origin voxel is missed


def test_measured_rows_copied_back_after_mae():
    gt = np.full((8, 4), 10.0, np.float32)
    pred = gt.copy()
    pred[0] = pred[4] = 20.0  # wrong only on the measured rows
    got = evaluate_frame(pred, gt, TINY, "valid", bins=NEAR)
    assert got["mae"] == pytest.approx(10 * 8 / 32)
    assert got["cd"] == 0.0 and got["iou"] == 1.0 and got["f1"] == 1.0


def test_far_bin_empty_is_nan_and_warns():
    gt = np.full((8, 4), 10.0, np.float32)
    with pytest.warns(UndefinedMetricWarning):
        got = evaluate_frame(gt, gt, TINY, "valid")
    assert math.isnan(got["mae_far"]) and math.isnan(got["cd_far"]) and math.isnan(got["iou_far"])
    assert got["cd"] == 0.0 and got["cd_near"] == 0.0 and got["iou_near"] == 1.0


def test_bins_by_own_range():
    """A GT point at 29 m predicted at 31 m: the GT point is near, the predicted one far."""
    gt = np.full((8, 4), 10.0, np.float32)
    gt[2, 1] = 29.0
    pred = gt.copy()
    pred[2, 1] = 31.0
    with pytest.warns(UndefinedMetricWarning):  # no GT pixel in the far bin
        got = evaluate_frame(pred, gt, TINY, "valid", bins={"near": (0, 30), "far": (30, 60)})
    assert got["mae_near"] == pytest.approx(2 / 32) and math.isnan(got["mae_far"])
    assert got["recall_near"] == pytest.approx(31 / 32) and got["precision_near"] == 1.0
    assert got["precision_far"] == 0.0 and math.isnan(got["recall_far"])


@pytest.mark.parametrize("protocol", metrics.PROTOCOLS)
def test_torch_path_equals_numpy_path(protocol):
    sensor = Sensor("small", 16, 64, fov_up_deg=2.0, fov_down_deg=-24.8)
    rng = np.random.default_rng(1)
    gt = rng.uniform(0, 70, (16, 64)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.2] = 0
    pred = (gt + rng.normal(0, 2, gt.shape)).astype(np.float32)
    a = evaluate_frame(pred, gt, sensor, protocol)
    b = evaluate_frame(torch.from_numpy(pred), torch.from_numpy(gt), sensor, protocol, backend="torch")
    assert a.keys() == b.keys()
    assert b == pytest.approx(a, rel=1e-5, abs=1e-7)
    assert evaluate_frame(torch.from_numpy(pred), gt, sensor, protocol) == a  # auto: CPU tensors use numpy


@pytest.mark.real
@pytest.mark.parametrize("protocol", metrics.PROTOCOLS)
def test_real_frame_perfect_prediction(real_data, protocol):
    """pred == gt: only pixels the 2-80 m window blanks cost anything; with a 0-200 m window all is exact."""
    sensor = get_sensor("kitti-tulip")
    gt = load_range_image(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", sensor)
    got = evaluate_frame(gt, gt, sensor, protocol)
    blanked = (gt < 2) | (gt > 80)
    pixels = gt >= 0 if protocol == "tulip" else gt > 0
    assert blanked.any()
    assert got["mae"] == pytest.approx(gt[blanked].sum(dtype=np.float64) / pixels.sum(), rel=1e-6)
    assert 0 < got["cd"] and 0.9 < got["iou"] < 1 and got["precision"] == 1.0  # blanked pixels are missed
    exact = evaluate_frame(gt, gt, sensor, protocol, range_window=(0.0, 200.0))
    assert exact["mae"] == 0.0 and exact["cd"] == 0.0 and exact["iou"] == exact["f1_near"] == exact["iou_far"] == 1.0


# --- bad input ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("change, match", [
    (lambda p, g: (p[:4], g), "shape"),
    (lambda p, g: (p[:, :3], g[:, :3]), "shape"),
    (lambda p, g: (np.where(p > 20, np.nan, p), g), "pred .* NaN/Inf"),
    (lambda p, g: (p, np.where(g > 20, np.inf, g)), "gt .* NaN/Inf"),
    (lambda p, g: (p, -g), "negative"),
])
def test_bad_images_raise(change, match):
    with pytest.raises(ValueError, match=match):
        evaluate_frame(*change(*tiny_pair()), TINY)
    with pytest.raises(ValueError, match=match):
        evaluate_frame(*[torch.from_numpy(np.asarray(a)) for a in change(*tiny_pair())], TINY, backend="torch")


@pytest.mark.parametrize("kwargs, match", [
    ({"protocol": "paper"}, "unknown protocol"),
    ({"factor": 3}, "factor"),
    ({"bins": {"near": (30, 0)}}, "edges"),
    ({"bins": {"near-ish": (0, 30)}}, "identifier"),
    ({"voxel_size": -1}, "voxel_size"),
    ({"backend": "cuda"}, "backend"),
])
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate_frame(*tiny_pair(), TINY, **kwargs)


# --- aggregation -------------------------------------------------------------------------------------------------

def test_aggregate_excludes_and_counts_nan():
    got = aggregate([{"mae": 1.0, "cd": math.nan}, {"mae": 3.0, "cd": 2.0}, {"mae": 2.0, "cd": math.nan}])
    assert got["n_frames"] == 3
    assert got["mean"] == {"mae": 2.0, "cd": 2.0}
    assert got["n_undefined"] == {"mae": 0, "cd": 2}
    assert math.isnan(aggregate([{"cd": math.nan}])["mean"]["cd"])
