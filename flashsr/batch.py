"""Up-sample many scan files: a safe input -> output plan and the batched read / predict / write loop.

Safety rules (checked by :func:`plan_outputs` before anything is written):

- an output never replaces an input (same path, hard link or symlink: compared by device and inode);
- two inputs never map to the same output;
- scans found inside ``outdir`` while walking an input folder that contains it are skipped (outputs of an earlier
  run); an ``outdir`` equal to an input folder is walked normally, so the rules above refuse it.

Resume: outputs are written atomically (complete or absent), so an existing output is a finished one;
:func:`upsample_files` skips it unless ``overwrite`` (which redoes it, never over an input). An interrupted run,
rerun, does only what is left, and first removes the temporary files that a killed write (SIGKILL) left beside
the outputs it is about to write (:func:`flashsr.io.stale_temps`: the atomic writer's own names only).

Folders are walked with :func:`flashsr.data.layouts.find_scans` (KITTI raw/odometry layouts included) and their
relative structure is mirrored under ``outdir``; a file given directly goes to ``outdir/<name>``.
"""
from __future__ import annotations

import os
import re
from collections import Counter, deque
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from pathlib import Path
from functools import partial
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from flashsr.data.layouts import find_scans, walk
from flashsr.infer import Upsampler, check_scan, low_res_input, merge_points
from flashsr.errors import WorkError
from flashsr.io import ScanFileError, is_scan_file, output_name, read_scan, remove_stale_temps, write_scan
from flashsr.parallel import lookahead, prefetch, worker_pool
from flashsr.projection import RangeImage
from flashsr.sensors import Sensor
from flashsr.sources import Capture, Rotation, is_bag, is_capture, rotation_name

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


class WriteError(WorkError):
    """An output that could not be written (disk full, a read-only or vanished folder): the run stopped there,
    since every later write would fail the same way after the model ran for it. ``report``: what was done."""

    def __init__(self, path: Path, error: OSError, report: "BatchReport") -> None:
        super().__init__(f"{path}: cannot write ({error.strerror or error})")
        self.path, self.error, self.report = path, error, report


def find_inputs(folder: "str | Path", outdir: "str | Path") -> dict[str, list[Path]]:
    """The inputs under ``folder``, sorted, by kind: ``"scans"`` (scan files), ``"capture"`` (``.pcap``),
    ``"bag"`` (``.bag`` files and ROS 2 bag folders, not entered: their files are the bag's). Linked folders are
    followed, as for scans (:func:`flashsr.data.layouts.walk`); hidden entries and an ``outdir`` inside ``folder``
    (outputs of an earlier run) are skipped; other files (a capture's metadata JSON, a README) are not inputs."""
    found: dict[str, list[Path]] = {"scans": [], "capture": [], "bag": []}
    out_root = Path(outdir).resolve()
    for here, dirs, files in walk(folder):
        dirs[:] = [d for d in dirs if (here / d).resolve() != out_root]
        found["bag"] += [here / d for d in dirs if is_bag(here / d)]
        dirs[:] = [d for d in dirs if not is_bag(here / d)]
        for path in (here / f for f in files):
            kind = "bag" if path.suffix == ".bag" else "capture" if is_capture(path) else "scans"
            if kind != "scans" or is_scan_file(path):
                found[kind].append(path)
    return {kind: sorted(paths) for kind, paths in found.items()}


@dataclass
class BatchReport:
    """Outcome of :func:`upsample_files`: outputs written, finished outputs of an earlier run kept,
    ``(input, reason)`` for files refused on reading (unreadable, or not a scan of the run: nothing was computed
    for them)."""

    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def refused(self) -> bool:
        """Whether every failure was a scan refused on reading and nothing was written: a run that did no work."""
        return bool(self.failed) and not self.written


def _read(src: Path, *, columns: int | None, sensor: Sensor, drop_beams: int | None, factor: int,
          offset: int) -> tuple[np.ndarray, RangeImage, list[str]]:
    """One input, ready for the model: its low-res points ``(N, C)``, their projection (``(h, W)`` range image in
    metres and point index, :func:`~flashsr.infer.low_res_input`) and the reader's notes (points dropped; run in a
    worker thread with ``workers > 0``)."""
    notes: list[str] = []
    points = read_scan(src, columns=columns, notes=notes)
    check_scan(points, sensor, factor, offset, drop_beams, src)
    return *low_res_input(points, sensor, factor, offset, drop_beams), notes


def _write(dst: Path, points: np.ndarray, range_m: np.ndarray, confidence: np.ndarray, std: np.ndarray | None,
           index: np.ndarray | None, *, sensor: Sensor, factor: int, offset: int, overwrite: bool) -> Path:
    """Merge one prediction with its input points (``index``: placed at their measured azimuths,
    :func:`~flashsr.infer.merge_points`) and write it atomically (run in a worker with ``workers > 0``)."""
    return write_scan(dst, merge_points(points, range_m, confidence, std, sensor, factor, offset, index=index),
                      overwrite=overwrite, confidence=True)


