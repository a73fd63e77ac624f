"""``flashsr demo``: the quick-start job, end to end on built-in data (no dataset, no download).

1. simulate a fresh test sequence (HDL-64E beams; a seed the shipped weights never saw in training);
2. evaluate FLASH (``flash_tiny`` with the shipped weights, trained on simulated scans by
   ``configs/flash_tiny_sim.yaml``) against the bicubic and nearest baselines under both protocols;
3. up-sample one scan from 16 to 64 beams, write the point clouds and a comparison figure;
4. where the real KITTI scans are found (``FLASHSR_REAL_DATA``), score the same models on them too.

Each step is the sub-command a user would run (``simulate``, ``evaluate``, ``upsample``, ``figure``); the demo
only chains them.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from flashsr.data.layouts import find_scans

WEIGHTS = Path(__file__).resolve().parent / "weights" / "flash_tiny_sim.safetensors"
REAL_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--model", default=str(WEIGHTS), help="checkpoint or registry name (default: shipped flash_tiny)")
    p.add_argument("--frames", type=int, default=8, help="simulated test frames (default 8)")
    p.add_argument("--seed", type=int, default=2026, help="simulation seed (default 2026; training used 0)")


def _step(title: str, argv: list[str]) -> None:
    from flashsr.cli import main

    print(f"\n== {title}\n$ flashsr {' '.join(argv)}", flush=True)
    code = main(argv)
    if code:
        raise SystemExit(f"flashsr demo: step '{title}' failed with exit code {code}")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.model == str(WEIGHTS) and not WEIGHTS.is_file():
        raise SystemExit(f"{WEIGHTS} is missing; reinstall flashsr or pass --model")
    sim = out / "sim"
    _step("simulate a test sequence", ["simulate", "--sensor", "hdl64e-kitti", "--frames", str(args.frames),
                                       "--seed", str(args.seed), "--out", str(sim)])
    models = [args.model, "bicubic", "nearest"]
    _step("evaluate on simulated scans", ["evaluate", "--model", models[0], "--compare", *models[1:],
                                          "--data", str(sim), "--out", str(out / "eval_sim")])
    first = find_scans(sim)[0]
    _step("up-sample one scan (keep every 4th beam, predict the rest)",
          ["upsample", str(first), "-o", str(out / "upsampled"), "--model", args.model, "--drop-beams", "4",
           "--format", "ply", "--overwrite"])
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("\n(matplotlib not installed: no figure; pip install 'flashsr[viz]')")
    else:
        _step("draw a comparison figure", ["figure", str(first), "--model", args.model, "bicubic", "--out",
                                            str(out / "figure.png"), "--overwrite"])
    real = Path(os.environ.get("FLASHSR_REAL_DATA", REAL_DEFAULT)) / "kitti-hdl64"
    if real.is_dir():
        _step("evaluate on real KITTI scans", ["evaluate", "--model", models[0], "--compare", *models[1:],
                                               "--data", str(real), "--out", str(out / "eval_kitti")])
    else:
        print(f"\n(real KITTI scans not found at {real}; set FLASHSR_REAL_DATA to score on them)")
    print(f"\ndemo done: tables in {out}/eval_*/table.md, clouds in {out}/upsampled, figure {out}/figure.png")
    return 0
