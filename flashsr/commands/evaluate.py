"""``flashsr evaluate --model NAME|CKPT [--compare M2 M3 ...] --data DIR --out DIR [--protocol tulip|valid|both]``:
score models on a dataset or a capture (:mod:`flashsr.evaluate` says what is scored and written).

Every argument is checked before any model runs (exit 2); frames that cannot be scored are listed and the others
written (exit 1).
"""
from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Callable, Iterable

import torch

from flashsr import __version__, fleet
from flashsr.commands._errors import (add_threads, check_at_least, check_columns, check_device, check_input,
                                      check_results_dir, load_capture, load_sensor, load_upsampler, model_threads)
from flashsr.data import find_scans
from flashsr.errors import UsageError, WorkError, first_line
from flashsr.evaluate import (RESULT_FILES, SURFACE_THRESHOLDS, Frame, capture_frames, git_commit, scan_frames, score,
                              write_results)
from flashsr.fleet import scoring
from flashsr.infer import Upsampler
from flashsr.metrics import DEFAULT_BINS, PROTOCOLS, RANGE_WINDOW, aggregate, check_bins, undefined_counted
from flashsr.models.interpolate import BASELINES
from flashsr.models.mc_dropout import dropout_layers
from flashsr.sensors import Sensor
from flashsr.sources import is_capture
from flashsr.surface import SurfaceStats