def upsample_files(upsampler: Upsampler, pairs: Sequence[Pair], *, batch: int = 4, columns: int | None = None,
                   overwrite: bool = False, sensor: "Sensor | str | dict | None" = None,
                   drop_beams: int | None = None, mc_samples: int = 0, max_rel_std: float = 0.03,
                   with_std: bool = False, workers: int = 0, on_message: Callable[[str], None] = print,
                   on_progress: Callable[[int], None] | None = None) -> BatchReport:
    """Read, up-sample (``batch`` frames per forward) and write every pair whose output does not exist yet
    (every pair with ``overwrite``); the outputs are those of :meth:`Upsampler.upsample_batch` with the same
    ``sensor``, ``drop_beams``, ``mc_samples``, ``max_rel_std`` and ``with_std``.

    With ``workers > 0`` (:mod:`flashsr.parallel`) reading, projecting, merging and writing run in that many
    worker threads while the model runs. Unreadable files, and scans whose points do not fit
    the run (another sensor's scan, or a high-res scan without ``drop_beams``: :func:`flashsr.infer.check_scan`),
    are skipped, recorded in the report and announced with
    ``on_message("skipped ...")``; reader warnings (e.g. NaN points dropped) go to ``on_message`` too. A write
    that fails stops the run there: :class:`WriteError` (outputs written before it are kept, none is partial).
    ``on_progress(n)`` is called as inputs are done.
    """
    sensor = upsampler.checked_sensor(sensor, drop_beams=drop_beams, mc_samples=mc_samples, with_std=with_std)
    report = BatchReport(skipped=[dst for _, dst in pairs if not overwrite and dst.exists()])
    pairs = [(src, dst) for src, dst in pairs if overwrite or not dst.exists()]
    remove_stale_temps((dst for _, dst in pairs), on_message)
    geometry = dict(sensor=sensor, factor=upsampler.factor, offset=upsampler.offset)
    progress = on_progress or (lambda n: None)
    with worker_pool(workers) as pool:
        ahead = lookahead(pool, workers)
        batches = _Batches(upsampler, dict(mc_samples=mc_samples, max_rel_std=max_rel_std, sensor=sensor), with_std,
                           partial(_write, overwrite=overwrite, **geometry), pool, batch, ahead, report, progress)
        read = partial(_read, columns=columns, drop_beams=drop_beams, **geometry)
        for (src, dst), (_, future) in zip(pairs, prefetch(pool, read, [src for src, _ in pairs], ahead)):
            try:
                points, image, messages = future.result()
            except (ScanFileError, OSError) as e:
                report.failed.append((src, str(e)))
                on_message(f"skipped {e}")
                progress(1)
                continue
            for message in messages:
                on_message(f"warning: {message}")
            batches.add(dst, points, image)
        batches.finish()
    return report


@dataclass
class _Batches:
    """The inputs of :func:`upsample_files` between reading and writing: the ``chunk`` of read inputs waiting for
    their forward pass (``batch`` at a time: :meth:`Upsampler.predict` with ``predict``'s arguments, the std kept
    with ``with_std``), then the ``write`` of each output in flight in ``pool`` (``writes``, up to ``ahead`` left
    there after a chunk), collected in order into ``report``, each counted by ``progress(1)``."""

    upsampler: Upsampler
    predict: dict[str, Any]  # mc_samples, max_rel_std, sensor
    with_std: bool
    write: Callable[..., Path]  # _write with the geometry and overwrite
    pool: Executor
    batch: int
    ahead: int
    report: BatchReport
    progress: Callable[[int], None]
    chunk: list[tuple[Path, np.ndarray, RangeImage]] = field(default_factory=list)
    writes: deque[tuple[Path, Future]] = field(default_factory=deque)

    def add(self, dst: Path, points: np.ndarray, image: RangeImage) -> None:
        """Queue an input, its points ``(N, C)`` and their low-res projection (:func:`~flashsr.infer.low_res_input`),
        for output ``dst``; the chunk runs when full."""
        self.chunk.append((dst, points, image))
        if len(self.chunk) == self.batch:
            self.run()

    def run(self) -> None:
        """Up-sample the chunk in one forward pass and submit its writes; collect the writes beyond ``ahead``."""
        pred = self.upsampler.predict(np.stack([image.range for *_, image in self.chunk]), **self.predict)
        measured = self.upsampler.placement_of() == "measured"
        for i, (dst, points, image) in enumerate(self.chunk):
            std = pred.std[i] if self.with_std else None
            written = self.pool.submit(self.write, dst, points, pred.range[i], pred.confidence[i], std,
                                       image.index if measured else None)
            self.writes.append((dst, written))
        self.chunk.clear()
        self.collect(self.ahead)

    def finish(self) -> None:
        """Run the last, incomplete chunk and wait for every write."""
        if self.chunk:
            self.run()
        self.collect(0)

    def collect(self, keep: int) -> None:
        """Record finished writes in order until ``keep`` are left in flight; :class:`WriteError` for one that
        failed (the outputs written before it are kept)."""
        while len(self.writes) > keep:
            dst, future = self.writes.popleft()
            try:
                self.report.written.append(future.result())
            except OSError as e:
                raise WriteError(dst, e, self.report) from None
            self.progress(1)


@dataclass
class CaptureOutputs:
    """Where the rotations of ``capture`` go: ``folder/<capture stem>_r<index><suffix>`` (``suffix`` e.g.
    ``".bin"``). Made once per run: the temporary files a killed earlier run left for them are removed then.
    :meth:`pending` yields the rotations still to write; those already written are counted in ``skipped`` and kept
    (all are redone with ``overwrite``)."""

    capture: Capture
    folder: Path
    suffix: str
    overwrite: bool = False
    on_message: Callable[[str], None] = print
    skipped: int = 0

    def __post_init__(self) -> None:
        stem = output_name(self.capture.path, "")
        remove_stale_temps([self.folder / f"{stem}{self.suffix}"], self.on_message,
                           re.compile(re.escape(stem) + r"_r\d{6}" + re.escape(self.suffix)))

    def pending(self) -> Iterator[tuple[Rotation, Path]]:
        """``(rotation, output path)`` of each rotation to write, in capture order (a pass decodes the capture;
        its :class:`~flashsr.sources.CaptureError` is raised here after the rotations before it)."""
        for rot in self.capture:
            path = self.folder / f"{rotation_name(self.capture.path, rot)}{self.suffix}"
            if path.exists() and not self.overwrite:
                self.skipped += 1
                continue
            yield rot, path
