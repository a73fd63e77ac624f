"""``flashsr upsample INPUT... -o OUTDIR --model CKPT|NAME``: up-sample scan files or folders, sensor captures
(Velodyne/Ouster ``.pcap``: one output per complete rotation, partial ones dropped and counted) or a ROS bag (a
new bag with every message copied and the up-sampled clouds added on their own topic).

Exit codes: 0 all written, 1 some inputs failed (listed on stdout, the rest processed) or a write failed, 2
refused before writing anything (an output would replace an input, bad options, a model or ``--drop-beams`` that
does not fit, or every scan to do refused on reading: unreadable or not a scan of the run), 130 interrupted. Outputs are written atomically, so a rerun resumes: finished outputs are kept and skipped
(``--overwrite`` redoes them, never over an input).
"""
import argparse
from pathlib import Path

import numpy as np

from tqdm import tqdm

from flashsr.batch import BatchReport, plan_outputs, upsample_files
from flashsr.commands._errors import (UsageError, WorkError, add_output_policy, apply_output_policy, check_at_least,
                                      check_columns, check_device, check_out_dir, first_line, load_capture,
                                      load_sensor, load_upsampler, one_line)
from flashsr.infer import SensorMismatch, Upsampler, target_sensor
from flashsr.io import output_name, write_scan
from flashsr.models.mc_dropout import dropout_layers
from flashsr.sensors import Sensor
from flashsr.sources import CaptureError, DecodeStats, is_bag, is_capture, rotation_name


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="scan files or folders (KITTI layouts are walked), sensor captures (Velodyne/Ouster .pcap), "
                        "or one ROS bag")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder (input structure mirrored)")
    p.add_argument("--model", required=True, help="checkpoint (.safetensors, official .pth) or registry model name")
    p.add_argument("--sensor", default=None,
                   help="scan files: the high-res sensor, name or YAML (default: the checkpoint's, else kitti-tulip); "
                        "captures (.pcap): the capture's sensor where its packets do not say it (a Velodyne model: "
                        "vlp16, hdl32e, vlp32c, ...); the output layout is then that sensor made 4x denser, or the "
                        "sensor itself with --drop-beams")
    p.add_argument("--metadata", default=None, metavar="JSON",
                   help="Ouster capture: its metadata JSON (default: found beside the .pcap by name)")
    p.add_argument("--format", choices=["bin", "pcd", "ply", "npy", "las", "laz"], default="bin",
                   help="output format (a ROS bag input gives a bag)")
    p.add_argument("--mc-samples", type=int, default=0, help="MC-dropout passes (0: off)")
    p.add_argument("--max-rel-std", type=float, default=0.03, help="MC filter: drop points with std > R * range")
    p.add_argument("--write-std", action="store_true", help="append the MC std (m) as a column (pcd/ply/npy)")
    p.add_argument("--drop-beams", type=int, default=None, metavar="K",
                   help="inputs are high-res: keep rows 0::K first (to score against the original); K is the "
                        "model's factor")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--amp", action="store_true", help="autocast (float16 on CUDA, bfloat16 on CPU)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model: the first batch compiles (tens of seconds on a small CPU), the "
                        "rest run faster; for folders and captures, not single scans")
    p.add_argument("--batch", type=int, default=4, help="frames per forward pass")
    p.add_argument("--workers", type=int, default=0, metavar="N",
                   help="scan files: worker threads that read, project, merge and write while the model runs "
                        "(default 0: all in one thread, measured as fast on 2 cores)")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin inputs")
    p.add_argument("--overwrite", action="store_true",
                   help="redo existing outputs (default: keep and skip them, so a rerun resumes; never inputs)")
    p.add_argument("--topic", default=None, help="ROS bag input: the cloud topic (PointCloud2, VelodyneScan or "
                                                 "Ouster packets; default: the bag's only one)")
    add_output_policy(p)
    p.add_argument("--out-topic", default=None, help="ROS bag input: topic of the up-sampled clouds (default "
                                                     "<topic>_upsampled, <namespace>/flashsr/points for packets)")


def run(args: argparse.Namespace) -> int:
    kinds = {_kind(p) for p in args.inputs}
    if len(kinds) > 1:
        raise UsageError("give scan files/folders, sensor captures (.pcap) and ROS bags in separate runs")
    return {"bag": _run_bag, "capture": _run_captures, "scans": _run_scans}[kinds.pop()](args)


