"""Floating points at depth edges: the measured effect of each remedy on the shipped residual model, on the 7
real KITTI scans (TULIP protocol), next to the strongest interpolation.

The remedies are switches of the same trained network (the weights do not change): the correction gate
(``residual_gate``), the clamp to the two measured neighbours (``residual_clamp``, and its ``allow_empty``
variant) and the Upsampler's edge filter (drop predicted pixels whose measured neighbours jump by more than a
threshold). Which of them are on by default is decided by this table (``benchmarks/README.md``).

    .venv/bin/python benchmarks/bench_edge_remedies.py [--model flash_small]
"""
from __future__ import annotations

import argparse

from flashsr.data import real_data_root
from flashsr.evaluate import scan_frames, score
from flashsr.infer import Upsampler
from flashsr.metrics import DEFAULT_BINS, aggregate
from flashsr.sensors import get_sensor

REAL = real_data_root()
#: (row name, residual_gate, residual_clamp, edge_filter); None in a column keeps the checkpoint's setting.
VARIANTS = [("as shipped", None, None, None), ("no clamp", None, False, None), ("no gate", 0, None, None),
            ("no gate, no clamp", 0, False, None), ("clamp allow_empty", None, "allow_empty", None),
            ("gate 0.3", 0.3, None, None), ("edge filter 0.5", None, None, 0.5), ("edge filter 1.0", None, None, 1.0)]


def variant(model: str, gate, clamp, edge_filter) -> Upsampler:
    up = Upsampler.load(model)
    if gate is not None:
        up.model.gate = gate or None
    if clamp is not None:
        up.model.clamp, up.model.clamp_empty = bool(clamp), clamp == "allow_empty"
    up.edge_filter = edge_filter
    return up


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="flash_small", help="a shipped residual model or checkpoint")
    args = p.parse_args(argv)
    ups = {name: variant(args.model, *rest) for name, *rest in VARIANTS}
    for name, ef in (("bilinear_skip", None), ("bilinear_skip + edge filter 0.5", 0.5)):
        ups[name] = Upsampler.load("bilinear_skip")
        ups[name].edge_filter = ef
    files = sorted((REAL / "kitti-hdl64").glob("*.bin"))
    surf: dict = {}
    sensor = get_sensor("kitti-tulip")
    scores = score(ups, scan_frames(files, files[0].parent, sensor), sensor, ("tulip",), device="cpu",
                   mc_samples=0, voxel_size=0.1, bins=DEFAULT_BINS, surface=surf)
    print(f"{args.model} on {len(files)} real KITTI scans, tulip protocol\n"
          "| variant | MAE | CD | IoU | F1 | precision | recall | smooth median | mid mean | edge mean |\n"
          "|---|---|---|---|---|---|---|---|---|---|")
    for name in ups:
        a = aggregate(s for m, _, _, s in scores if m == name)["mean"]
        r = surf[name].result()
        cells = [a[k] for k in ("mae", "cd", "iou", "f1", "precision", "recall")] + [
            r["smooth"]["median_abs_m"], r["mid"]["mean_abs_m"], r["edge"]["mean_abs_m"]]
        print(f"| {name} | " + " | ".join(f"{v:.4f}" for v in cells) + " |")


if __name__ == "__main__":
    main()
