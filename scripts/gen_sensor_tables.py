"""Write flashsr/sensor_tables.json: the per-laser sensors of real Velodyne and Ouster LiDARs.

Sources (no number is typed by hand):

- Velodyne: velodyne_decoder's built-in calibrations (``velodyne_decoder.Calibration.default_calibs``, the tables
  it decodes packets with), through :func:`flashsr.sources.velodyne.sensor_from_calibration`.
- Ouster: sensor metadata JSON (``beam_altitude_angles``, columns per frame, ``lidar_to_sensor_transform``) through
  :func:`flashsr.sources.ouster.sensor_from_ouster_metadata`: the OS1 files beside the captures in
  ``shared/data/real/pcap`` and the OS0/OS2 test metadata of ouster-lidar/ouster-sdk (``tests/pcaps/
  OS-0-128-U1_v2.3.0_1024x10.json`` at 59570cd036b2, ``tests/pcaps/OS-2-128-U1_v2.3.0_1024x10.json`` at
  9017b3fb5336), found in the folders given with ``--metadata-dir``.

Usage: ``python scripts/gen_sensor_tables.py --metadata-dir ../shared/data/real/pcap --metadata-dir DIR``
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import velodyne_decoder as vd

from flashsr.sources.ouster import sensor_from_ouster_metadata
from flashsr.sources.velodyne import MODELS, sensor_from_calibration

OUT = Path(__file__).resolve().parents[1] / "flashsr" / "sensor_tables.json"
VELODYNE_MAX_RANGE_M = 200.0  # velodyne_decoder's default max_range: no decoded point lies farther

# (flashsr name, metadata file, columns (None: the file's), what it is)
OUSTER = (
    ("os1-32-g-1024", "OS-1-32-G_v2.1.1_1024x10.json", None, "Ouster OS1-32 gradient (fw 2.1.1)"),
    ("os1-64-1024", "ouster_example.json", None, "Ouster OS1-64 (legacy metadata of rust-lidar-utils' capture)"),
    ("os1-128-1024", "OS-1-128_v2.3.0_1024x10.json", None, "Ouster OS1-128 (fw 2.3.0)"),
    ("os0-128-512", "OS-0-128-U1_v2.3.0_1024x10.json", 512, "Ouster OS0-128 (fw 2.3.0) in 512-column mode"),
    ("os0-128-1024", "OS-0-128-U1_v2.3.0_1024x10.json", None, "Ouster OS0-128 (fw 2.3.0)"),
    ("os2-128-1024", "OS-2-128-U1_v2.3.0_1024x10.json", None, "Ouster OS2-128 (fw 2.3.0)"),
)


def velodyne_sensors() -> list[dict]:
    calibs = vd.Calibration.default_calibs
    out = []
    for model in MODELS.values():
        if model.sensor is None:
            continue
        s = sensor_from_calibration(calibs[getattr(vd.Model, model.decoder_model)], model.sensor,
                                    max_range=VELODYNE_MAX_RANGE_M,
                                    description=f"Velodyne {model.title}: per-laser elevations and emitter heights "
                                                f"of velodyne_decoder {vd.__version__}'s built-in calibration, "
                                                "row 0 bottom (ring order)")
        out.append(s.to_dict())
    return out


def ouster_sensors(dirs: list[Path]) -> list[dict]:
    out = []
    for name, file, width, what in OUSTER:
        path = next((d / file for d in dirs if (d / file).is_file()), None)
        if path is None:
            raise SystemExit(f"{file}: not found in {', '.join(map(str, dirs))}")
        s = sensor_from_ouster_metadata(path.read_text(), name, width=width,
                                        description=f"{what}: beam_altitude_angles of {file}, destaggered, row 0 top")
        out.append(s.to_dict())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--metadata-dir", type=Path, action="append", required=True,
                        help="folder holding Ouster metadata JSON files (repeatable)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    table = {"generated_by": "scripts/gen_sensor_tables.py", "velodyne_decoder": vd.__version__,
             "sensors": velodyne_sensors() + ouster_sensors(args.metadata_dir)}
    args.out.write_text(json.dumps(table, indent=1) + "\n")
    print(f"wrote {len(table['sensors'])} sensors to {args.out}")


if __name__ == "__main__":
    main()
