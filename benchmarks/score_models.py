"""Score models on the real KITTI scans and on a fresh simulated test sequence, against every interpolation
baseline: the four headline metrics (TULIP protocol), precision/recall and the per-pixel surface classes.

Every row of the quality ablation in ``benchmarks/README.md`` comes from this script. With ``--catalogue`` the
measured scores of every listed model that is a shipped one are written into ``flashsr/weights/pretrained.json``
(what ``flashsr models`` prints), so no number there is typed in by hand.

    .venv/bin/python benchmarks/score_models.py runs/RUN/best.safetensors [more models] [--edge-filter 0.5]
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
from pathlib import Path

from flashsr.cli import main as flashsr
from flashsr.data import real_data_root
from flashsr.models.interpolate import BASELINES
from flashsr.models.pretrained import CATALOGUE, write_catalogue

REAL = real_data_root()
SIM_TEST = dict(sensor="hdl64e-kitti", frames=16, seed=2026)  # a seed no training set uses
HEAD = ("mae", "cd", "iou", "f1", "precision", "recall")


def simulated_test_set(root: Path) -> Path:
    """The fresh simulated test sequence (simulated once, reused)."""
    if not root.is_dir():
        code = flashsr(["simulate", "--sensor", SIM_TEST["sensor"], "--frames", str(SIM_TEST["frames"]),
                        "--seed", str(SIM_TEST["seed"]), "--out", str(root), "--no-labels"])
        if code:
            raise SystemExit(f"simulation failed ({code})")
    return root


def evaluate(models: list[str], data: Path, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval"
        if flashsr(["evaluate", "--model", models[0], "--compare", *models[1:], "--data", str(data),
                    "--protocol", "tulip", "--out", str(out), *extra]):
            raise SystemExit(f"evaluation on {data} failed")
        return json.loads((out / "summary.json").read_text())


def rows(summary: dict) -> dict[str, dict[str, float]]:
    """``{model: {metric: value}}``: headline metrics, smooth median and edge mean |error|."""
    table = {}
    for model, res in summary["results"].items():
        mean, surf = res["tulip"]["mean"], summary["surface"][model]
        table[model] = {**{k: mean[k] for k in HEAD}, "smooth_median_m": surf["smooth"]["median_abs_m"],
                        "edge_mean_m": surf["edge"]["mean_abs_m"], "mid_mean_m": surf["mid"]["mean_abs_m"]}
    return table


def print_table(title: str, table: dict[str, dict[str, float]]) -> None:
    keys = [*HEAD, "smooth_median_m", "mid_mean_m", "edge_mean_m"]
    print(f"\n{title}\n| model | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys))
    for model, r in table.items():
        print(f"| {Path(model).parent.name + '/' + Path(model).name if '/' in model else model} | "
              + " | ".join(f"{r[k]:.4f}" for k in keys) + " |")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", help="checkpoints or model names")
    p.add_argument("--edge-filter", type=float, default=None)
    p.add_argument("--sim-root", type=Path, default=Path("runs/sim_test_2026"))
    p.add_argument("--no-sim", action="store_true", help="real scans only")
    p.add_argument("--catalogue", action="store_true", help="write the scores of the shipped models listed")
    args = p.parse_args(argv)
    extra = ["--edge-filter", str(args.edge_filter)] if args.edge_filter else []
    models = list(dict.fromkeys([*args.models, *BASELINES]))
    print("$ " + shlex.join([sys.executable, *sys.argv]))
    results = {"real KITTI (7 scans)": rows(evaluate(models, REAL / "kitti-hdl64", extra))}
    if not args.no_sim:
        sim = simulated_test_set(args.sim_root)
        results[f"simulated test ({SIM_TEST['frames']} frames, seed {SIM_TEST['seed']})"] = \
            rows(evaluate(models, sim, extra))
    for title, table in results.items():
        print_table(title, table)
    if args.catalogue:
        cat = json.loads(CATALOGUE.read_text())
        for name in (m for m in args.models if m in cat["models"]):
            cat["models"][name]["scores"] = {title: {k: round(v, 4) for k, v in table[name].items()}
                                             for title, table in results.items()}
            cat["models"][name]["scored_with"] = shlex.join(["benchmarks/score_models.py",
                                                             *(argv or sys.argv[1:])])
            print(f"\nwrote the scores of {name} into {CATALOGUE}")
        write_catalogue(cat)

if __name__ == "__main__":
    main()
