"""Argument checks shared by the verbs: each raises :class:`~flashsr.errors.UsageError` (exit 2, nothing written)
with one line naming the option or file and what to do; ``flashsr.cli.main`` prints it (see :mod:`flashsr.errors`).
Verbs validate every argument with these first, then compute.
"""
from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

from flashsr.errors import UsageError, WorkError, first_line  # noqa: F401 - the verbs import them from here
from flashsr.io import SCAN_SUFFIXES, is_scan_file, same_path
from flashsr.sensors import SENSORS, Sensor, get_sensor

if TYPE_CHECKING:
    from flashsr.infer import Upsampler
    from flashsr.sources import Capture

SCAN_FORMATS = ", ".join(SCAN_SUFFIXES[:1] + (".pcd.bin",) + SCAN_SUFFIXES[1:])


def one_line(message: object) -> str:
    """``message`` with its whitespace (newlines included) collapsed: what ``error: ...`` prints."""
    return " ".join(str(message).split())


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
    _check_parents("--out", out)


def _writable(folder: Path) -> bool:
    """Whether this user can create files in ``folder`` (write and search permission)."""
    return os.access(folder, os.W_OK | os.X_OK)


def _check_parents(option: str, out: Path) -> None:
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
    _check_parents(option, out)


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
    from flashsr.bench import parse_device

    try:
        parse_device(spec)
    except ValueError as e:
        raise UsageError(f"--device {spec}: {e}") from None
    return spec



def load_capture(path: "str | Path", **kwargs) -> "Capture":
    """:func:`flashsr.sources.open_capture` (``sensor=``, ``metadata=``) with a capture that cannot be opened (no
    such file, truncated, not a pcap, no Ouster metadata, a Velodyne model the packets do not say) as a
    :class:`UsageError` naming the file."""
    from flashsr.sources import CaptureError, open_capture

    try:
        return open_capture(path, **kwargs)
    except CaptureError as e:
        raise UsageError(first_line(e)) from None


def load_upsampler(spec: str, **kwargs) -> "Upsampler":
    """:meth:`flashsr.infer.Upsampler.load` with every problem (no such file or model, not a checkpoint, an
    untrained registry model, a sensor the checkpoint was not trained for) as a :class:`UsageError` naming
    ``--model``."""
    from flashsr.infer import Upsampler

    try:
        return Upsampler.load(spec, **kwargs)
    except (ValueError, KeyError, OSError, TypeError) as e:
        raise UsageError(f"--model {spec}: {first_line(e)}") from None


def add_output_policy(p: argparse.ArgumentParser) -> None:
    """``--keep`` and ``--range``: the output policy of :class:`flashsr.infer.Upsampler` (upsample, stream)."""
    from flashsr.infer import KEEP_CONFIDENT

    p.add_argument("--keep", default="confident", metavar="POLICY",
                   help="predicted points emitted: 'confident' (default: confidence >= "
                        f"{KEEP_CONFIDENT}, chosen by the downstream odometry benchmark, within the measured "
                        "vertical field of view), a threshold in [0, 1], or 'all' (every prediction)")
    p.add_argument("--range", nargs=2, type=float, default=None, metavar=("MIN", "MAX"),
                   help="emit predicted points from MIN to MAX metres (default: the model's training window, "
                        "2-80 m for the shipped models, else the sensor's own range, e.g. an Ouster's)")


def apply_output_policy(upsampler: "Upsampler", args: argparse.Namespace) -> None:
    """Set ``--keep`` and ``--range`` on ``upsampler`` (whose setters check them); a value that does not fit is a
    :class:`UsageError`."""
    try:
        upsampler.keep = args.keep
    except ValueError as e:
        raise UsageError(f"--keep {args.keep}: {first_line(e)}") from None
    if args.range is not None:
        try:
            upsampler.valid_range = args.range
        except ValueError as e:
            raise UsageError(f"--range: {first_line(e)}") from None


def add_threads(p: argparse.ArgumentParser, default_help: str = "torch's default: one per core") -> None:
    """``--threads N``: the CPU threads the model's own operations use (``torch.set_num_threads``)."""
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help=f"CPU threads for the model's operations (default: {default_help}; OMP_NUM_THREADS, "
                        "where set, is kept)")


@contextlib.contextmanager
def model_threads(args: argparse.Namespace, default: int | None = None) -> Iterator[int]:
    """Run the block with torch's intra-op threads set from ``--threads`` (else ``default``, unless
    ``OMP_NUM_THREADS`` is set; None: torch's own default), checked >= 1; yields the number in use and restores
    the previous setting after (verbs run in-process too: tests, the demo)."""
    import torch

    check_at_least("--threads", args.threads, 1)
    threads = args.threads or (None if os.environ.get("OMP_NUM_THREADS") else default)
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def add_amp(p: argparse.ArgumentParser) -> None:
    """``--amp [auto|on|off]``: autocast the model (:mod:`flashsr.precision`)."""
    p.add_argument("--amp", nargs="?", const="on", default="auto", choices=["auto", "on", "off"],
                   help="autocast (bfloat16 on CPU, float16 on CUDA): auto (default) measures at load time and "
                        "uses it only where the hardware does it natively, it is faster for this model and it "
                        "predicts within 1 cm of float32; --amp alone: on")


def apply_amp(upsampler: "Upsampler", args: argparse.Namespace) -> str | None:
    """Set ``upsampler.amp`` from ``--amp``; with ``auto`` returns the measured decision's reason when it timed
    anything (None where reduced precision is emulated, so nothing was measured)."""
    if args.amp != "auto":
        upsampler.amp = args.amp == "on"
        return None
    from flashsr.precision import choose_amp

    choice = choose_amp(upsampler)
    return choice.reason if "emulated" not in choice.reason else None
