"""``flashsr project SCAN --out FILE``: a scan as a range image (.npy metres, or .png picture)."""
import argparse
from pathlib import Path

from flashsr.data.dataset import load_range_image
from flashsr.io import atomic_write, same_file
from flashsr.sensors import DEFAULT_SENSOR, get_sensor


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan", help="scan file (.bin, .pcd.bin, .pcd, .ply, .npy)")
    p.add_argument("--out", required=True, help="output .npy (H x W float32 metres) or .png")
    p.add_argument("--sensor", default=DEFAULT_SENSOR, help=f"built-in name or YAML file (default {DEFAULT_SENSOR})")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin files")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if same_file(out, args.scan):
        raise SystemExit(f"{out}: is the input; refusing to overwrite it")
    sensor = get_sensor(args.sensor)
    image = load_range_image(args.scan, sensor, columns=args.columns)
    if out.suffix == ".png":
        from flashsr.viz import save_range_png

        save_range_png(out, image, row0_bottom=sensor.row0 == "bottom", overwrite=args.overwrite)
    else:
        import numpy as np

        with atomic_write(out, overwrite=args.overwrite) as f:
            np.save(f, image)
    print(f"{out}: {image.shape[0]} x {image.shape[1]}, {(image > 0).mean():.1%} pixels filled")
    return 0
