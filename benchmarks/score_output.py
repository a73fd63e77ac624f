"""Reconstruction scores of what a user gets: each model's raw prediction and its output under each policy.

On the 7 real KITTI scans of ``shared/data/real`` (rows ``0::4`` kept and predicted back on ``kitti-tulip``):
the raw prediction and the output image of each ``--keep`` policy (:meth:`Upsampler.predict`), each under the
TULIP protocol (the published numbers; empty pixels count as points at the origin, so a pixel the policy
leaves empty meets the ground truth's own empty pixels there) and under the ``valid`` protocol, where a point
the policy does not emit does not exist (what the output cloud holds). MAE, CD (m²), IoU and F1, means over the scans (:mod:`flashsr.metrics`).

    .venv/bin/python benchmarks/score_output.py tulip_tiny bilinear_skip --keep all confident
"""
from __future__ import annotations

import argparse
import platform

import numpy as np
import torch

from flashsr.data import real_data_root
from flashsr.infer import Upsampler, keep_rows
from flashsr.io import read_scan
from flashsr.metrics import evaluate_frame
from flashsr.projection import project

METRICS = ("mae", "cd", "iou", "f1")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--keep", nargs="+", default=["all", "confident"])
    args = p.parse_args()
    print(f"# {platform.machine()}; real KITTI, 7 scans; MAE m / CD m² / IoU / F1")
    print("| model | output | protocol | points / frame | MAE | CD | IoU | F1 |\n|---|---|---|---|---|---|---|---|")
    scans = [read_scan(f) for f in sorted((real_data_root() / "kitti-hdl64").glob("*.bin"))]
    for name in args.models:
        up = Upsampler.load(name)
        sensor = up.sensor
        rows: dict[tuple[str, str], list[dict]] = {}
        for points in scans:
            gt = project(points, sensor).range
            low = project(keep_rows(points, sensor, 4), sensor.low_res(4)).range
            raw, _ = up.predict_raw(torch.from_numpy(low[None]))
            outputs = {"raw": raw[0].numpy()} | {f"keep={keep}": up.finish(low[None], raw, keep=keep).range[0]
                                                 for keep in args.keep}
            for output, image in outputs.items():
                for protocol in ("tulip", "valid"):
                    rows.setdefault((output, protocol), []).append(
                        {**evaluate_frame(image, gt, sensor, protocol, 4), "n": int((image > 0).sum())})
        for (output, protocol), frames in rows.items():
            mean = {k: float(np.mean([f[k] for f in frames])) for k in (*METRICS, "n")}
            print(f"| `{name}` | {output} | {protocol} | {mean['n']:,.0f} px | " +
                  " | ".join(f"{mean[k]:.4f}" for k in METRICS) + " |", flush=True)


if __name__ == "__main__":
    main()
