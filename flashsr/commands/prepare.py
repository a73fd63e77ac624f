"""``flashsr prepare INPUT_DIR --out DIR [--sensor S]``.

Exit codes: 0 every scan written (or already there); 1 some scans failed (listed on stdout and in
``DIR/prepare_report.json``, the others written) or a write failed; 2 refused before anything was written (missing
input, a file that is not a scan, a folder without scans, a bad sensor, ``--out`` that is a file, a folder prepared
with another sensor). Errors are one line on stderr.
"""
import argparse
import sys
from pathlib import Path

from flashsr.commands._errors import (UsageError, check_columns, check_input, check_out_dir, first_line, load_sensor,
                                      report)
from flashsr.data.prepare import PrepareRefused, prepare
from flashsr.sensors import DEFAULT_SENSOR


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input_dir", help="folder of scans (KITTI raw/odometry layout or plain)")
    p.add_argument("--out", required=True, help="output folder for <group>/<frame>.npy range images")
    p.add_argument("--sensor", default=DEFAULT_SENSOR, help=f"built-in name or YAML file (default {DEFAULT_SENSOR})")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin files (default 4)")


def run(args: argparse.Namespace) -> int:
    try:
        check_input(Path(args.input_dir), folder=True)
        check_out_dir(Path(args.out))
        check_columns(args.columns)
        sensor = load_sensor(args.sensor)
        report_ = prepare(args.input_dir, args.out, sensor, columns=args.columns, progress=sys.stderr.isatty())
    except (UsageError, PrepareRefused) as e:
        return report(str(e), 2)
    except OSError as e:
        return report(f"prepare into {args.out} failed: {first_line(e)}", 1)
    print(f"written {len(report_.written)}, already there {len(report_.skipped_existing)}, "
          f"failed {len(report_.failed)}")
    for path, why in report_.failed.items():
        print(f"  skipped {why}")
    if report_.failed:
        total = len(report_.written) + len(report_.skipped_existing) + len(report_.failed)
        return report(f"{len(report_.failed)} of {total} scan(s) failed; see {Path(args.out) / 'prepare_report.json'}",
                      1)
    return 0
