"""Train the point screen (:mod:`flashsr.screen`) of a shipped model on simulated scans of its own sensor.

Each frame: a simulated full-resolution drive frame (seeds 9000.., never a training, calibration or benchmark
seed) of the sensor the model's training scans were simulated with, rows ``offset::factor`` kept
(:func:`flashsr.infer.low_res_input`), predicted back with the model under the ``"confident"`` policy *without*
a screen, and every emitted predicted point labelled *off* where it lies more than 0.1 m from the full scan's
range on its pixel or the full scan has no return there. A two-layer perceptron (32 units) learns the label from
:func:`flashsr.screen.screen_features` (binary cross-entropy, Adam, seeded). The last drive is held out: its
share of off points among those kept at the threshold is printed. With ``--catalogue`` the screen is written
as ``NAME_screen.safetensors`` beside the model's weights and entered into ``flashsr/weights/pretrained.json``
(key ``screen``) with the threshold given (the tolerance is in the file's metadata): chosen by the
downstream benchmark (``benchmarks/bench_downstream.py``), not by this script.

    .venv/bin/python benchmarks/train_screen.py tulip_tiny_vlp16 --threshold 0.5 [--catalogue]
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibrate_confidence import simulated_sensor  # noqa: E402

from flashsr.infer import Upsampler, low_res_input
from flashsr.models.pretrained import CATALOGUE, WEIGHTS_DIR, shipped_models, write_catalogue
from flashsr.projection import project
from flashsr.screen import TOLERANCE_M, PointScreen, screen_features
from flashsr.simulate import simulate_scan


def drive_samples(up: Upsampler, seed: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """``(features (N, F) float32, off (N,) bool)`` of the emitted predicted points of one simulated drive."""
    simulated = simulated_sensor(up.sensor)
    xs, ys = [], []
    for frame in range(frames):
        points = simulate_scan(simulated, seed=seed, frame=frame).points
        low = low_res_input(points, up.sensor, up.factor, up.offset, drop_beams=up.factor)[1].range[None]
        out = up.predict(low, keep="confident").range
        truth = project(points, up.sensor).range[None]
        emitted = out > 0
        emitted[:, up.offset::up.factor] = False
        xs.append(screen_features(low, out, up.interpolation(low), up.sensor, up.factor, up.offset, emitted))
        ys.append(((truth <= 0) | (np.abs(out - truth) > TOLERANCE_M))[emitted])
    return np.concatenate(xs), np.concatenate(ys)


def fit(x: np.ndarray, y: np.ndarray, *, epochs: int, hidden: int = 32, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Train the perceptron; its weights in :class:`PointScreen`'s layout."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                              torch.nn.ReLU(), torch.nn.Linear(hidden, 1))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))
    for _ in tqdm(range(epochs), desc="train screen", unit="epoch", disable=None):
        for batch in torch.randperm(len(xt)).split(4096):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xt[batch])[:, 0], yt[batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return tuple(t.detach().numpy().astype(np.float32) for t in net.state_dict().values())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="shipped model name")
    p.add_argument("--threshold", type=float, required=True, help="drop points rated off with at least this")
    p.add_argument("--seeds", type=int, nargs="+", default=[9000, 9001, 9002, 9003],
                   help="simulated drives; the last one is held out")
    p.add_argument("--frames", type=int, default=20, help="frames per drive")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--catalogue", action="store_true", help="write the screen into pretrained.json")
    args = p.parse_args()
    if args.model not in shipped_models():
        raise SystemExit(f"{args.model}: not a shipped model ({', '.join(sorted(shipped_models()))})")
    if len(args.seeds) < 2:
        raise SystemExit("--seeds: at least two drives (the last one is held out)")
    up = Upsampler.load(args.model, screen=False)
    data = [drive_samples(up, seed, args.frames) for seed in tqdm(args.seeds, desc="simulate", unit="drive",
                                                                  disable=None)]
    x, y = (np.concatenate([d[i] for d in data[:-1]]) for i in (0, 1))
    screen = PointScreen(fit(x, y, epochs=args.epochs), args.threshold)
    hx, hy = data[-1]
    kept = screen.p_off(hx) < args.threshold
    print(f"{args.model}: {len(x):,} training points ({y.mean():.1%} off by > {TOLERANCE_M} m); held-out drive "
          f"{args.seeds[-1]}: {len(hx):,} points, {hy.mean():.1%} off; the screen keeps {kept.mean():.1%} of them, "
          f"{hy[kept].mean():.1%} off")
    if args.catalogue:
        file = Path(shipped_models()[args.model]["file"]).stem + "_screen.safetensors"
        screen.save(WEIGHTS_DIR / file)
        cat = json.loads(CATALOGUE.read_text())
        cat["models"][args.model]["screen"] = {
            "file": file, "threshold": args.threshold,
            "trained_on": f"{len(args.seeds) - 1} simulated {simulated_sensor(up.sensor)} drives x {args.frames} "
            f"frames, seeds {', '.join(map(str, args.seeds[:-1]))} (held out: {args.seeds[-1]})",
            "command": "benchmarks/train_screen.py " + shlex.join(sys.argv[1:])}
        write_catalogue(cat)


if __name__ == "__main__":
    main()
