"""``flashsr prepare``: project a folder of scans into range-image ``.npy`` files once (resumable)."""
from __future__ import annotations

import io as _io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flashsr.data.dataset import load_range_image
from flashsr.data.layouts import find_scans, group_of
from flashsr.io import atomic_write, write_text_atomic
from flashsr.sensors import Sensor


@dataclass
class PrepareReport:
    written: list[str] = field(default_factory=list)
    skipped_existing: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def prepared_path(scan: Path, out_dir: Path) -> Path:
    """Where the range image of ``scan`` goes: ``out_dir/<group>/<frame>.npy``."""
    name = scan.name[: -len(".pcd.bin")] if scan.name.endswith(".pcd.bin") else scan.stem
    return out_dir / group_of(scan) / f"{name}.npy"


def prepare(input_dir: "str | Path", out_dir: "str | Path", sensor: Sensor, *, columns: int | None = None,
            progress: bool = True) -> PrepareReport:
    """Project every scan under ``input_dir`` to ``out_dir/<group>/<frame>.npy`` (``(H, W)`` float32 metres).

    Resumable: frames whose output exists are skipped (outputs are written atomically, so an existing file is
    complete). Corrupt scans are skipped and listed in ``out_dir/prepare_report.json``. ``out_dir/prepare.json``
    records the sensor; re-running with another sensor into the same folder is refused.
    """
    input_dir, out_dir = Path(input_dir), Path(out_dir)
    scans = find_scans(input_dir)
    if not scans:
        raise ValueError(f"{input_dir}: no scan files found")
    meta_path = out_dir / "prepare.json"
    meta = {"input": str(input_dir.resolve()), "sensor": sensor.to_dict(), "columns": columns}
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if old.get("sensor") != meta["sensor"] or old.get("columns") != columns:
            raise ValueError(f"{out_dir} was prepared with another sensor/columns; use a new --out folder")
    else:
        write_text_atomic(meta_path, json.dumps(meta, indent=2))
    inputs = {s.resolve() for s in scans}
    report = PrepareReport()
    for scan in tqdm(scans, desc="prepare", unit="scan", disable=not progress):
        target = prepared_path(scan, out_dir)
        if target.resolve() in inputs:
            report.failed[str(scan)] = f"output {target} would overwrite an input"
            continue
        if target.exists():
            report.skipped_existing.append(str(scan))
            continue
        try:
            image = load_range_image(scan, sensor, columns=columns)
        except (ValueError, OSError) as e:
            report.failed[str(scan)] = str(e)
            continue
        buf = _io.BytesIO()
        np.save(buf, image.astype(np.float32))
        with atomic_write(target) as f:
            f.write(buf.getvalue())
        report.written.append(str(target))
    write_text_atomic(out_dir / "prepare_report.json", json.dumps(
        {"written": len(report.written), "skipped_existing": len(report.skipped_existing), "failed": report.failed},
        indent=2))
    return report
