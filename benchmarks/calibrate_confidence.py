"""Measure the confidence table (:mod:`flashsr.confidence`) of a model on simulated scans of its own sensor.

Each frame: a simulated full-resolution scan (seeds 5000.., never a training seed) of the sensor the model's
training scans were simulated with (the HDL-64E with its real laser table for the ``kitti-*`` projections, else
the model's own sensor), projected onto the model's sensor, rows ``offset::factor`` kept
(:func:`flashsr.infer.low_res_input`), predicted back with the model, and every predicted point compared with the
full scan: the table holds, per bracket kind and agreement with the strongest interpolation, the share of
predicted points within 0.5 m of a true return. With
``--catalogue`` the table of each shipped model is written into ``flashsr/weights/pretrained.json`` (key
``confidence``), so no value there is typed in by hand; a baseline's table is printed (``bilinear_skip``'s is
``flashsr.confidence.DEFAULT_TABLE``).

    .venv/bin/python benchmarks/calibrate_confidence.py tulip_tiny bilinear_skip [--frames 24] [--catalogue]
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys

import numpy as np
from tqdm import tqdm

from flashsr.confidence import calibrate
from flashsr.infer import Upsampler, low_res_input
from flashsr.models.pretrained import CATALOGUE, shipped_models, write_catalogue
from flashsr.projection import project
from flashsr.sensors import Sensor
from flashsr.simulate import simulate_scan


def simulated_sensor(sensor: Sensor) -> str:
    """Name of the sensor whose scans the models of ``sensor`` were trained on: the HDL-64E with its real laser
    table for the ``kitti-*`` projections, else ``sensor`` itself (built-in or from the sensor tables)."""
    return "hdl64e-kitti" if sensor.name.startswith("kitti") else sensor.name


def samples(up: Upsampler, frames: int, seed: int):
    """``(low, prediction, interpolation, truth)`` range images in metres of ``frames`` simulated scans (module
    docstring)."""
    simulated = simulated_sensor(up.sensor)
    for i in tqdm(range(frames), desc=f"calibrate on {up.sensor.name}", unit="scan", disable=None):
        points = simulate_scan(simulated, seed=seed + i).points
        low = low_res_input(points, up.sensor, up.factor, up.offset, drop_beams=up.factor)[1].range
        truth = project(points, up.sensor).range
        yield low, up.predict(low, keep="all").range[0], up.interpolation(low[None])[0], truth


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+", help="shipped model or baseline names")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--seed", type=int, default=5000)
    p.add_argument("--tolerance", type=float, default=0.5, help="a point is right within this many metres")
    p.add_argument("--catalogue", action="store_true", help="write the shipped models' tables into pretrained.json")
    args = p.parse_args()
    cat = json.loads(CATALOGUE.read_text())
    for name in args.models:
        up = Upsampler.load(name)
        table, counts = calibrate(samples(up, args.frames, args.seed), up.factor, up.offset,
                                  tolerance_m=args.tolerance)
        print(f"{name} on {up.sensor.name}: {table}\n  predicted points per kind: {counts}")
        if args.catalogue and name in shipped_models():
            cat["models"][name]["confidence"] = {
                **table.to_dict(), "calibrated_on": f"{args.frames} simulated {up.sensor.name} scans, seeds "
                f"{args.seed}..{args.seed + args.frames - 1}",
                "command": "benchmarks/calibrate_confidence.py " + shlex.join(sys.argv[1:])}
    if args.catalogue:
        write_catalogue(cat)


if __name__ == "__main__":
    main()
