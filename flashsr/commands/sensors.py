"""``flashsr sensors``: list built-in sensors."""
import argparse

from flashsr.sensors import SENSORS


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    for s in SENSORS.values():
        kind = "table" if s.is_table else s.vertical
        print(f"{s.name:15s} {s.beams:4d} x {s.width:<5d} {s.fov_down_deg:+7.2f}..{s.fov_up_deg:+6.2f} deg  "
              f"{kind:7s} row0={s.row0:6s} {s.description}")
    return 0