def _kind(path: str) -> str:
    """``"bag"`` (:func:`flashsr.sources.is_bag`), ``"capture"`` (``.pcap``) or ``"scans"``."""
    return "bag" if is_bag(path) else "capture" if is_capture(path) else "scans"


def _check_options(args: argparse.Namespace) -> None:
    """Every range and format check that needs no file (:class:`UsageError`)."""
    if args.write_std and (not args.mc_samples or args.format == "bin"):
        raise UsageError("--write-std needs --mc-samples > 0 and --format pcd, ply or npy")
    check_at_least("--batch", args.batch, 1)
    check_at_least("--workers", args.workers, 0)
    check_at_least("--mc-samples", args.mc_samples, 0)
    check_at_least("--max-rel-std", args.max_rel_std, 0, strict=True)
    check_columns(args.columns)
    check_device(args.device)


def _load(args: argparse.Namespace, sensor: "Sensor | None") -> Upsampler:
    """The model, refused (:class:`UsageError`) when ``--drop-beams`` or ``--mc-samples`` does not fit it."""
    upsampler = load_upsampler(args.model, device=args.device, amp=args.amp, sensor=sensor)
    apply_output_policy(upsampler, args)
    if args.compile:
        upsampler.compile()
    if args.drop_beams is not None and args.drop_beams != upsampler.factor:
        raise UsageError(f"--drop-beams {args.drop_beams}: {args.model} up-samples by {upsampler.factor}; give "
                         f"--drop-beams {upsampler.factor} for high-res scans, or no --drop-beams for low-res ones")
    if args.mc_samples and not dropout_layers(upsampler.model):
        raise UsageError(f"--mc-samples {args.mc_samples}: {args.model} has no dropout layer (MC dropout needs one; "
                         "see docs/models.md, 'MC dropout')")
    return upsampler


def _run_scans(args: argparse.Namespace) -> int:
    _check_options(args)
    check_out_dir(Path(args.out))
    sensor = load_sensor(args.sensor) if args.sensor else None
    try:
        pairs = plan_outputs(args.inputs, args.out, f".{args.format}")
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(first_line(e)) from None
    upsampler = _load(args, sensor)
    with tqdm(total=len(pairs), unit="scan", desc="upsample", disable=None) as bar:
        report = upsample_files(
            upsampler, pairs, batch=args.batch, columns=args.columns, overwrite=args.overwrite,
            on_message=tqdm.write, on_progress=bar.update, drop_beams=args.drop_beams,
            mc_samples=args.mc_samples, max_rel_std=args.max_rel_std, with_std=args.write_std,
            workers=args.workers)
    print(f"written {len(report.written)}, skipped {len(report.skipped)} existing, failed {len(report.failed)} "
          f"(in {Path(args.out)})")
    if report.failed:
        raise _failure(report, len(pairs) - len(report.skipped))
    return 0


def _failure(report: BatchReport, tried: int) -> Exception:
    """The error of a run with failed scans (``tried``: the scans it had to do). Every one refused on reading
    and nothing written (:attr:`BatchReport.refused`) is a mistake in the input, refused before any work
    (:class:`UsageError`, exit 2): the file and its cause, or for several the count and the first; otherwise the
    work failed (:class:`WorkError`, exit 1)."""
    first = one_line(report.failed[0][1])
    if report.refused:
        if len(report.failed) == 1:
            return UsageError(first)
        return UsageError(f"none of the {tried} scan(s) could be read (listed above), nothing was written; the "
                          f"first: {first}")
    done = "the others were written" if report.written else "nothing was written"
    return WorkError(f"{len(report.failed)} of {tried} scan(s) failed (listed above); {done}")


def _target(upsampler: Upsampler, source: Sensor, args: argparse.Namespace) -> Sensor:
    """:func:`flashsr.infer.target_sensor`, a model that does not fit refused naming ``--model``."""
    try:
        return target_sensor(upsampler, source, args.drop_beams, args.model)
    except SensorMismatch as e:
        raise UsageError(f"--model {args.model}: {first_line(e)}") from None


