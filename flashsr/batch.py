"""Up-sample many scan files: a safe input -> output plan and the batched read / predict / write loop.

Safety rules (checked by :func:`plan_outputs` before anything is written):

- an output never replaces an input (same path, hard link or symlink: compared by device and inode);
- two inputs never map to the same output;
- existing outputs are refused unless ``overwrite`` (and even then never an input);
- scans found inside ``outdir`` while walking an input folder that contains it are skipped (outputs of an earlier
  run); an ``outdir`` equal to an input folder is walked normally, so the rules above refuse it.

Folders are walked with :func:`flashsr.data.layouts.find_scans` (KITTI raw/odometry layouts included) and their
relative structure is mirrored under ``outdir``; a file given directly goes to ``outdir/<name>``.
"""
from __future__ import annotations

import os
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from flashsr.data.layouts import find_scans
from flashsr.infer import Upsampler
from flashsr.io import ScanFileError, output_name, read_scan, write_scan

Pair = tuple[Path, Path]


def _inode(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def plan_outputs(inputs: Sequence["str | Path"], outdir: "str | Path", suffix: str, *,
                 overwrite: bool = False) -> list[Pair]:
    """``(input, output)`` pairs for scan files and folders ``inputs``, outputs ``outdir/...<suffix>``.

    Raises ``FileNotFoundError`` for a missing input or no scans at all, ``ValueError`` for an output that would
    replace an input or collide with another output, and ``FileExistsError`` for existing outputs without
    ``overwrite``.
    """
    outdir = Path(outdir)
    out_root = outdir.resolve()
    pairs: list[Pair] = []
    for item in map(Path, inputs):
        if item.is_dir():
            nested = out_root != item.resolve() and out_root.is_relative_to(item.resolve())
            pairs += [(f, outdir / f.relative_to(item).parent / output_name(f, suffix)) for f in find_scans(item)
                      if not (nested and f.resolve().is_relative_to(out_root))]
        elif item.is_file():
            pairs.append((item, outdir / output_name(item, suffix)))
        else:
            raise FileNotFoundError(f"{item}: no such file or directory")
    if not pairs:
        raise FileNotFoundError(f"no scan files found in {', '.join(map(str, inputs))}")
    inputs_seen = {_inode(src) for src, _ in pairs} - {None}
    clash = [dst for _, dst in pairs if _inode(dst) in inputs_seen]
    if clash:
        raise ValueError(f"{clash[0]}: output would replace an input ({len(clash)} such outputs); "
                         "choose another output folder or format")
    dup = [t for t, n in Counter(dst.resolve() for _, dst in pairs).items() if n > 1]
    if dup:
        raise ValueError(f"{dup[0]}: several inputs would write this output ({len(dup)} such outputs)")
    existing = [dst for _, dst in pairs if dst.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]}: exists ({len(existing)} outputs exist); pass --overwrite to replace")
    return pairs


@dataclass
class BatchReport:
    """Outcome of :func:`upsample_files`: outputs written and ``(input, reason)`` for files that failed."""

    written: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)


def upsample_files(upsampler: Upsampler, pairs: Sequence[Pair], *, batch: int = 4, columns: int | None = None,
                   overwrite: bool = False, on_message: Callable[[str], None] = print,
                   on_progress: Callable[[int], None] | None = None, **upsample_kwargs) -> BatchReport:
    """Read, up-sample (``batch`` frames per forward) and write every pair.

    Unreadable or unwritable files are skipped, recorded in the report and announced with ``on_message("skipped
    ...")``; reader warnings (e.g. NaN points dropped) go to ``on_message`` too. ``upsample_kwargs`` go to
    :meth:`Upsampler.upsample_batch` (``sensor``, ``drop_beams``, ``mc_samples``, ``with_std``, ...).
    """
    report = BatchReport()

    def fail(path: Path, reason: str) -> None:
        report.failed.append((path, reason))
        on_message(f"skipped {reason}")

    for start in range(0, len(pairs), batch):
        chunk, frames = [], []
        for src, dst in pairs[start:start + batch]:
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    frames.append(read_scan(src, columns=columns))
                chunk.append((src, dst))
            except (ScanFileError, OSError) as e:
                fail(src, str(e))
            for w in caught:
                on_message(f"warning: {w.message}")
        outputs = upsampler.upsample_batch(frames, batch=batch, **upsample_kwargs) if frames else []
        for (src, dst), points in zip(chunk, outputs):
            try:
                report.written.append(write_scan(dst, points, overwrite=overwrite))
            except OSError as e:
                fail(src, f"cannot write {dst}: {e}")
        if on_progress:
            on_progress(len(pairs[start:start + batch]))
    return report
