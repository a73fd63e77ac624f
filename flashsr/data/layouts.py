"""Find scans on disk and tell which drive/sequence each belongs to.

Recognised layouts (anything else is a plain folder, grouped by parent directory):

- KITTI raw: ``<date>/<date>_drive_<nnnn>_sync/velodyne_points/data/<frame>.bin`` -> group ``<date>_drive_<nnnn>_sync``
- KITTI odometry: ``sequences/<NN>/velodyne/<frame>.bin`` -> group ``seq<NN>``
- prepared range images (``flashsr prepare``): ``<group>/<frame>.npy`` -> group ``<group>``
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from flashsr.io import is_scan_file


def real_data_root() -> Path:
    """The folder of the real scans (``kitti-hdl64/``, ``ouster-os1-64/``, ...): ``$FLASHSR_REAL_DATA``, else
    ``shared/data/real`` beside the repository (the project's checkout layout). The one setting that tests,
    benchmarks and the demo read."""
    return Path(os.environ.get("FLASHSR_REAL_DATA", Path(__file__).resolve().parents[3] / "shared" / "data" / "real"))


def walk(root: "str | Path") -> Iterator[tuple[Path, list[str], list[str]]]:
    """``os.walk`` of the folder ``root``, sorted and with hidden entries skipped: ``(folder, subfolder names,
    file names)``, the subfolder list pruned in place by the caller to skip some. Linked folders and files are
    followed (a dataset assembled from several disks) and named by their path under ``root``; each real folder is
    walked once, so a second path to a folder already walked (a link back to an ancestor, i.e. a loop, or two links
    to one folder) adds nothing."""
    walked: set[tuple[int, int]] = set()
    for folder, dirs, files in os.walk(root, followlinks=True):
        st = os.stat(folder)
        if (st.st_dev, st.st_ino) in walked:
            dirs.clear()
            continue
        walked.add((st.st_dev, st.st_ino))
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        yield Path(folder), dirs, sorted(f for f in files if not f.startswith("."))


def find_scans(root: "str | Path") -> list[Path]:
    """All scan files under ``root`` (or ``[root]`` for a file), sorted; hidden files and folders skipped, linked
    ones followed (:func:`walk`), so a linked ``sequences/00`` keeps its group and no frame is found twice. A
    dangling link with a scan file's name is returned, so that reading it names the missing file instead of
    dropping the frame without a word.
    """
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such file or directory")
    found: list[Path] = []
    for folder, _, files in walk(root):
        found += [folder / f for f in files if is_scan_file(f)
                  and (os.path.isfile(folder / f) or not os.path.exists(folder / f))]
    return sorted(found)


def group_of(path: "str | Path") -> str:
    """Drive/sequence id of a scan path (see module docstring); frames of one group must share a split."""
    parts = Path(path).parts
    if len(parts) >= 4 and parts[-2] == "data" and parts[-3] == "velodyne_points":
        return parts[-4]
    if len(parts) >= 4 and parts[-2] == "velodyne" and parts[-4] == "sequences":
        return f"seq{parts[-3]}"
    return parts[-2] if len(parts) >= 2 else "."
