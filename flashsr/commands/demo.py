"""``flashsr demo``: the quick-start job, end to end on built-in data (no dataset, no download).

1. simulate a fresh test sequence (HDL-64E beams; a seed the shipped weights never saw in training);
2. evaluate the best shipped model (:func:`flashsr.models.pretrained.default_model`, trained on simulated scans;
   ``flashsr models`` says how) against every interpolation baseline under both protocols;
3. up-sample one scan from 16 to 64 beams, write the point clouds and a comparison figure;
4. where the real KITTI scans are found (``FLASHSR_REAL_DATA``), score the same models on them too.

Each step is the sub-command a user would run (``simulate``, ``evaluate``, ``upsample``, ``figure``); the demo
only chains them.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from flashsr.cli import dispatch
from flashsr.commands._errors import check_at_least, check_out_dir, load_upsampler
from flashsr.data.layouts import find_scans, real_data_root
from flashsr.errors import WorkError
from flashsr.models.interpolate import BASELINES
from flashsr.models.pretrained import default_model


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--model", default=None,
                   help=f"checkpoint or shipped model name (default: the best shipped one, {default_model()})")
    p.add_argument("--frames", type=int, default=8, help="simulated test frames (default 8)")
    p.add_argument("--seed", type=int, default=2026, help="simulation seed (default 2026; training used 0)")


def _step(title: str, argv: list[str]) -> None:
    """Run one verb; its errors propagate (as they would from the verb itself), a failing exit code too."""
    print(f"\n== {title}\n$ flashsr {' '.join(argv)}", flush=True)
    code = dispatch(argv)
    if code:
        raise WorkError(f"demo step '{title}' failed with exit code {code}")


def run(args: argparse.Namespace) -> int:
    out, model = Path(args.out), args.model or default_model()
    check_at_least("--frames", args.frames, 1)
    check_out_dir(out)
    load_upsampler(model)  # validate first, then compute
    sim = out / "sim"
    _step("simulate a test sequence", ["simulate", "--sensor", "hdl64e-kitti", "--frames", str(args.frames),
                                       "--seed", str(args.seed), "--out", str(sim)])
    models = [model, *BASELINES]
    _step("evaluate on simulated scans", ["evaluate", "--model", models[0], "--compare", *models[1:],
                                          "--data", str(sim), "--out", str(out / "eval_sim"), "--overwrite"])
    first = find_scans(sim)[0]
    _step("up-sample one scan (keep every 4th beam, predict the rest)",
          ["upsample", str(first), "-o", str(out / "upsampled"), "--model", model, "--drop-beams", "4",
           "--format", "ply", "--overwrite"])
    figure = out / "figure.png"
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        figure = None
        print("\n(matplotlib not installed: no figure; pip install 'flashsr[viz]')")
    else:
        _step("draw a comparison figure", ["figure", str(first), "--model", model, BASELINES[0], "--out",
                                            str(figure), "--overwrite"])
    real = real_data_root() / "kitti-hdl64"
    if real.is_dir():
        _step("evaluate on real KITTI scans", ["evaluate", "--model", models[0], "--compare", *models[1:],
                                               "--data", str(real), "--out", str(out / "eval_kitti"),
                                               "--overwrite"])
    else:
        print(f"\n(real KITTI scans not found at {real}; set FLASHSR_REAL_DATA to score on them)")
    drawn = f", figure {figure}" if figure else ""
    print(f"\ndemo done: tables in {out}/eval_*/table.md, clouds in {out}/upsampled{drawn}")
    return 0
