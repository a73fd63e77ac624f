"""``flashsr study STUDY.yaml --out DIR`` (:mod:`flashsr.commands.study`): train variants of one config over
several seeds, evaluate them all on one data set, and report mean and spread per variant (an ablation in one
command).

A study file (plain YAML, read once here)::

    base: configs/flash_tiny_sim.yaml       # a training config (relative to the study file, else to the cwd)
    variants:                               # name -> dotted overrides of the base config
      flash: {}
      msf_only: {model.kwargs.fa: false}
    seeds: [0, 1, 2]                        # train.seed of each run
    compare: [bicubic]                      # parameter-free baselines scored alongside
    data: /path/to/scans                    # evaluation scans, or:
    simulate: {sensor: hdl64e-kitti, sequences: 4, frames: 8, seed: 2026}
    protocol: tulip                         # tulip | valid
    overrides: [train.epochs=30]            # applied to every run (also from the command line)

Runs go to ``DIR/<variant>_s<seed>/`` (``flashsr train`` folders: a finished run is reused, a killed one resumed),
a simulated evaluation set to ``DIR/eval_data/``, the summary to ``DIR/study.md`` and ``DIR/study.json``: per
variant the mean over seeds of each run's mean metric (its ``best.safetensors`` on every evaluation frame), and
the sample std over seeds (NaN for one seed); ``study.json`` also holds every run's numbers. Each step is the
library function the matching sub-command runs (``train``, ``simulate``, ``evaluate``).
"""
from __future__ import annotations

import json
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from flashsr.metrics import PROTOCOLS
from flashsr.train.config import ConfigError, resolve_config

METRICS = ("mae", "cd", "iou", "f1")


@dataclass
class Study:
    """A parsed study file; see the module docstring for the keys."""

    base: Path
    variants: dict[str, dict[str, Any]]
    seeds: list[int] = field(default_factory=lambda: [0])
    compare: list[str] = field(default_factory=list)
    data: Path | None = None
    simulate: dict[str, Any] | None = None
    protocol: str = "tulip"
    overrides: list[str] = field(default_factory=list)

    def run_overrides(self, variant: str, seed: int, out: Path) -> list[str]:
        """Dotted ``key=value`` overrides of one run (values written as JSON, which YAML reads back)."""
        own = [f"{k}={json.dumps(v)}" for k, v in self.variants[variant].items()]
        return [*self.overrides, *own, f"train.seed={seed}", f"train.out_dir={out / f'{variant}_s{seed}'}"]


def read_study(path: "str | Path", extra_overrides: list[str] = ()) -> Study:
    """Parse and check a study file; errors name the file and the key."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read the study file ({e})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a study file is a mapping (base, variants, seeds, ...)")
    known = {"base", "variants", "seeds", "compare", "data", "simulate", "protocol", "overrides"}
    if set(raw) - known:
        raise ValueError(f"{path}: unknown key(s) {sorted(set(raw) - known)}; accepted: {sorted(known)}")
    if "base" not in raw or not isinstance(raw.get("variants"), dict) or not raw["variants"]:
        raise ValueError(f"{path}: needs 'base' (a training config) and a non-empty 'variants' mapping")
    base = Path(raw["base"])
    if not base.is_absolute() and (path.parent / base).is_file():
        base = path.parent / base
    if not base.is_file():
        try:
            base = resolve_config(base)
        except ConfigError:
            raise ValueError(f"{path}: base config {raw['base']} not found (a file, or a shipped config's "
                             f"name)") from None
    variants = {str(k): dict(v or {}) for k, v in raw["variants"].items()}
    seeds = raw.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise ValueError(f"{path}: seeds must be a non-empty list of integers")
    if ("data" in raw) == ("simulate" in raw):
        raise ValueError(f"{path}: give exactly one of 'data' (evaluation scans) or 'simulate' (a fresh set)")
    if raw.get("protocol", "tulip") not in PROTOCOLS:
        raise ValueError(f"{path}: protocol must be one of {PROTOCOLS}")
    compare = [str(c) for c in raw.get("compare", [])]
    if set(compare) & set(variants):
        raise ValueError(f"{path}: {sorted(set(compare) & set(variants))} is both a variant and a baseline")
    data = Path(raw["data"]) if "data" in raw else None
    return Study(base, variants, seeds, compare, data, raw.get("simulate"), raw.get("protocol", "tulip"),
                 [*raw.get("overrides", []), *extra_overrides])


def final_val_mae(run_dir: Path) -> float | None:
    """The validation MAE (metres) a finished run recorded after its last epoch (``last.safetensors``)."""
    from flashsr.models.factory import read_meta

    return read_meta(run_dir / "last.safetensors").get("val_mae")


def summarise(per_run: dict[str, dict[int, dict[str, float]]]) -> dict[str, dict[str, Any]]:
    """``{variant: {seed: {metric: run mean}}}`` -> ``{variant: {"seeds": n, metric: mean, metric_std: std}}``
    for the :data:`METRICS` and, where every run has it (trained variants), ``val_mae``."""
    out = {}
    for variant, runs in per_run.items():
        row: dict[str, Any] = {"seeds": len(runs)}
        for m in [*METRICS, "val_mae"]:
            values = [r[m] for r in runs.values() if r.get(m) is not None]
            if len(values) < len(runs):
                continue
            row[m] = statistics.fmean(values)
            row[f"{m}_std"] = statistics.stdev(values) if len(values) > 1 else math.nan
        out[variant] = row
    return out


def table(summary: dict[str, dict[str, Any]], protocol: str) -> str:
    """Markdown table: variant, seeds, then ``mean +- std`` per metric."""
    def cell(row: dict[str, Any], m: str) -> str:
        if m not in row:
            return "-"
        std = row[f"{m}_std"]
        return f"{row[m]:.4f}" + ("" if math.isnan(std) else f" ± {std:.4f}")

    lines = [f"Protocol `{protocol}`; mean over seeds ± sample std over seeds (each seed's value is its run's "
             "mean over the evaluation frames; final val MAE: its validation MAE after the last epoch).", "",
             "| variant | seeds | MAE (m) | CD (m²) | IoU | F1 | final val MAE (m) |", "|---|---|---|---|---|---|---|"]
    lines += [f"| `{name}` | {row['seeds']} | " + " | ".join(cell(row, m) for m in [*METRICS, "val_mae"]) + " |"
              for name, row in summary.items()]
    return "\n".join(lines) + "\n"
