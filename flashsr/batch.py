"""Up-sample many scan files: a safe input -> output plan and the batched read / predict / write loop.

Safety rules (checked by :func:`plan_outputs` before anything is written):

- an output never replaces an input (same path, hard link or symlink: compared by device and inode);
- two inputs never map to the same output;
- scans found inside ``outdir`` while walking an input folder that contains it are skipped (outputs of an earlier
  run); an ``outdir`` equal to an input folder is walked normally, so the rules above refuse it.

Resume: outputs are written atomically (complete or absent), so an existing output is a finished one;
:func:`upsample_files` skips it unless ``overwrite`` (which redoes it, never over an input). An interrupted run,
rerun, does only what is left.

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
from flashsr.projection import check_sensor_fit
from flashsr.sensors import get_sensor

Pair = tuple[Path, Path]


def _inode(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def plan_outputs(inputs: Sequence["str | Path"], outdir: "str | Path", suffix: str) -> list[Pair]:
    """``(input, output)`` pairs for scan files and folders ``inputs``, outputs ``outdir/...<suffix>``.

    Raises ``FileNotFoundError`` for a missing input or no scans at all, and ``ValueError`` for an output that
    would replace an input or collide with another output.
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
    return pairs


@dataclass
class BatchReport:
    """Outcome of :func:`upsample_files`: outputs written, finished outputs of an earlier run kept, and
    ``(input, reason)`` for files that failed."""

    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)


def upsample_files(upsampler: Upsampler, pairs: Sequence[Pair], *, batch: int = 4, columns: int | None = None,
                   overwrite: bool = False, on_message: Callable[[str], None] = print,
                   on_progress: Callable[[int], None] | None = None, **upsample_kwargs) -> BatchReport:
    """Read, up-sample (``batch`` frames per forward) and write every pair whose output does not exist yet
    (every pair with ``overwrite``).

    Unreadable or unwritable files, and scans whose points do not fit the sensor (another sensor's scan,
    :func:`flashsr.projection.check_sensor_fit`: the high-res sensor with ``drop_beams``, else its low-res rows),
    are skipped, recorded in the report and announced with ``on_message("skipped ...")``; reader warnings (e.g.
    NaN points dropped) go to ``on_message`` too. ``upsample_kwargs`` go to :meth:`Upsampler.upsample_batch`
    (``sensor``, ``drop_beams``, ``mc_samples``, ``with_std``, ...).
    """
    report = BatchReport(skipped=[dst for _, dst in pairs if not overwrite and dst.exists()])
    pairs = [(src, dst) for src, dst in pairs if overwrite or not dst.exists()]
    sensor = get_sensor(upsample_kwargs.get("sensor") or upsampler.sensor)
    fit = sensor if upsample_kwargs.get("drop_beams") else sensor.low_res(upsampler.factor, upsampler.offset)

    def fail(path: Path, reason: str) -> None:
        report.failed.append((path, reason))
        on_message(f"skipped {reason}")

    for start in range(0, len(pairs), batch):
        chunk, frames = [], []
        for src, dst in pairs[start:start + batch]:
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    points = read_scan(src, columns=columns)
                check_sensor_fit(points, fit, src)
                frames.append(points)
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
