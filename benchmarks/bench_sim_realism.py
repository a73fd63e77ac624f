"""Sim-to-real statistics: simulated HDL-64E scans against the real KITTI scans, in the TULIP 64x1024 image.

For each variant (a config preset plus ``KEY=VALUE`` overrides, as ``flashsr simulate --preset P --set ...``)
``--sequences`` street scenes are simulated (seeds 0..n-1) and frames ``--frames`` of each are scored with
:mod:`flashsr.simulate.realism` (see its docstring for every statistic). The real column gives the mean and the
min-max of the real scans (their ``row_l1`` / ``ego_l1`` leave one place out - five of the seven scans are
consecutive frames of one drive - : the real spread between streets); each variant's
column its mean and, in brackets, ``|mean - real mean| / real spread`` (spread: the real std, at least 5 % of the
real mean; for ``row_l1`` / ``ego_l1`` the excess over the real leave-one-out value). Lower is closer to real.

    .venv/bin/python benchmarks/bench_sim_realism.py                      # old (legacy) vs new (defaults)
    .venv/bin/python benchmarks/bench_sim_realism.py --variant new \\
        --variant no_ego=default:ego_body=[] --variant flat=default:road_crown_m=[0,0]
    .venv/bin/python benchmarks/bench_sim_realism.py --json /tmp/realism.json

A variant is ``NAME`` (``old`` = legacy preset, ``new`` = defaults) or ``NAME=PRESET[:KEY=VALUE[:KEY=VALUE...]]``.
Real scans come from ``FLASHSR_REAL_DATA`` (default ``../shared/data/real``), ``kitti-hdl64/*.bin``.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from flashsr.data import real_data_root
from flashsr.simulate import Simulator, generate_scene, realism
from flashsr.simulate.cli import _configs



def parse_variant(text: str) -> tuple[str, str, list[str]]:
    """``NAME`` or ``NAME=PRESET[:KEY=VALUE...]`` -> ``(name, preset, overrides)``."""
    name, sep, rest = text.partition("=")
    if not sep:
        presets = {"old": "legacy", "legacy": "legacy", "new": "default", "default": "default"}
        if name not in presets:
            raise SystemExit(f"variant {text!r}: give NAME=PRESET[:KEY=VALUE...] (known names: old, new)")
        return name, presets[name], []
    preset, *overrides = rest.split(":")
    return name, preset, overrides


def simulate(preset: str, overrides: list[str], sequences: int, frames: list[int]) -> tuple[list, float]:
    """Scans of one variant and the median cast time per scan (seconds)."""
    scene_cfg, noise_cfg = _configs(overrides, preset)
    scans, times = [], []
    for seed in range(sequences):
        sim = Simulator("hdl64e-kitti", generate_scene(scene_cfg, seed, frames=max(frames) + 1), noise_cfg,
                        seed=seed)
        for frame in frames:
            start = time.perf_counter()
            scans.append(sim.scan(frame).points)
            times.append(time.perf_counter() - start)
    return scans, float(np.median(times))


def table(stats: dict, names: list[str]) -> str:
    real = stats["real"]
    lines = [f"| statistic | real mean [min-max] | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]
    dist = {n: realism.distance(stats[n], real) for n in names}
    for k in realism.NAMES:
        r = real[k]
        fmt = (lambda v: f"{v:,.0f}") if k == "points" else (lambda v: f"{v:.3f}")
        cells = [f"{fmt(np.mean(stats[n][k]))} ({dist[n][k]:.1f})" for n in names]
        lines.append(f"| {k} | {fmt(np.mean(r))} [{fmt(np.min(r))}-{fmt(np.max(r))}] | " + " | ".join(cells) + " |")
    total = [f"{np.mean(list(dist[n].values())):.2f}" for n in names]
    lines.append("| mean distance | 0 | " + " | ".join(total) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", action="append", default=None, help="NAME or NAME=PRESET[:KEY=VALUE...]")
    p.add_argument("--sequences", type=int, default=8, help="street scenes per variant (seeds 0..n-1)")
    p.add_argument("--frames", type=int, nargs="+", default=[0, 15], help="frames scored in each scene")
    p.add_argument("--real", default=None, help="folder with the real KITTI .bin scans")
    p.add_argument("--json", default=None, help="also write every per-scan value here")
    args = p.parse_args(argv)
    root = Path(args.real) if args.real else real_data_root()
    files = sorted((root / "kitti-hdl64").glob("*.bin")) if not args.real else sorted(root.glob("*.bin"))
    if not files:
        print(f"no real KITTI scans found under {root}", file=sys.stderr)
        return 2
    real = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
    variants = [parse_variant(v) for v in (args.variant or ["old", "new"])]
    sims, timing = {}, {}
    for name, preset, overrides in variants:
        sims[name], timing[name] = simulate(preset, overrides, args.sequences, args.frames)
    stats = realism.compare(real, sims, [realism.place_of(f.name) for f in files])
    names = [v[0] for v in variants]
    print(f"{len(real)} real KITTI scans vs {args.sequences} x {len(args.frames)} simulated scans per variant "
          f"(hdl64e-kitti, scored in the kitti-tulip image)")
    for name, preset, overrides in variants:
        print(f"  {name}: preset {preset}" + (f", {' '.join(overrides)}" if overrides else "")
              + f"; cast {1e3 * timing[name]:.0f} ms/scan (median, this machine)")
    print(table(stats, names))
    if args.json:
        Path(args.json).write_text(json.dumps({n: {k: v.tolist() for k, v in d.items()} for n, d in stats.items()},
                                              indent=1))
    rerun = shlex.join(argv if argv is not None else sys.argv[1:])
    print(f"rerun: .venv/bin/python benchmarks/bench_sim_realism.py {rerun}".rstrip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