def _run_captures(args: argparse.Namespace) -> int:
    """``flashsr upsample CAPTURE.pcap... -o OUT``: every complete rotation of each capture to
    ``OUT/<capture stem>_r<index>.<format>``; finished outputs are kept and skipped (resume)."""
    _check_options(args)
    out = Path(args.out)
    check_out_dir(out)
    captures = [load_capture(p, sensor=args.sensor, metadata=args.metadata) for p in args.inputs]
    stems = [output_name(c.path, "") for c in captures]
    if len(set(stems)) < len(stems):
        raise UsageError(f"two captures have the same name ({', '.join(stems)}); their outputs would collide")
    upsampler = _load(args, None)
    targets = [_target(upsampler, c.sensor, args) for c in captures]
    written = skipped = 0
    dropped = DecodeStats()
    for capture, stem, target in zip(captures, stems, targets):
        bar = tqdm(desc=stem, unit="rotation", disable=None)
        pending: list = []

        def flush() -> None:
            dense = upsampler.upsample_batch([r.points for r, _ in pending], sensor=target,
                                             drop_beams=args.drop_beams, mc_samples=args.mc_samples,
                                             max_rel_std=args.max_rel_std, with_std=args.write_std, batch=args.batch)
            nonlocal written
            for (_, path), points in zip(pending, dense):
                write_scan(path, points, overwrite=True, confidence=True)
                written += 1
            bar.update(len(pending))
            pending.clear()

        try:
            for rot in capture:
                path = out / f"{rotation_name(capture.path, rot)}.{args.format}"
                if path.exists() and not args.overwrite:
                    skipped += 1
                    continue
                pending.append((rot, path))
                if len(pending) == args.batch:
                    flush()
            if pending:
                flush()
        except CaptureError as e:
            done = f"the {written} rotation(s) before it were written" if written else "nothing was written"
            raise WorkError(f"{first_line(e)}; {done}") from None
        finally:
            bar.close()
        dropped += capture.stats
        print(f"{capture.path}: {capture.sensor.name}, {capture.rotations_total} complete rotation(s), "
              f"{capture.stats.summary()}, up-sampled onto {target.name} "
              f"({target.beams} x {target.width})")
    print(f"written {written} rotation(s), skipped {skipped} existing, {dropped.summary()} (in {out})")
    return 0


def _run_bag(args: argparse.Namespace) -> int:
    """``flashsr upsample drive.bag [--topic T] -o dense.bag``: a bag in, the same bag plus up-sampled clouds out
    (:func:`flashsr.sources.rosbag.write_upsampled_bag`). Clouds of driver packets go onto their sensor made
    denser (:func:`flashsr.infer.target_sensor`), PointCloud2 clouds onto ``--sensor`` or the model's. Exit 2 for anything
    refused; nothing is left on error."""
    if len(args.inputs) != 1 or args.write_std:
        raise UsageError("a ROS bag input is up-sampled alone (one INPUT, -o the output bag) and without --write-std")
    _check_options(args)
    try:
        from flashsr.sources import rosbag
    except ImportError as e:
        raise UsageError(f"reading ROS bags needs rosbags: pip install 'flashsr[sensors]' ({e})") from None
    src, dst = args.inputs[0], args.out
    sensor = load_sensor(args.sensor) if args.sensor else None
    try:
        if sensor is None and not rosbag.beam_layout_known(src, args.topic):
            raise rosbag.BagError(src, f"{args.topic or 'the cloud topic'} has PointCloud2 clouds without a ring "
                                       "field (e.g. Luminar: forward-facing, unorganised); flashsr has no beam table "
                                       "for such a sensor: pass --sensor FILE.yaml describing the high-res layout")
    except ValueError as e:
        raise UsageError(first_line(e)) from None
    upsampler = _load(args, sensor)

    def upsample(cloud) -> "np.ndarray":
        target = _target(upsampler, cloud.sensor, args) if cloud.sensor else sensor
        return upsampler.upsample(cloud.points, sensor=target, drop_beams=args.drop_beams,
                                  mc_samples=args.mc_samples, max_rel_std=args.max_rel_std)

    try:
        with tqdm(total=rosbag.message_count(src), unit="msg", desc="upsample", disable=None) as bar:
            report = rosbag.write_upsampled_bag(src, dst, args.topic, upsample, args.out_topic,
                                                overwrite=args.overwrite, on_progress=bar.update)
    except (FileExistsError, ValueError) as e:
        raise UsageError(first_line(e)) from None
    print(f"written {report.path}: {report.messages} messages copied, {report.clouds} clouds up-sampled onto "
          f"{report.out_topic} ({report.points_in} -> {report.points_out} points)")
    return 0