def _bin(text: str) -> tuple[str, tuple[float, float]]:
    try:
        name, lo, hi = text.split(":")
        return name, (float(lo), float(hi))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME:LO:HI (metres), got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="registry name (see `flashsr models`) or checkpoint (.safetensors, official .pth)")
    p.add_argument("--compare", nargs="*", default=None, metavar="MODEL",
                   help=f"more models for the same table (default: {BASELINES[0]}, the strongest "
                        f"interpolation measured on real scans; a bare --compare drops it)")
    p.add_argument("--data", required=True, type=Path,
                   help="folder of scans (KITTI raw/odometry or plain), a scan file, or a sensor capture (.pcap: its "
                        "complete rotations, on the capture's own sensor)")
    p.add_argument("--out", required=True, type=Path, help="output folder for metrics.csv, summary.json, table.md")
    p.add_argument("--sensor", default=None,
                   help="sensor name or YAML (default: the checkpoints' sensor, else kitti-tulip)")
    p.add_argument("--protocol", choices=[*PROTOCOLS, "both"], default="both",
                   help="tulip: SPEC 4 as published (empty pixels at the origin); valid: empty pixels dropped")
    p.add_argument("--mc-samples", type=int, default=0, metavar="N",
                   help="MC-dropout passes (0: off): the mean in metres, with LiDAR-SR's filter (mc_filter: pixels "
                        "with std > 0.03 x mean emptied); needs --model with dropout; learned --compare models "
                        "get it too, parameter-free baselines are scored as they are")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N >= 1 scans (sorted)")
    p.add_argument("--batch", type=int, default=None, metavar="B",
                   help="frames per forward pass (default 4 on CUDA, 1 on the CPU, where batching measured no gain)")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="worker threads that load scans and compute metrics while the models run (default 2; 0: "
                        "all in one thread)")
    p.add_argument("--columns", type=int, default=None,
                   help="float32 values per point in raw .bin scans (default 4; 5 for VLP-16/Ouster/nuScenes files)")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier evaluation in --out")
    p.add_argument("--voxel-size", type=float, default=0.1, help="voxel edge for IoU/P/R/F1, metres")
    p.add_argument("--bins", nargs="+", type=_bin, default=list(DEFAULT_BINS.items()), metavar="NAME:LO:HI",
                   help="range bins [LO, HI) metres (default near:0:30 far:30:60)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                   help="cpu, cuda, cuda:N (metrics run there too)")
    p.add_argument("--edge-filter", type=float, default=None, metavar="JUMP",
                   help="drop predicted pixels between measured rows whose relative range jump exceeds JUMP (e.g. "
                        "0.5), for every model (the floating-point remedy; default off)")
    add_threads(p)
    fleet.add_arguments(p)


def load_upsamplers(models: list[str], device: str, sensor: "Sensor | str | None",
                    edge_filter: float | None = None) -> tuple[dict[str, Upsampler], Sensor]:
    """``{spec: Upsampler}`` for checkpoints / registry names and the one sensor they share (``sensor`` when
    given); :class:`UsageError` naming the model that does not load, or when the checkpoints were trained for
    different sensors and none is given. ``edge_filter``: :class:`Upsampler`'s floating-point remedy, for every
    model."""
    upsamplers = {m: load_upsampler(m, device=device, sensor=sensor) for m in models}
    for u in upsamplers.values():
        try:
            u.edge_filter = edge_filter
        except ValueError as e:
            raise UsageError(f"--edge-filter: {first_line(e)}") from None
    sensors = {u.sensor for u in upsamplers.values()}
    if len(sensors) > 1:
        raise UsageError(f"the models use different sensors ({', '.join(s.name for s in sensors)}); pass --sensor")
    return upsamplers, sensors.pop()


def _models_and_frames(args: argparse.Namespace, models: list[str]
                       ) -> tuple[Callable[[], tuple[dict[str, Upsampler], Sensor]], dict[str, Upsampler], Sensor,
                                  Iterable[Frame], int | None]:
    """How to load the models (for Ray's actors too), the models, their sensor, the frames of ``--data`` and their
    number (None for a capture: its rotations are counted as they are decoded); :class:`UsageError` for data
    without scans."""
    if is_capture(args.data):  # the capture says its sensor; --sensor only names a Velodyne model it does not say
        capture = load_capture(args.data, sensor=args.sensor)
        load = partial(load_upsamplers, models, args.device, capture.sensor, args.edge_filter)
        upsamplers, sensor = load()
        return load, upsamplers, sensor, capture_frames(capture, sensor, args.limit), None
    check_input(args.data, folder=True)
    files = find_scans(args.data)[: args.limit]
    if not files:
        raise UsageError(f"--data {args.data}: no scan files found")
    load = partial(load_upsamplers, models, args.device, load_sensor(args.sensor) if args.sensor else None,
                   args.edge_filter)
    upsamplers, sensor = load()
    frames = scan_frames(files, args.data if args.data.is_dir() else args.data.parent, sensor, args.columns)
    return load, upsamplers, sensor, frames, len(frames)


def run(args: argparse.Namespace) -> int:
    with model_threads(args):
        return _run(args)


def _check_options(args: argparse.Namespace) -> tuple[list[str], int, dict[str, tuple[float, float]]]:
    """The models (``--model`` then ``--compare``, once each), the batch and the bins, every option checked
    (:class:`UsageError`)."""
    compare = list(BASELINES[:1]) if args.compare is None and args.model else args.compare or []
    models = list(dict.fromkeys(([args.model] if args.model else []) + compare))
    if not models:
        raise UsageError("give --model and/or --compare")
    check_at_least("--limit", args.limit, 1)
    check_at_least("--batch", args.batch, 1)
    check_at_least("--workers", args.workers, 0)
    batch = args.batch or (4 if args.device.startswith("cuda") else 1)
    check_at_least("--mc-samples", args.mc_samples, 0)
    check_at_least("--voxel-size", args.voxel_size, 0, strict=True)
    check_columns(args.columns)
    check_device(args.device)
    fleet.check_options(args)
    check_results_dir(args.out, RESULT_FILES, args.overwrite)
    bins = dict(args.bins)
    try:
        check_bins(bins)
    except ValueError as e:
        raise UsageError(f"--bins: {first_line(e)}") from None
    return models, batch, bins


def _run(args: argparse.Namespace) -> int:
    models, batch, bins = _check_options(args)
    load, upsamplers, sensor, frames, total = _models_and_frames(args, models)
    if args.mc_samples and not dropout_layers(upsamplers[models[0]].model):
        raise UsageError(f"--mc-samples {args.mc_samples}: {models[0]} has no dropout layer (MC dropout needs one; "
                         "see docs/models.md, 'MC dropout')")
    protocols = PROTOCOLS if args.protocol == "both" else (args.protocol,)
    surface: dict[str, SurfaceStats] = {}
    failed: dict[str, str] = {}
    options = dict(device=args.device, mc_samples=args.mc_samples, voxel_size=args.voxel_size, bins=bins,
                   batch=batch, workers=args.workers)
    if args.ray:  # the same scoring on a Ray cluster's actors (flashsr.fleet, docs/fleet.md)
        scores = scoring.score(args, load, frames, sensor, protocols, score=score, surface=surface, failed=failed,
                               **options)
    else:
        scores = score(upsamplers, frames, sensor, protocols, surface=surface, failed=failed, total=total, **options)
    n_frames = len({f for _, _, f, _ in scores}) + len(failed)
    if len(failed) == n_frames:
        raise WorkError(f"none of the {n_frames} scan(s) could be scored (listed above); nothing written")
    summary = _summary(args, upsamplers, sensor, protocols, bins, scores, surface, failed)
    table = write_results(args.out, scores, summary)
    print(table + f"\nwrote {args.out}/metrics.csv, summary.json, table.md")
    if failed:
        raise WorkError(f"{len(failed)} of {n_frames} scan(s) could not be scored (listed above); the table holds "
                        f"the other {n_frames - len(failed)}")
    return 0


def _summary(args: argparse.Namespace, upsamplers: dict[str, Upsampler], sensor: Sensor, protocols: tuple[str, ...],
             bins: dict[str, tuple[float, float]], scores: list[tuple[str, str, str, dict[str, float]]],
             surface: dict[str, SurfaceStats], failed: dict[str, str]) -> dict:
    """``summary.json``: the settings, the provenance and each model's aggregate per protocol."""
    models = list(upsamplers)
    with undefined_counted():  # a class without pixels is n/a in table.md
        surface_results = {m: surface[m].result() for m in models}
    return {
        "protocols": list(protocols), "dataset": str(args.data.resolve()), "models": models,
        "commit": git_commit(), "flashsr_version": __version__, "sensor": sensor.to_dict(),
        "factor": {m: u.factor for m, u in upsamplers.items()}, "n_frames": len({f for _, _, f, _ in scores}),
        "failed": failed,
        "voxel_size": args.voxel_size, "bins": bins, "range_window": list(RANGE_WINDOW),
        "mc_samples": args.mc_samples, "edge_filter": args.edge_filter,
        "results": {m: {p: aggregate(s for m2, p2, _, s in scores if (m2, p2) == (m, p)) for p in protocols}
                    for m in models},
        "surface_thresholds": SURFACE_THRESHOLDS,
        "surface": surface_results,
    }
