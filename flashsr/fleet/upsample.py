"""``flashsr upsample ... --ray``: scan files and capture rotations up-sampled by Ray actors (see
:mod:`flashsr.fleet`).

Scan files (local paths or URIs, :mod:`flashsr.fleet.storage`) are planned on the driver with the one-machine
rules (:func:`flashsr.batch.plan_outputs`: never over an input, no two inputs onto one output, finished outputs
kept and skipped unless ``--overwrite``); each chunk of ``--batch`` scans goes through
:func:`flashsr.batch.upsample_files` in an actor. Captures are decoded on the driver, as one machine does (the
packet decoders are fast next to the model; the rotations wait in Ray's object store), and each chunk of
``--batch`` rotations goes through :meth:`flashsr.infer.Upsampler.upsample_batch` and
:func:`flashsr.io.write_scan` in an actor. ROS bags are not distributed (a bag is one output written in order).

Differences from one machine, decided: a failed write does not stop the chunks already running on other actors;
the job ends, then exits 1 naming the first failed output (none is partial). A capture found corrupt while it is
decoded has its rotations before the corruption written, the other captures too, and then exits 1.
"""
from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from flashsr import fleet
from flashsr.batch import BatchReport, CaptureOutputs, WriteError, plan_outputs, upsample_files
from flashsr.checks import check_out_dir, load_sensor
from flashsr.errors import UsageError, WorkError, first_line
from flashsr.fleet import storage
from flashsr.infer import Upsampler
from flashsr.io import write_scan
from flashsr.sensors import Sensor
from flashsr.sources import Capture, CaptureError

#: ``load(args, sensor)``: the verb's model loader (``flashsr.commands.upsample._load``), run once on the driver
#: (its checks refuse before any work) and once in each actor.
Loader = Callable[[argparse.Namespace, "Sensor | None"], Upsampler]


def _fixed(args: argparse.Namespace, upsampler: Upsampler) -> argparse.Namespace:
    """The actors' arguments: the driver's ``--amp`` decision (measured once, so every actor runs alike)."""
    return fleet.worker_args(args, amp="on" if upsampler.amp else "off")


def _actor_model(load: Loader, args: argparse.Namespace, sensor: "Sensor | None") -> Upsampler:
    import torch

    torch.set_num_threads(args.threads)
    return load(args, sensor)


def _plan(args: argparse.Namespace) -> list[tuple["str | Path", "str | Path"]]:
    suffix = f".{args.format}"
    try:
        if any(storage.is_uri(s) for s in [*args.inputs, args.out]):
            return storage.plan_uri_outputs(args.inputs, args.out, suffix)
        check_out_dir(Path(args.out))
        return plan_outputs(args.inputs, args.out, suffix)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(first_line(e)) from None


def _scan_work(load: Loader, args: argparse.Namespace, sensor: "Sensor | None") -> Callable:
    """An actor's work on a chunk of ``(input, output)`` pairs: ``(BatchReport, messages, write error or None)``
    with the pairs' own names (paths or URIs)."""
    upsampler = _actor_model(load, args, sensor)

    def work(pairs: list[tuple["str | Path", "str | Path"]]) -> tuple[BatchReport, list[str], str | None]:
        messages: list[str] = []
        report, error = BatchReport(), None
        with storage.staged(pairs) as (local, upload):
            try:
                report = upsample_files(upsampler, local, batch=args.batch, columns=args.columns,
                                        overwrite=args.overwrite, on_message=messages.append,
                                        drop_beams=args.drop_beams, mc_samples=args.mc_samples,
                                        max_rel_std=args.max_rel_std, with_std=args.write_std)
            except WriteError as e:
                report, error = e.report, str(e)
            sources = {Path(s): src for (s, _), (src, _) in zip(local, pairs)}
            done = BatchReport([upload(p) for p in report.written], [upload(p) for p in report.skipped],
                               [(sources[s], reason) for s, reason in report.failed])
        return done, messages, error

    return work


