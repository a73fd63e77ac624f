"""Find scans on disk and tell which drive/sequence each belongs to.

Recognised layouts (anything else is a plain folder, grouped by parent directory):

- KITTI raw: ``<date>/<date>_drive_<nnnn>_sync/velodyne_points/data/<frame>.bin`` -> group ``<date>_drive_<nnnn>_sync``
- KITTI odometry: ``sequences/<NN>/velodyne/<frame>.bin`` -> group ``seq<NN>``
- prepared range images (``flashsr prepare``): ``<group>/<frame>.npy`` -> group ``<group>``
"""
from __future__ import annotations

import os
from pathlib import Path

from flashsr.io import is_scan_file



def real_data_root() -> Path:
    """The folder of the real scans (``kitti-hdl64/``, ``ouster-os1-64/``, ...): ``$FLASHSR_REAL_DATA``, else
    ``shared/data/real`` beside the repository (the project's checkout layout). The one setting that tests,
    benchmarks and the demo read."""
    return Path(os.environ.get("FLASHSR_REAL_DATA", Path(__file__).resolve().parents[3] / "shared" / "data" / "real"))


def find_scans(root: "str | Path") -> list[Path]:
    """All scan files under ``root`` (or ``[root]`` for a file), sorted; hidden files and folders skipped."""
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such file or directory")
    found = [p for p in root.rglob("*")
             if p.is_file() and is_scan_file(p) and not any(part.startswith(".") for part in p.relative_to(root).parts)]
    return sorted(found)


def group_of(path: "str | Path") -> str:
    """Drive/sequence id of a scan path (see module docstring); frames of one group must share a split."""
    parts = Path(path).parts
    if len(parts) >= 4 and parts[-2] == "data" and parts[-3] == "velodyne_points":
        return parts[-4]
    if len(parts) >= 4 and parts[-2] == "velodyne" and parts[-4] == "sequences":
        return f"seq{parts[-3]}"
    return parts[-2] if len(parts) >= 2 else "."
