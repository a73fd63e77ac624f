"""Is the MC-dropout std informative? A model trained with ``dropout > 0``, on its run's held-out test split.

For every test frame (the run's ``split/test.txt``, kitti-tulip images, input rows 0::4), over the GT-valid pixels
of the predicted rows: MAE of the plain prediction; MC(N) with LiDAR-SR's filter (pixels whose std exceeds
0.03 x mean emptied): the share of pixels kept, the MAE of the MC mean on them and of the plain prediction on the
same pixels; Spearman's rank correlation of the MC std with the plain prediction's absolute error.

    .venv/bin/flashsr train --config configs/tulip_tiny_sim.yaml model.kwargs.dropout=0.1 \\
        train.out_dir=runs/tulip_tiny_mc
    .venv/bin/python benchmarks/bench_mc_quality.py runs/tulip_tiny_mc
"""
from __future__ import annotations

import argparse
import shlex
import sys

import numpy as np
import torch
from scipy.stats import spearmanr

from flashsr.data import load_range_image, read_split
from flashsr.infer import Upsampler
from flashsr.sensors import get_sensor


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a training run folder (best.safetensors, split/test.txt)")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    up = Upsampler.load(f"{args.run}/best.safetensors")
    files = read_split(f"{args.run}/split/test.txt")
    sensor = get_sensor("kitti-tulip")
    rows, errors, stds = [], [], []
    for f in files:
        gt = torch.from_numpy(load_range_image(f, sensor))
        plain = up.predict_raw(gt[None, 0::4])[0][0].numpy()
        mean, std = (t[0].numpy() for t in up.predict_raw(gt[None, 0::4], mc_samples=args.samples))
        g = gt.numpy()
        scored = g > 0
        scored[0::4] = False  # measured rows are copied back
        kept = scored & (mean > 0)
        err = np.abs(plain - g)
        rows.append((err[scored].mean(), kept.sum() / scored.sum(), np.abs(mean - g)[kept].mean(), err[kept].mean()))
        errors.append(err[scored])
        stds.append(std[scored])
    mae, share, mc_mae, plain_kept = np.mean(rows, 0)
    rho = spearmanr(np.concatenate(stds), np.concatenate(errors)).statistic
    print(f"{args.run}: {len(files)} test frames; plain MAE {mae:.3f} m; MC({args.samples}) + filter keeps "
          f"{share:.1%} of the pixels, MC-mean MAE on them {mc_mae:.3f} m (plain: {plain_kept:.3f} m); "
          f"Spearman(std, |plain error|) {rho:.3f}")
    print("rerun:", shlex.join([".venv/bin/python", "benchmarks/bench_mc_quality.py", *(argv or sys.argv[1:])]))


if __name__ == "__main__":
    main()
