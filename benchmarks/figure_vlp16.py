"""Figure of real VLP-16 scans up-sampled by the shipped ``tulip_tiny_vlp16`` model to its virtual 64-beam
sensor (``vlp16-x4``). There is no 64-beam ground truth for a VLP-16, so the figure shows what the model gives:
per scan the 16-row input range image, the model's 64-row output image, and a top-down view of the up-sampled
cloud (``Upsampler.upsample``: measured points, then predicted ones)
(``benchmarks/score_sensors.py`` has the self-consistency numbers).

    .venv/bin/python benchmarks/figure_vlp16.py --out benchmarks/figures/vlp16_upsampled.png
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from flashsr.data import real_data_root  # noqa: E402
from flashsr.infer import Upsampler  # noqa: E402
from flashsr.io import read_scan  # noqa: E402
from flashsr.projection import project  # noqa: E402

SCANS = ("velodyne-vlp16/vlp16_example_frame0.bin", "velodyne-vlp16/vlp16_testfile_frame0.bin")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("benchmarks/figures/vlp16_upsampled.png"))
    p.add_argument("--model", default="tulip_tiny_vlp16")
    args = p.parse_args(argv)
    up = Upsampler.load(args.model)
    low_sensor = up.sensor.low_res(up.factor, up.offset)
    fig, axes = plt.subplots(len(SCANS), 3, figsize=(18, 4.5 * len(SCANS)), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 2.2, 1]})
    for row, name in zip(axes, SCANS):
        points = read_scan(real_data_root() / name, columns=5)
        dense = up.upsample(points)
        low = project(points, low_sensor).range
        high = up.upsample_image(low)  # what the model gives; the cloud is the top-down view
        vmax = float(low.max())
        for ax, img, title in ((row[0], low, f"{Path(name).stem}: input, 16 real lasers"),
                               (row[1], high, f"{args.model}: {up.sensor.beams} rows ({up.sensor.name})")):
            ax.imshow(img[::-1] if up.sensor.row0 == "bottom" else img, aspect="auto", cmap="turbo", vmin=0,
                      vmax=vmax, interpolation="nearest")
            ax.set_title(title)
            ax.set_xlabel("column")
        half = min(30.0, vmax)
        row[2].scatter(dense[len(points):, 0], dense[len(points):, 1], s=0.2, c="tab:orange", label="predicted")
        row[2].scatter(points[:, 0], points[:, 1], s=0.2, c="k", label="measured")
        row[2].set(xlim=(-half, half), ylim=(-half, half), aspect="equal", title="top-down, metres")
        row[2].legend(loc="upper right", markerscale=20)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp{args.out.suffix}")
    fig.savefig(tmp, dpi=80)
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
