"""Reconstruction scores of what a user gets: each model's raw prediction and its output under each policy.

On the 7 real KITTI scans of ``shared/data/real`` (rows ``0::4`` kept and predicted back on ``kitti-tulip``):
the raw prediction and the output image of each ``--keep`` policy (:meth:`Upsampler.predict`), each under the
TULIP protocol (the published numbers; empty pixels count as points at the origin, so a pixel the policy
leaves empty meets the ground truth's own empty pixels there) and under the ``valid`` protocol, where a point
the policy does not emit does not exist (what the output cloud holds). MAE, CD (m²), IoU and F1, means over the
scans (:mod:`flashsr.metrics`).

The ``cloud`` protocol scores the point cloud itself, as ``Upsampler.upsample`` returns it, against every point of
the real 64-beam scan (CD, voxel IoU and F1 at 0.1 m; no MAE, which needs pixels): unlike the images, it sees where
the placement (``--placement``, :data:`flashsr.infer.PLACEMENTS`) puts the predicted points. The input's own
points are scored the same way.

    .venv/bin/python benchmarks/score_output.py tulip_tiny bilinear_skip --keep all confident --placement policy grid
"""
from __future__ import annotations

import argparse
import platform

import numpy as np
import torch

from flashsr.data import real_data_root
from flashsr.infer import PLACEMENTS, Upsampler, keep_rows, low_res_input
from flashsr.io import read_scan
from flashsr.metrics import chamfer_distance, evaluate_frame, voxel_scores
from flashsr.projection import project

METRICS = ("mae", "cd", "iou", "f1")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--keep", nargs="+", default=["all", "confident"])
    p.add_argument("--placement", nargs="+", default=["policy"], choices=("policy", *PLACEMENTS),
                   help="the placements the cloud protocol scores each policy's output with (policy: its own)")
    args = p.parse_args()
    print(f"# {platform.machine()}; real KITTI, 7 scans; MAE m / CD m² / IoU / F1")
    print("| model | output | protocol | points / frame | MAE | CD | IoU | F1 |\n|---|---|---|---|---|---|---|---|")
    scans = [read_scan(f) for f in sorted((real_data_root() / "kitti-hdl64").glob("*.bin"))]
    first = Upsampler.load(args.models[0]).sensor
    print_row("input (rows 0::4)", "points", "cloud", [cloud_scores(keep_rows(s, first, 4), s) for s in scans])
    for name in args.models:
        up = Upsampler.load(name)
        sensor = up.sensor
        placements = {keep: list(dict.fromkeys(up.placement_of(keep) if p == "policy" else p for p in args.placement))
                      for keep in args.keep}
        rows: dict[tuple[str, str], list[dict]] = {}
        for points in scans:
            gt = project(points, sensor).range
            low_points, low = low_res_input(points, sensor, 4, drop_beams=4)
            raw, _ = up.predict_raw(torch.from_numpy(low.range[None]))
            finished = {keep: up.finish(low.range[None], raw, keep=keep) for keep in args.keep}
            outputs = {"raw": raw[0].numpy()} | {f"keep={keep}": pred.range[0] for keep, pred in finished.items()}
            for output, image in outputs.items():
                for protocol in ("tulip", "valid"):
                    rows.setdefault((output, protocol), []).append(
                        {**evaluate_frame(image, gt, sensor, protocol, 4), "n": int((image > 0).sum())})
            for keep, pred in finished.items():
                for where in placements[keep]:
                    up.placement = where
                    cloud = up.merge_points(low_points, pred.range[0], pred.confidence[0], None, sensor, low.index,
                                            keep)
                    rows.setdefault((f"keep={keep}, {where} placement", "cloud"), []).append(
                        cloud_scores(cloud, points))
            up.placement = None
        for (output, protocol), frames in rows.items():
            print_row(f"`{name}`", output, protocol, frames)


def cloud_scores(cloud: np.ndarray, scan: np.ndarray) -> dict[str, float]:
    """The ``cloud`` protocol (module docstring) of one output cloud ``(N, >=3)`` against its full scan."""
    return {"mae": float("nan"), "cd": chamfer_distance(cloud[:, :3], scan[:, :3]),
            **voxel_scores(cloud[:, :3], scan[:, :3]), "n": len(cloud)}


def print_row(model: str, output: str, protocol: str, frames: list[dict]) -> None:
    mean = {k: float(np.mean([f[k] for f in frames])) for k in (*METRICS, "n")}
    unit = "points" if protocol == "cloud" else "px"
    print(f"| {model} | {output} | {protocol} | {mean['n']:,.0f} {unit} | " +
          " | ".join("-" if np.isnan(mean[k]) else f"{mean[k]:.4f}" for k in METRICS) + " |", flush=True)


if __name__ == "__main__":
    main()
