"""Argument and path checks shared by every entry point (the verbs of :mod:`flashsr.commands`, and the ``simulate``
verb that training runs too): each raises :class:`~flashsr.errors.UsageError` (exit 2, nothing written) with one
line naming the option or file and what to do. Entry points validate every argument with these first, then compute.
"""
from __future__ import annotations

import os
from pathlib import Path

from flashsr.errors import UsageError, first_line
from flashsr.hardware import parse_device
from flashsr.io import SCAN_SUFFIXES, is_scan_file, same_path
from flashsr.sensors import SENSORS, Sensor, get_sensor

SCAN_FORMATS = ", ".join(SCAN_SUFFIXES[:1] + (".pcd.bin",) + SCAN_SUFFIXES[1:])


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
    """Refuse an ``--out`` folder that exists as a file or as a folder this user cannot write, or that lies under
    a file or in a folder this user cannot write."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if out.is_dir():
        if not _writable(out):
            raise UsageError(f"--out {out}: is not writable")
        return
    check_parents("--out", out)


def _writable(folder: Path) -> bool:
    """Whether this user can create files in ``folder`` (write and search permission)."""
    return os.access(folder, os.W_OK | os.X_OK)


def check_parents(option: str, out: Path) -> None:
    """Refuse an output whose nearest existing parent is a file, or a folder this user cannot write."""
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option} {out}: {parent} is not a folder")
            if not _writable(parent):
                raise UsageError(f"{option} {out}: {parent} is not writable")
            break


def check_results_dir(out: Path, names: tuple[str, ...], overwrite: bool) -> None:
    """Refuse an ``--out`` folder that is a file, or that holds earlier results (any of ``names``) without
    ``--overwrite``."""
    check_out_dir(out)
    earlier = [name for name in names if (out / name).exists()]
    if earlier and not overwrite:
        raise UsageError(f"--out {out}: holds earlier results ({', '.join(earlier)}); pass --overwrite to replace "
                         "them, or choose another folder")


def check_out_file(option: str, out: Path, overwrite: bool = True) -> None:
    """Refuse an output file that is a folder, lies under a file, or exists without ``overwrite``."""
    if out.is_dir():
        raise UsageError(f"{option} {out}: is a folder; give a file name")
    if out.exists() and not overwrite:
        raise UsageError(f"{option} {out}: exists; pass --overwrite to replace it")
    check_parents(option, out)


def check_not_input(option: str, out: Path, inputs: "dict[str, str | Path | None]") -> None:
    """Refuse an output that is one of ``inputs`` (``{option: path}``, None skipped), also through a link or another
    spelling of its path (:func:`flashsr.io.same_path`); with or without ``--overwrite``, an input is never
    written."""
    for name, path in inputs.items():
        if path is not None and same_path(path, out):
            raise UsageError(f"{option} {out}: is the input {name} {path}; writing it would replace the input, "
                             "choose another output path")


def check_columns(columns: int | None) -> None:
    if columns is not None and columns < 3:
        raise UsageError(f"--columns must be >= 3 (x, y, z first), got {columns}")


def check_at_least(option: str, value: float | None, low: float, *, strict: bool = False) -> None:
    """Refuse ``value`` below ``low`` (``strict``: also equal to it); None passes (an unset option)."""
    if value is not None and (value <= low if strict else value < low):
        raise UsageError(f"{option} must be {'>' if strict else '>='} {low:g}, got {value:g}")


def check_device(spec: str) -> str:
    """``--device``: ``cpu``, ``cuda`` or ``cuda:N`` that exists on this machine (returned as given)."""
    try:
        parse_device(spec)
    except ValueError as e:
        raise UsageError(f"--device {spec}: {e}") from None
    return spec
