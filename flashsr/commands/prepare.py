"""``flashsr prepare INPUT_DIR --out DIR [--sensor S]``.

Exit codes: 0 every scan written (or already there); 1 some scans failed (listed on stdout and in
``DIR/prepare_report.json``, the others written) or a write failed; 2 refused before anything was written (missing
input, a file that is not a scan, a folder without scans, a bad sensor, ``--out`` that is a file, a folder prepared
with another sensor). Errors are one line on stderr.
"""
import argparse
import sys
from pathlib import Path

from flashsr.commands._errors import (UsageError, WorkError, check_columns, check_input, check_out_dir, first_line,
                                      load_capture, load_sensor)
from flashsr.data.prepare import PrepareRefused, prepare, prepare_capture
from flashsr.sources import CaptureError, is_capture
from flashsr.sensors import DEFAULT_SENSOR


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input_dir", help="folder of scans (KITTI raw/odometry layout or plain), or a sensor capture "
                                     "(.pcap: its complete rotations on the capture's own sensor)")
    p.add_argument("--out", required=True, help="output folder for <group>/<frame>.npy range images")
    p.add_argument("--sensor", default=None,
                   help=f"built-in name or YAML file (default {DEFAULT_SENSOR}); for a capture, the Velodyne model "
                        "where its packets do not say it")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin files (default 4)")


def run(args: argparse.Namespace) -> int:
    capture = is_capture(args.input_dir)
    if not capture:
        check_input(Path(args.input_dir), folder=True)
    check_out_dir(Path(args.out))
    check_columns(args.columns)
    try:
        if capture:  # the capture says its sensor; --sensor only names a Velodyne model it does not say
            result = prepare_capture(load_capture(args.input_dir, sensor=args.sensor), args.out,
                                     progress=sys.stderr.isatty())
        else:
            result = prepare(args.input_dir, args.out, load_sensor(args.sensor or DEFAULT_SENSOR),
                             columns=args.columns, progress=sys.stderr.isatty())
    except (PrepareRefused, CaptureError) as e:  # CaptureError: a packet problem found while decoding
        raise UsageError(str(e)) from None
    except OSError as e:
        raise WorkError(f"prepare into {args.out} failed: {first_line(e)}") from None
    print(f"written {len(result.written)}, already there {len(result.skipped_existing)}, "
          f"failed {len(result.failed)}")
    for path, why in result.failed.items():
        print(f"  skipped {why}")
    if result.failed:
        total = len(result.written) + len(result.skipped_existing) + len(result.failed)
        raise WorkError(f"{len(result.failed)} of {total} scan(s) failed; see {Path(args.out) / 'prepare_report.json'}")
    return 0
