"""``flashsr prepare``: project a folder of scans into range-image ``.npy`` files once (resumable)."""
from __future__ import annotations

import io as _io
import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from flashsr.data.dataset import load_range_image
from flashsr.data.layouts import find_scans, group_of
from flashsr.io import atomic_write, is_scan_file, write_text_atomic
from flashsr.sensors import Sensor

if TYPE_CHECKING:
    from flashsr.sources import Capture


class PrepareRefused(ValueError):
    """:func:`prepare` refused to start (nothing written): no scans, not a scan file, ``out_dir`` unusable or
    prepared with another sensor."""


@dataclass
class PrepareReport:
    written: list[str] = field(default_factory=list)
    skipped_existing: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def _frame_name(scan: Path) -> str:
    return scan.name[: -len(".pcd.bin")] if scan.name.lower().endswith(".pcd.bin") else scan.stem


def prepared_path(scan: Path, out_dir: Path) -> Path:
    """Where the range image of ``scan`` goes when no other scan of its group has its frame name:
    ``out_dir/<group>/<frame>.npy`` (:func:`prepared_paths` gives the names of a whole folder)."""
    return out_dir / group_of(scan) / f"{_frame_name(scan)}.npy"


def prepared_paths(scans: list[Path], out_dir: Path) -> dict[Path, Path]:
    """Output of every scan: ``out_dir/<group>/<frame>.npy``; scans of one group that share a frame name
    (``scan.bin`` and ``scan.pcd.bin``) each keep their whole file name instead (``scan.bin.npy``,
    ``scan.pcd.bin.npy``), so no output is claimed twice and no frame is taken for another one already there."""
    claims = Counter((group_of(s), _frame_name(s)) for s in scans)
    return {s: out_dir / group_of(s) / (f"{_frame_name(s)}.npy" if claims[(group_of(s), _frame_name(s))] == 1
                                        else f"{s.name}.npy") for s in scans}


def prepare(input_dir: "str | Path", out_dir: "str | Path", sensor: Sensor, *, columns: int | None = None,
            progress: bool = True) -> PrepareReport:
    """Project every scan under ``input_dir`` to ``out_dir/<group>/<frame>.npy`` (``(H, W)`` float32 metres).

    Resumable: frames whose output exists are skipped (outputs are written atomically, so an existing file is
    complete). Corrupt scans are skipped and listed in ``out_dir/prepare_report.json``. ``out_dir/prepare.json``
    records the sensor; re-running with another sensor into the same folder is refused.
    """
    input_dir, out_dir = Path(input_dir), Path(out_dir)
    if input_dir.is_file() and not is_scan_file(input_dir):
        raise PrepareRefused(f"{input_dir}: not a scan file; give a folder of scans")
    if out_dir.exists() and not out_dir.is_dir():
        raise PrepareRefused(f"{out_dir}: exists and is not a folder")
    scans = find_scans(input_dir)
    if not scans:
        raise PrepareRefused(f"{input_dir}: no scan files found")
    _claim(out_dir, {"input": str(input_dir.resolve()), "sensor": sensor.to_dict(), "columns": columns})
    inputs = {s.resolve() for s in scans}
    targets = prepared_paths(scans, out_dir)
    claimed: dict[Path, Path] = {}
    report = PrepareReport()
    for scan in tqdm(scans, desc="prepare", unit="scan", disable=not progress):
        target = targets[scan]
        if target.resolve() in inputs:
            report.failed[str(scan)] = f"output {target} would overwrite an input"
            continue
        if target in claimed:  # only for names such as scan.bin next to scan.bin.npy
            report.failed[str(scan)] = f"output {target} is already the output of {claimed[target]}"
            continue
        claimed[target] = scan
        if target.exists():
            report.skipped_existing.append(str(scan))
            continue
        try:
            image = load_range_image(scan, sensor, columns=columns)
        except (ValueError, OSError) as e:
            report.failed[str(scan)] = str(e)
            continue
        _save(target, image)
        report.written.append(str(target))
    return _report(out_dir, report)


def prepare_capture(capture: "Capture", out_dir: "str | Path", *, progress: bool = True) -> PrepareReport:
    """Every complete rotation of a sensor capture to ``out_dir/<capture stem>/<index>.npy``: its range image on
    the capture's own sensor (:func:`flashsr.sources.rotation_image`: its points on the rows of their rings, as
    ``flashsr evaluate`` and ``upsample`` see it). Resumable
    and refused on a folder prepared with another sensor, as :func:`prepare`."""
    from flashsr.io import output_name
    from flashsr.sources import rotation_image

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PrepareRefused(f"{out_dir}: exists and is not a folder")
    _claim(out_dir, {"input": str(capture.path.resolve()), "sensor": capture.sensor.to_dict(), "columns": None})
    group = out_dir / output_name(capture.path, "")
    report = PrepareReport()
    for rot in tqdm(capture, desc="prepare", unit="rotation", disable=not progress):
        target = group / f"{rot.index:06d}.npy"
        if target.exists():
            report.skipped_existing.append(str(target))
            continue
        _save(target, rotation_image(rot))
        report.written.append(str(target))
    return _report(out_dir, report)


def _claim(out_dir: Path, meta: dict) -> None:
    """Record ``meta`` (input, sensor, columns) in ``out_dir/prepare.json``, or refuse a folder prepared with
    another sensor/columns."""
    meta_path = out_dir / "prepare.json"
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise PrepareRefused(f"{meta_path}: not readable ({e}); use a new --out folder") from None
        if not isinstance(old, dict) or old.get("sensor") != meta["sensor"] or old.get("columns") != meta["columns"]:
            raise PrepareRefused(f"{out_dir} was prepared with another sensor/columns; use a new --out folder")
    else:
        write_text_atomic(meta_path, json.dumps(meta, indent=2))


def _save(target: Path, image: np.ndarray) -> None:
    """``image`` as float32 ``.npy`` at ``target``, atomically."""
    buf = _io.BytesIO()
    np.save(buf, image.astype(np.float32))
    with atomic_write(target) as f:
        f.write(buf.getvalue())


def _report(out_dir: Path, report: PrepareReport) -> PrepareReport:
    write_text_atomic(out_dir / "prepare_report.json", json.dumps(
        {"written": len(report.written), "skipped_existing": len(report.skipped_existing), "failed": report.failed},
        indent=2))
    return report
