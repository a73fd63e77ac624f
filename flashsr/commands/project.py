"""``flashsr project SCAN --out FILE``: a scan as a range image (.npy metres, or .png picture).

Exit codes: 0 written; 2 refused, nothing written (missing or unreadable scan, not a scan file, bad sensor, an
output that exists without ``--overwrite``, is the input, is a folder or lies under a file or in a folder this
user cannot write); 1 the write failed. Errors are one line
on stderr (:mod:`flashsr.errors`).
"""
import argparse
from pathlib import Path

from flashsr.commands._errors import (UsageError, WorkError, check_columns, check_input, check_parents, first_line,
                                      load_sensor)
from flashsr.data.dataset import load_range_image
from flashsr.io import atomic_write, same_file
from flashsr.sensors import DEFAULT_SENSOR

OUT_SUFFIXES = (".npy", ".png")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan", help="scan file (.bin, .pcd.bin, .pcd, .ply, .npy)")
    p.add_argument("--out", required=True, help="output .npy (H x W float32 metres) or .png")
    p.add_argument("--sensor", default=DEFAULT_SENSOR, help=f"built-in name or YAML file (default {DEFAULT_SENSOR})")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin files")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file (never the input)")


def run(args: argparse.Namespace) -> int:
    scan, out = Path(args.scan), Path(args.out)
    check_input(scan, folder=False)
    if same_file(out, scan):
        raise UsageError(f"--out {out} is the input scan; refusing to overwrite it")
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give a .npy or .png file name")
    if out.suffix.lower() not in OUT_SUFFIXES:
        raise UsageError(f"--out {out}: unknown output format {out.suffix or '(none)'!r}; use .npy or .png")
    if out.exists() and not args.overwrite:
        raise UsageError(f"{out}: exists; pass --overwrite to replace")
    check_parents("--out", out)
    check_columns(args.columns)
    sensor = load_sensor(args.sensor)
    try:
        image = load_range_image(scan, sensor, columns=args.columns)
    except (ValueError, OSError) as e:  # ScanFileError names the file and the problem
        raise UsageError(first_line(e)) from None
    try:
        if out.suffix.lower() == ".png":
            from flashsr.viz import save_range_png

            save_range_png(out, image, row0_bottom=sensor.row0 == "bottom", overwrite=args.overwrite)
        else:
            import numpy as np

            with atomic_write(out, overwrite=args.overwrite) as f:
                np.save(f, image)
    except OSError as e:
        raise WorkError(f"{out}: cannot write ({e.strerror or first_line(e)})") from None
    print(f"{out}: {image.shape[0]} x {image.shape[1]}, {(image > 0).mean():.1%} pixels filled")
    return 0