def upsample_scans(args: argparse.Namespace, load: Loader) -> tuple[list, BatchReport]:
    """Up-sample the scan files of ``args.inputs`` on the cluster; ``(pairs, report)`` as one machine's
    :func:`flashsr.batch.upsample_files` would give them (outputs already there: ``skipped``; written again by a
    retried chunk: ``written``). A failed write ends it as :class:`WorkError` once the job is done."""
    sensor = load_sensor(args.sensor) if args.sensor else None
    pairs = _plan(args)
    upsampler = load(args, sensor)
    report = BatchReport(skipped=[dst for _, dst in pairs if not args.overwrite and storage.exists(dst)])
    todo = [(src, dst) for src, dst in pairs if args.overwrite or not storage.exists(dst)]
    storage.remove_stale([dst for _, dst in todo], tqdm.write)
    chunks = fleet.chunked(todo, args.batch)
    errors: list[str] = []
    with fleet.cluster(args) as ray:
        make = partial(_scan_work, load, _fixed(args, upsampler), sensor)
        for result in fleet.run_chunks(ray, args, chunks, make, sizes=[len(c) for c in chunks], unit="scan",
                                       failures=lambda value: len(value[0].failed)):
            if result.error:
                report.failed += [(src, f"{src}: {result.error}") for src, _ in chunks[result.index]]
                tqdm.write(f"skipped {chunks[result.index][0][0]} and the rest of its chunk: {result.error}")
                continue
            done, messages, error = result.value
            for message in messages:
                tqdm.write(message)
            report.written += done.written + done.skipped  # skipped: finished by an earlier try of this chunk
            report.failed += done.failed
            errors += [error] if error else []
    if errors:
        raise WorkError(f"{errors[0]}; {len(report.written)} of {len(todo)} scan(s) written, the others are not")
    return pairs, report


def _rotation_work(load: Loader, args: argparse.Namespace) -> Callable:
    """An actor's work on a chunk ``(target sensor, [(output path, points (N, C))])``: writes each output,
    returns how many (a write that fails raises, naming the file)."""
    upsampler = _actor_model(load, args, None)

    def work(chunk: tuple[Sensor, list[tuple[str, np.ndarray]]]) -> int:
        target, items = chunk
        dense = upsampler.upsample_batch([points for _, points in items], sensor=target,
                                         drop_beams=args.drop_beams, mc_samples=args.mc_samples,
                                         max_rel_std=args.max_rel_std, with_std=args.write_std, batch=args.batch)
        for (path, _), points in zip(items, dense):
            try:
                write_scan(path, points, overwrite=True, confidence=True)
            except OSError as e:
                raise WorkError(f"{path}: cannot write ({e.strerror or e})") from None
        return len(items)

    return work


def _capture_chunks(capture: Capture, folder: Path, target: Sensor, args: argparse.Namespace
                    ) -> tuple[list, int, str | None]:
    """The chunks of ``capture``'s rotations still to write (``--batch`` each), how many are there already
    (skipped), and the corruption that ended its decoding (None for a whole capture)."""
    outputs = CaptureOutputs(capture, folder, f".{args.format}", args.overwrite, tqdm.write)
    todo, corrupt = [], None
    try:
        for rot, path in outputs.pending():
            todo.append((str(path), rot.points))
    except CaptureError as e:
        corrupt = first_line(e)
    return [(target, chunk) for chunk in fleet.chunked(todo, args.batch)], outputs.skipped, corrupt


def upsample_captures(args: argparse.Namespace, captures: list[tuple[Capture, Path]], targets: list[Sensor],
                      load: Loader, upsampler: Upsampler) -> Callable[..., tuple[int, int]]:
    """Up-sample every capture's rotations on the cluster; returns what ``_upsample_capture`` is for one machine:
    ``(capture, folder, target, args, before) -> (written, skipped)`` for each capture in turn, raising
    :class:`WorkError` for a capture found corrupt or whose outputs could not all be written."""
    planned = [_capture_chunks(c, folder, t, args) for (c, folder), t in zip(captures, targets)]
    chunks = [chunk for plan in planned for chunk in plan[0]]
    owner = [i for i, plan in enumerate(planned) for _ in plan[0]]
    written, errors = [0] * len(captures), [plan[2] for plan in planned]
    with fleet.cluster(args) as ray:
        make = partial(_rotation_work, load, _fixed(args, upsampler))
        for result in fleet.run_chunks(ray, args, chunks, make, sizes=[len(c[1]) for c in chunks],
                                       unit="rotation"):
            i = owner[result.index]
            if result.error:
                errors[i] = errors[i] or result.error
            else:
                written[i] += result.value
    results = {id(c): (written[i], planned[i][1], errors[i]) for i, (c, _) in enumerate(captures)}

    def outcome(capture: Capture, folder: Path, target: Sensor, args: argparse.Namespace,
                before: int) -> tuple[int, int]:
        done, skipped, error = results[id(capture)]
        if error:
            raise WorkError(f"{error}; {done} rotation(s) of {capture.path} were written (and those of the other "
                            "captures)")
        return done, skipped

    return outcome
