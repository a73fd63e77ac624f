"""``flashsr figure SCAN --model M [M ...] --out FIG.png``: a qualitative comparison figure of one high-res scan.

The models see rows ``offset::factor`` of the scan's range image (as ``flashsr evaluate`` does) and are drawn
with the ground truth, their error maps, their MC-dropout std (``--mc-samples``, models with dropout only) and
top-down views of the clouds; each title carries the frame's metrics under ``--protocol`` and the median |error|
by surface class (:mod:`flashsr.surface`, the same under both protocols), the numbers ``flashsr evaluate`` gives
for this frame. Needs matplotlib (``pip install 'flashsr[viz]'``). Every option, the output's format included, is
checked before any model runs.
"""
from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import torch

from flashsr.commands._errors import (UsageError, check_at_least, check_columns, check_device, check_input,
                                      check_out_file, first_line, load_capture, load_sensor)
from flashsr.data.dataset import load_range_image
from flashsr.commands.evaluate import load_upsamplers
from flashsr.evaluate import predict
from flashsr.io import same_file
from flashsr.metrics import PROTOCOLS, evaluate_frame
from flashsr.models.mc_dropout import dropout_layers
from flashsr.projection import downsample
from flashsr.sources import CaptureError, is_capture, rotation_image
from flashsr.surface import format_medians, surface_classes, surface_stats


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan", type=Path, help="a high-res scan (.bin, .pcd.bin, .pcd, .ply, .npy range image) or a "
                                           "sensor capture (.pcap: one rotation, on the capture's own sensor)")
    p.add_argument("--rotation", type=int, default=0, metavar="K",
                   help="capture input: the K-th complete rotation (default 0)")
    p.add_argument("--model", nargs="+", required=True, metavar="MODEL",
                   help="checkpoints (.safetensors, official .pth) or registry names, drawn in this order")
    p.add_argument("--out", required=True, type=Path, help="output figure; format from the suffix (.png, .pdf, .svg)")
    p.add_argument("--sensor", default=None, help="sensor name or YAML (default: the checkpoints', else kitti-tulip)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="valid", help="metrics in the titles (default valid)")
    p.add_argument("--mc-samples", type=int, default=0, metavar="N",
                   help="MC-dropout passes for the models that have dropout (adds their std map; 0: off)")
    p.add_argument("--bev", type=float, default=30.0, metavar="M",
                   help="half-width of the top-down views, metres (0: no top-down views)")
    p.add_argument("--max-range", type=float, default=80.0, help="range of the colour map, metres")
    p.add_argument("--error-max", type=float, default=2.0, help="top of the error colour map, metres")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--columns", type=int, default=None,
                   help="float32 values per point in a raw .bin scan (default 4; 5 for VLP-16/Ouster/nuScenes files)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")


def _check_options(args: argparse.Namespace) -> None:
    """Refuse bad options before any model runs (:class:`UsageError`)."""
    try:
        import matplotlib.figure
    except ImportError:
        raise UsageError("flashsr figure needs matplotlib: pip install 'flashsr[viz]'") from None
    if same_file(args.out, args.scan):
        raise UsageError(f"--out {args.out} is the input scan; refusing to overwrite it")
    check_out_file("--out", args.out, args.overwrite)
    formats = matplotlib.figure.Figure().canvas.get_supported_filetypes()
    if args.out.suffix.lstrip(".").lower() not in formats:
        raise UsageError(f"--out {args.out}: unknown figure format {args.out.suffix or '(none)'!r}; use .png, .pdf, "
                         ".svg (or " + ", ".join(f".{f}" for f in sorted(formats) if f not in ("png", "pdf", "svg"))
                         + ")")
    if not is_capture(args.scan):
        check_input(args.scan, folder=False)
    check_at_least("--rotation", args.rotation, 0)
    check_at_least("--mc-samples", args.mc_samples, 0)
    check_at_least("--bev", args.bev, 0)
    check_at_least("--max-range", args.max_range, 0, strict=True)
    check_at_least("--error-max", args.error_max, 0, strict=True)
    check_columns(args.columns)
    check_device(args.device)


def run(args: argparse.Namespace) -> int:
    _check_options(args)
    from flashsr.viz import Panel, comparison_figure

    rotation = None
    if is_capture(args.scan):  # the capture says its sensor; --sensor only names a Velodyne model it does not say
        capture = load_capture(args.scan, sensor=args.sensor)
        try:
            rotation = next(itertools.islice(capture, args.rotation, None), None)
        except CaptureError as e:  # a packet problem found while decoding
            raise UsageError(first_line(e)) from None
        if rotation is None:
            raise UsageError(f"--rotation {args.rotation}: {args.scan} has {capture.rotations_total} complete "
                             "rotation(s)")
        sensor = capture.sensor
    else:
        sensor = load_sensor(args.sensor) if args.sensor else None
    upsamplers, sensor = load_upsamplers(list(dict.fromkeys(args.model)), args.device, sensor)
    placements = {(u.factor, u.offset) for u in upsamplers.values()}
    if len(placements) > 1:
        raise UsageError(f"the models keep different input rows (factor, offset) {sorted(placements)}")
    try:
        gt = torch.from_numpy(rotation_image(rotation, sensor) if rotation is not None else
                              load_range_image(args.scan, sensor, columns=args.columns, check_fov=True))
    except (ValueError, OSError) as e:  # ScanFileError names the file and the problem
        raise UsageError(first_line(e)) from None
    gt = gt.to(args.device)
    (factor, offset), = placements
    panels = []
    classes = surface_classes(gt, factor, offset)
    for spec, up in upsamplers.items():
        mc = args.mc_samples if args.mc_samples and dropout_layers(up.model) else 0
        raw, std = predict(up, gt, mc)
        m = evaluate_frame(raw, gt, sensor, args.protocol, factor)
        label = f"{Path(spec).parent.name}/{Path(spec).stem}" if Path(spec).is_file() else spec
        metrics = f"MAE {m['mae']:.3f} m, CD {m['cd']:.3f} m², IoU {m['iou']:.3f}, F1 {m['f1']:.3f}"
        surface = f"median |error| {format_medians(surface_stats(raw, gt, factor, offset, classes=classes))}"
        print(f"{label}: {metrics} ({args.protocol} protocol{f', MC({mc})' if mc else ''})")
        print(f"{label} by surface: {surface}")
        low = downsample(gt, factor, offset).cpu().numpy()[None]
        shown = up.finish(low, raw[None], None if std is None else std[None], keep="all")
        panels.append(Panel(f"{label}: {metrics}; {surface}{f'; MC({mc}) mean, LiDAR-SR filter' if mc else ''}",
                            shown.range[0], None if shown.std is None else shown.std[0]))
    comparison_figure(args.out, gt.cpu().numpy(), panels, factor=factor, offset=offset,
                      sensor=sensor if args.bev > 0 else None, bev_m=args.bev, max_range=args.max_range,
                      error_max_m=args.error_max, row0_bottom=sensor.row0 == "bottom",
                      title=f"{args.scan.name} ({sensor.name}, {args.protocol} protocol)",
                      overwrite=args.overwrite)
    print(f"figure: {args.out}")
    return 0

