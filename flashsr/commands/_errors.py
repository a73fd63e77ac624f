"""Error reporting shared by the data verbs (``project``, ``prepare``, ``split``).

Every verb reports a problem as one line ``error: ...`` on stderr, never a traceback, with the exit code saying
what happened: 2 when the command was refused before it wrote anything (a missing or unusable input, a bad
sensor, an output that exists or is not what the option needs), 1 when the work itself failed (corrupt scans
among many, a failed write).
"""
from __future__ import annotations

import sys
from pathlib import Path

from flashsr.io import SCAN_SUFFIXES, is_scan_file
from flashsr.sensors import SENSORS, Sensor, get_sensor

SCAN_FORMATS = ", ".join(SCAN_SUFFIXES[:1] + (".pcd.bin",) + SCAN_SUFFIXES[1:])


class UsageError(Exception):
    """A refused command (exit 2); nothing was written. The message is the one line to print."""


def first_line(e: BaseException) -> str:
    """The first line of an exception's message (``KeyError`` without its quotes), else its type name."""
    text = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    text = text.strip()
    return text.splitlines()[0] if text else type(e).__name__


def report(message: str, code: int) -> int:
    """Print ``error: message`` (one line) on stderr and return ``code``."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def load_sensor(spec: str) -> Sensor:
    """:func:`flashsr.sensors.get_sensor` with every problem (unknown name, missing or malformed YAML, bad
    values) as a :class:`UsageError` naming the option."""
    path = Path(spec)
    if spec not in SENSORS and path.suffix in (".yaml", ".yml") and not path.is_file():
        raise UsageError(f"--sensor {spec}: no such sensor file")
    try:
        import yaml
    except ImportError:  # pragma: no cover - a dependency of flashsr
        yaml = None
    try:
        sensor = get_sensor(spec)
        sensor.row_elevations_deg()  # a sensor whose numbers cannot be used fails here, not in the middle of work
        return sensor
    except Exception as e:  # noqa: BLE001 - whatever a malformed sensor raises, the sensor is refused
        if yaml is not None and isinstance(e, yaml.YAMLError):
            mark = getattr(e, "problem_mark", None)
            problem = getattr(e, "problem", None) or first_line(e)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            raise UsageError(f"--sensor {spec}: not valid YAML ({problem}{where})") from None
        message = first_line(e).removeprefix(f"{spec}: ")
        if isinstance(e, TypeError):  # e.g. beams: abc, compared with a number in the sensor's checks
            message = f"invalid sensor values ({message})"
        raise UsageError(f"--sensor {spec}: {message}") from None


def check_input(path: Path, *, folder: bool) -> None:
    """Refuse a missing input, and a file that is not a scan (``folder``: a folder is fine too)."""
    if not path.exists():
        raise UsageError(f"{path}: no such file or directory")
    if path.is_dir():
        if not folder:
            raise UsageError(f"{path}: is a folder; give one scan file ({SCAN_FORMATS})")
        return
    if not is_scan_file(path):
        raise UsageError(f"{path}: not a scan file (formats: {SCAN_FORMATS})"
                         + ("; give a folder of scans" if folder else ""))


def check_out_dir(out: Path) -> None:
    """Refuse an ``--out`` folder that exists as a file (or under a file)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"--out {out}: {parent} is not a folder")
            break


def check_columns(columns: int | None) -> None:
    if columns is not None and columns < 3:
        raise UsageError(f"--columns must be >= 3 (x, y, z first), got {columns}")
