"""``flashsr study STUDY.yaml --out DIR``: train, evaluate and summarise a study (:mod:`flashsr.study`: the file's
format and what is written)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from flashsr import study as studies
from flashsr.commands._errors import check_input, check_out_dir
from flashsr.commands.evaluate import load_upsamplers
from flashsr.data import find_scans
from flashsr.errors import UsageError, WorkError, first_line
from flashsr.evaluate import scan_frames, score
from flashsr.io import write_text_atomic
from flashsr.metrics import DEFAULT_BINS, aggregate
from flashsr.sensors import get_sensor
from flashsr.study import Study, final_val_mae, read_study, summarise, table
from flashsr.train.config import Config, SimulateConfig, load_config
from flashsr.train.loop import RunRefused, TrainingError, simulate_data, train


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", type=Path, help="study YAML (format below; e.g. configs/study_flash_tiny_ablation.yaml)")
    p.add_argument("--out", required=True, type=Path, help="output folder (runs, eval_data/, study.md, study.json)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides applied to every run")
    p.epilog = studies.__doc__.split("\n\n", 1)[1]
    p.formatter_class = argparse.RawDescriptionHelpFormatter


Runs = dict[tuple[str, int], Config]


def run(args: argparse.Namespace) -> int:
    check_out_dir(args.out)
    study, configs, simulate = _read(args)
    _train(configs)
    data = study.data
    if data is None:
        data = args.out / "eval_data"
        if not data.is_dir():
            simulate_data(simulate, data)
    files = find_scans(data)
    checkpoints = {(v, s): str(Path(c.train.out_dir) / "best.safetensors") for (v, s), c in configs.items()}
    means = _evaluate(study, configs, [*checkpoints.values(), *study.compare], data, files)
    per_run = {v: {s: means[checkpoints[(v, s)]] | {"val_mae": final_val_mae(Path(configs[(v, s)].train.out_dir))}
                   for s in study.seeds} for v in study.variants}
    per_run |= {name: {0: means[name]} for name in study.compare}
    summary = summarise(per_run)
    text = table(summary, study.protocol)
    write_text_atomic(args.out / "study.md", f"# Study {args.study.name}\n\nBase config: {study.base}; "
                      f"evaluation data: {data} ({len(files)} frames)\n\n{text}")
    write_text_atomic(args.out / "study.json", json.dumps(
        {"study": str(args.study), "base": str(study.base), "data": str(data), "frames": len(files),
         "protocol": study.protocol, "variants": study.variants, "seeds": study.seeds,
         "runs": {v: {str(s): r for s, r in runs.items()} for v, runs in per_run.items()}, "summary": summary},
        indent=2, default=float))
    print("\n" + text + f"\nwrote {args.out}/study.md, study.json")
    return 0


def _read(args: argparse.Namespace) -> tuple[Study, Runs, SimulateConfig | None]:
    """The study, the config of every (variant, seed) run and the evaluation set's simulation (None for ``data``),
    all checked before any training (:class:`UsageError`)."""
    try:
        study = read_study(args.study, args.overrides)
        configs = {(v, s): load_config(study.base, study.run_overrides(v, s, args.out))
                   for v in study.variants for s in study.seeds}
        simulate = None if study.simulate is None else SimulateConfig(**study.simulate)
    except (ValueError, TypeError) as e:  # ConfigError is a ValueError
        raise UsageError(first_line(e)) from None
    if study.data is not None:  # validate first: an evaluation set without scans is refused before any training
        check_input(study.data, folder=True)
        if not find_scans(study.data):
            raise UsageError(f"{args.study}: data {study.data}: no scan files found")
    return study, configs, simulate


def _train(configs: Runs) -> None:
    """Train every run (a finished run is reused, a killed one resumed)."""
    for (variant, seed), cfg in configs.items():
        out = Path(cfg.train.out_dir)
        print(f"\n== train {variant}, seed {seed} -> {out}", flush=True)
        try:
            train(cfg, resume=(out / "last.safetensors").is_file())
        except TrainingError as e:
            raise WorkError(f"{variant} seed {seed}: {e}") from None
        except RunRefused as e:  # e.g. a batch larger than the training frames: the run did not start
            raise UsageError(f"{variant} seed {seed}: {e}") from None


def _evaluate(study: Study, configs: Runs, models: list[str], data: Path, files: list[Path]
              ) -> dict[str, dict[str, float]]:
    """``{model: mean metrics}`` of every model on the evaluation ``files`` under the study's protocol."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    sensor = get_sensor(next(iter(configs.values())).data.sensor)  # the runs' sensor, for the baselines too
    upsamplers, sensor = load_upsamplers(models, device, sensor)
    print(f"\n== evaluate {len(upsamplers)} models on {len(files)} frames of {data}", flush=True)
    failed: dict[str, str] = {}
    frames = scan_frames(files, data if data.is_dir() else data.parent, sensor)
    scores = score(upsamplers, frames, sensor, (study.protocol,), device=device, mc_samples=0, voxel_size=0.1,
                   bins=DEFAULT_BINS, failed=failed, total=len(frames))
    if failed:
        raise WorkError(f"{len(failed)} of {len(files)} evaluation scan(s) could not be scored (listed above); "
                        "fix or remove them and rerun (the trained runs are reused)")
    return {name: aggregate(m for model, _, _, m in scores if model == name)["mean"] for name in upsamplers}
