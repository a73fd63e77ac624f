"""Score the shipped per-sensor models on real scans of their own sensor, against every interpolation baseline.

- Ouster OS1-128 (32 -> 128 rows) and OS1-64 (16 -> 64 rows): the complete rotations of the real captures in
  ``shared/data/real/pcap`` (the points projected on the rows of their rings: full-resolution ground truth), rows
  ``0::4`` kept and predicted back, ``flashsr evaluate`` with the TULIP protocol (:mod:`score_models`).
- VLP-16 (16 real lasers -> a virtual 64-beam sensor): there is no 64-beam ground truth. The check is one of
  self-consistency: of each real VLP-16 scan keep the 8 lasers ``0::2`` (4 deg apart, twice the spacing the model
  was trained on), up-sample that 8-row image by the model's factor 4 (32 rows, 1 deg apart), and compare its rows
  ``2::4`` (the elevations of the 8 held-out lasers, ``1::2``) with those real lasers: the four headline metrics
  on the 16-row images (factor 2).

With ``--catalogue`` the measured scores are written into ``flashsr/weights/pretrained.json`` (what
``flashsr models`` prints), so no number there is typed in by hand.

    .venv/bin/python benchmarks/score_sensors.py [--catalogue]
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from score_models import HEAD, evaluate  # noqa: E402

from flashsr.data import real_data_root  # noqa: E402
from flashsr.infer import Upsampler  # noqa: E402
from flashsr.io import read_scan  # noqa: E402
from flashsr.metrics import aggregate, evaluate_frame  # noqa: E402
from flashsr.models.interpolate import BASELINES  # noqa: E402
from flashsr.models.pretrained import CATALOGUE, write_catalogue  # noqa: E402
from flashsr.projection import project  # noqa: E402
from flashsr.sensors import get_sensor  # noqa: E402
from flashsr.sources import open_capture, rotation_image  # noqa: E402

REAL = real_data_root()
OUSTER = {  # shipped model -> (its sensor, the real capture of that sensor)
    "tulip_tiny_os1-128": ("os1-128-1024", "pcap/OS-1-128_v2.3.0_1024x10_lb_n3.pcap"),
    "tulip_tiny_os1-64": ("os1-64-1024", "pcap/ouster_example.pcap"),
}
VLP16_MODEL = "tulip_tiny_vlp16"
VLP16_SCANS = ("velodyne-vlp16/vlp16_example_frame0.bin", "velodyne-vlp16/vlp16_testfile_frame0.bin")


def ouster_table(model: str, sensor: str, capture: str) -> tuple[str, dict]:
    """Score ``model`` and the baselines on the complete rotations of ``capture``."""
    rotations = list(open_capture(REAL / capture))
    with tempfile.TemporaryDirectory() as tmp:
        for rot in rotations:
            np.save(Path(tmp) / f"frame{rot.index:03d}.npy", rotation_image(rot))
        summary = evaluate([model, *BASELINES], Path(tmp), ["--sensor", sensor])
    table = {m: {k: res["tulip"]["mean"][k] for k in HEAD} for m, res in summary["results"].items()}
    return f"real {sensor} ({len(rotations)} frame{'s' * (len(rotations) > 1)}, {Path(capture).name})", table


def vlp16_table(model: str) -> tuple[str, dict]:
    """The self-consistency check of the module docstring for ``model`` and the baselines."""
    calib = get_sensor("vlp16-calib")
    images = [project(read_scan(REAL / f, columns=5), calib).range for f in VLP16_SCANS]
    table = {}
    for name in [model, *BASELINES]:
        up = Upsampler.load(name)  # images in, images out: the 8 rows are 4 deg apart, the 32 out 1 deg
        frames = []
        for img in images:
            pred, _ = up.predict_raw(torch.from_numpy(img[0::2][None].copy()))
            full = img.copy()
            full[1::2] = pred[0, 2::4].numpy()
            frames.append(evaluate_frame(full, img, calib, "tulip", factor=2))
        table[name] = {k: aggregate(frames)["mean"][k] for k in HEAD}
    return f"real VLP-16 self-consistency, 8 -> 16 lasers ({len(images)} scans)", table


def print_table(title: str, table: dict) -> None:
    print(f"\n{title}\n| model | " + " | ".join(HEAD) + " |\n|---|" + "---|" * len(HEAD))
    for model, r in table.items():
        print(f"| {model} | " + " | ".join(f"{r[k]:.4f}" for k in HEAD) + " |")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--catalogue", action="store_true", help="write the scores into flashsr/weights/pretrained.json")
    args = p.parse_args(argv)
    print("$ " + shlex.join([sys.executable, *sys.argv]))
    results = {model: ouster_table(model, *spec) for model, spec in OUSTER.items()}
    results[VLP16_MODEL] = vlp16_table(VLP16_MODEL)
    for title, table in results.values():
        print_table(title, table)
    if args.catalogue:
        cat = json.loads(CATALOGUE.read_text())
        for model, (title, table) in results.items():
            cat["models"][model]["scores"] = {title: {k: round(v, 4) for k, v in table[model].items()}}
            cat["models"][model]["baselines"] = {title: {b: {k: round(v, 4) for k, v in table[b].items()}
                                                         for b in BASELINES}}
            cat["models"][model]["scored_with"] = shlex.join(["benchmarks/score_sensors.py", *(argv or sys.argv[1:])])
        write_catalogue(cat)
        print(f"\nwrote the scores of {', '.join(results)} into {CATALOGUE}")


if __name__ == "__main__":
    main()
