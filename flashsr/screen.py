"""Point screen: a small learned check that drops the predicted points most likely to be off the surface.

The ``"confident"`` output policy (:mod:`flashsr.infer`) keeps the predicted points whose bracket kind and
agreement with the interpolation make them likely right within 0.5 m (:mod:`flashsr.confidence`). A robot's
odometry needs more than that: on simulated VLP-16 drives, removing (with the truth, an oracle) the kept points
that are off by more than 0.1 m turned KISS-ICP's per-frame error from a tie with the 16-beam input into a clear
gain (``benchmarks/README.md``, "Seventh session"), where halving every point's error did not. A point's error
shows in its neighbourhood: points on rough or broken rows (vegetation, corners, poles, the ends of surfaces) are
off far more often than points on rows that are smooth across the scan line.

A :class:`PointScreen` reads :data:`FEATURES` numbers per predicted pixel from the input, the policy's output
and the interpolation (:func:`screen_features`) and estimates with a two-layer perceptron the probability that
the point is off by more than ``tolerance_m`` (or has no true return); the policy drops the points at or above
``threshold``. Each shipped per-sensor model that has one carries its own (catalogue key ``screen``: the
safetensors file beside the model's weights and the threshold), trained on
simulated scans of its sensor (never on real ones) by ``benchmarks/train_screen.py``; the threshold was chosen
with the downstream benchmark. The perceptron is 1,697 numbers; features and perceptron together cost about 8 ms
per 64 x 1024 frame on a 2-core CPU (``benchmarks/README.md``, "Seventh session").
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import save_file

from flashsr.confidence import ground_levels
from flashsr.sensors import Sensor

#: Names of the per-pixel features of :func:`screen_features`, in order.
FEATURES = ("log_range", "departure", "left1", "right1", "left2", "right2", "left3", "right3", "jump",
            "rough_row_a", "rough_row_b", "jump_left", "jump_right", "jump_next_row", "jump_prev_row",
            "row_in_bracket", "height", "horizontal")
#: What "off" means for a screen: ``|predicted - true| > TOLERANCE_M`` metres, or no true return.
TOLERANCE_M = 0.1


def _rel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``|a - b| / min(a, b)``, 1 where either is empty (<= 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((a > 0) & (b > 0), np.abs(a - b) / np.minimum(a, b), np.float32(1.0))


def screen_features(low_m: np.ndarray, out_m: np.ndarray, interp_m: np.ndarray, sensor: Sensor, factor: int,
                    offset: int = 0, where: np.ndarray | None = None) -> np.ndarray:
    """Features of the predicted pixels ``where`` (``(B, H, W)`` bool; default: every pixel of ``out_m`` > 0 off
    the measured rows), ``(N, len(FEATURES))`` float32 in ``np.nonzero(where)`` order, each scaled to about
    [-1, 2].

    Args:
        low_m: ``(B, h, W)`` measured rows ``offset::factor`` of ``sensor``, metres (0 empty).
        out_m: ``(B, H, W)`` the output policy's image, metres: measured rows filled in, dropped pixels 0.
        interp_m: ``(B, H, W)`` the strongest interpolation of ``low_m``, metres.

    Columns wrap around (a spinning sensor's 360° turn). The features: the log range; the departure from the
    interpolation; the relative range difference to the pixels 1, 2 and 3 columns to the left and right on the
    same row (1 where either is empty); the bracket's relative jump, the roughness across the scan line of its two
    measured rows (image rows ``a < b``), the jumps of the brackets to its left and right and on the next and
    previous image rows (1 past the measured rows); the row's place in its bracket; the point's height above the
    frame's ground level (:func:`flashsr.confidence.ground_levels`) and its horizontal distance. Bracket features
    are 0 on rows outside the measured ones.
    """
    low, out, interp = (np.asarray(x, np.float32) for x in (low_m, out_m, interp_m))
    h, w = low.shape[-2:]
    if where is None:
        where = out > 0
        where[:, offset::factor] = False
    b, r, c = np.nonzero(where)
    rng = out[b, r, c]
    feats = [np.log1p(rng), np.clip((rng - interp[b, r, c]) / np.maximum(interp[b, r, c], 1e-3), -0.1, 0.1) * 10]
    for shift in (1, 2, 3):
        for side in (-shift, shift):
            feats.append(np.clip(_rel(rng, out[b, r, (c + side) % w]), 0, 0.2) * 5)
    inside = (r > offset) & (r < offset + (h - 1) * factor) & ((r - offset) % factor != 0)
    i = np.clip((r - offset) // factor, 0, h - 2)
    jump = np.clip(_rel(low[:, :-1], low[:, 1:]), 0, 1)  # (B, h-1, W)
    rough = np.clip(np.maximum(_rel(low, np.roll(low, 1, -1)), _rel(low, np.roll(low, -1, -1))), 0, 0.2) * 5
    one = np.float32(1.0)
    bracket = [jump[b, i, c], rough[b, i, c], rough[b, i + 1, c], jump[b, i, (c - 1) % w], jump[b, i, (c + 1) % w],
               np.where(i + 1 < h - 1, jump[b, np.minimum(i + 1, h - 2), c], one),
               np.where(i > 0, jump[b, np.maximum(i - 1, 0), c], one),
               ((r - offset) % factor) / np.float32(factor)]
    feats += [np.where(inside, v, np.float32(0.0)) for v in bracket]
    level = ground_levels(low, sensor, factor, offset)
    elev = np.radians(sensor.row_elevations_deg())[r]
    z = rng * np.sin(elev) + sensor.row_heights_m()[r]
    feats.append(np.clip(z - level[b], -1, 5))
    feats.append(np.clip(rng * np.cos(elev) / 50, 0, 2))
    return np.stack(feats, -1).astype(np.float32)


@dataclass(frozen=True)
class PointScreen:
    """A two-layer perceptron over :func:`screen_features` -> the probability that a point is off.

    Attributes:
        weights: ``(w1 (K, F), b1 (K,), w2 (K, K), b2 (K,), w3 (1, K), b3 (1,))`` float32 (torch's
            ``nn.Linear`` layout), ``F = len(FEATURES)``.
        threshold: the policy drops points whose probability is at least this.
        tolerance_m: what "off" meant in training (:data:`TOLERANCE_M`).
    """

    weights: tuple[np.ndarray, ...]
    threshold: float
    tolerance_m: float = TOLERANCE_M

    def __post_init__(self) -> None:
        shapes = [np.shape(x) for x in self.weights]
        if len(shapes) != 6 or shapes[0][1:] != (len(FEATURES),) or shapes[5] != (1,) or \
                shapes[2] != (shapes[0][0], shapes[0][0]) or shapes[4] != (1, shapes[0][0]):
            raise ValueError(f"a point screen needs 6 arrays (w1 (K, {len(FEATURES)}), b1, w2 (K, K), b2, "
                             f"w3 (1, K), b3 (1,)), got shapes {shapes}")
        if not all(np.isfinite(x).all() for x in self.weights):
            raise ValueError("a point screen's weights must be finite")
        if not 0.0 < self.threshold <= 1.0:
            raise ValueError(f"a point screen's threshold must lie in (0, 1], got {self.threshold}")

    def p_off(self, features: np.ndarray) -> np.ndarray:
        """``(..., F)`` features -> ``(...)`` float32 probability that each point is off."""
        w1, b1, w2, b2, w3, b3 = (torch.from_numpy(np.ascontiguousarray(w)) for w in self.weights)
        x = torch.from_numpy(np.ascontiguousarray(features, np.float32))
        with torch.inference_mode():
            x = torch.relu(torch.nn.functional.linear(x, w1, b1))
            x = torch.relu(torch.nn.functional.linear(x, w2, b2))
            return torch.sigmoid(torch.nn.functional.linear(x, w3, b3)[..., 0]).numpy()

    def drops(self, low_m: np.ndarray, out_m: np.ndarray, interp_m: np.ndarray, sensor: Sensor, factor: int,
              offset: int = 0) -> np.ndarray:
        """``(B, H, W)`` bool: the emitted predicted pixels of ``out_m`` (> 0, off the measured rows) that the
        screen drops (arguments as in :func:`screen_features`)."""
        out = np.asarray(out_m)
        predicted = out > 0
        predicted[:, offset::factor] = False
        drop = np.zeros_like(predicted)
        if predicted.any():
            feats = screen_features(low_m, out, interp_m, sensor, factor, offset, predicted)
            drop[predicted] = self.p_off(feats) >= self.threshold
        return drop

    def save(self, path: "str | Path") -> None:
        """Write the weights to a safetensors file (the feature names and tolerance in its metadata), atomically
        (temp file + rename); the threshold stays with the caller (the catalogue's ``screen`` entry)."""
        path = Path(path)
        meta = {"features": json.dumps(list(FEATURES)), "tolerance_m": str(self.tolerance_m)}
        tmp = path.with_name(path.name + ".tmp")
        save_file({k: np.ascontiguousarray(v, np.float32) for k, v in zip(_NAMES, self.weights)}, str(tmp), meta)
        os.chmod(tmp, 0o644)  # safetensors creates it private; shipped files must be readable by every user
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: "str | Path", threshold: float) -> "PointScreen":
        """A screen saved by :meth:`save`, with ``threshold``; ``ValueError`` naming the file and the problem
        (not a safetensors file, other features, missing or malformed weights)."""
        path = Path(path)
        try:
            with safe_open(str(path), "np") as f:
                meta = f.metadata() or {}
                tensors = {k: f.get_tensor(k) for k in f.keys()}
            features = tuple(json.loads(meta.get("features", "[]")))
            tolerance = float(meta.get("tolerance_m", TOLERANCE_M))
        except Exception as e:  # safetensors' SafetensorError, bad JSON: the file is not a screen
            raise ValueError(f"{path}: not a point screen file ({e})") from None
        if features != FEATURES:
            raise ValueError(f"{path}: the screen was trained on features {list(features)}, this flashsr computes "
                             f"{list(FEATURES)}")
        if missing := [k for k in _NAMES if k not in tensors]:
            raise ValueError(f"{path}: no {', '.join(missing)} in the point screen file")
        try:
            return cls(tuple(tensors[k].astype(np.float32) for k in _NAMES), threshold, tolerance)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None


_NAMES = ("w1", "b1", "w2", "b2", "w3", "b3")
