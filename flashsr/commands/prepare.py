"""``flashsr prepare INPUT_DIR --out DIR [--sensor S]``."""
import argparse

from flashsr.data.prepare import prepare
from flashsr.sensors import DEFAULT_SENSOR, get_sensor


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input_dir", help="folder of scans (KITTI raw/odometry layout or plain)")
    p.add_argument("--out", required=True, help="output folder for <group>/<frame>.npy range images")
    p.add_argument("--sensor", default=DEFAULT_SENSOR, help=f"built-in name or YAML file (default {DEFAULT_SENSOR})")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin files (default 4)")


def run(args: argparse.Namespace) -> int:
    report = prepare(args.input_dir, args.out, get_sensor(args.sensor), columns=args.columns)
    print(f"written {len(report.written)}, already there {len(report.skipped_existing)}, failed {len(report.failed)}")
    for path, why in report.failed.items():
        print(f"  skipped {why}")
    return 1 if report.failed else 0
