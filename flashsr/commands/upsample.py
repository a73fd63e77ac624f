"""``flashsr upsample INPUT... -o OUTDIR --model CKPT|NAME``: up-sample scan files or folders, sensor captures
(Velodyne/Ouster ``.pcap``: one output per complete rotation, partial ones dropped and counted) or ROS bags (a
new bag with every message copied and the up-sampled clouds added on their own topic).

A folder is walked for its inputs (hidden entries skipped): scan files (``.bin``, ``.pcd.bin``, ``.npy``, ``.pcd``,
``.ply``; KITTI layouts included), captures (``.pcap``, with their Ouster metadata ``.json`` beside them) and bags
(``.bag`` files, ROS 2 bag folders). Each is taken as if given directly, its output under OUTDIR at its path
relative to the folder (scans and rotations keep their names, a bag its name); a folder holding inputs of two
kinds is refused, as they are given directly (one kind per run). Other files (metadata JSON, READMEs, ...) are not
inputs.

Exit codes: 0 all written, 1 some inputs failed (listed on stdout, the rest processed), a capture turned out
corrupt while it was read (the rotations before it are written), or a write failed (the run stops at the first:
disk full, a read-only folder), 2 refused before writing anything (an output would replace an input, bad options,
a model or ``--drop-beams`` that does not fit, a capture with another sensor's metadata, or every scan to do
refused on reading: unreadable or not a scan of the run), 130 interrupted. Outputs are written atomically, so a
rerun resumes: finished outputs are kept and skipped (``--overwrite`` redoes them, never over an input), and the
temporary files a killed run left beside them are removed. ``--ray`` runs the same work on a Ray cluster
(scan files, also by URI, and captures; :mod:`flashsr.fleet`, docs/fleet.md).
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from tqdm import tqdm

from flashsr import fleet
from flashsr.batch import BatchReport, CaptureOutputs, WriteError, find_inputs, plan_outputs, upsample_files
from flashsr.fleet import upsample as fleet_upsample
from flashsr.commands._errors import (UsageError, WorkError, add_amp, add_output_policy, add_threads, apply_amp,
                                      apply_output_policy, check_at_least, check_columns, check_device,
                                      check_out_dir, first_line, load_capture, load_sensor, load_upsampler,
                                      model_threads, one_line)
from flashsr.infer import SensorMismatch, Upsampler, target_sensor, upsample_fields
from flashsr.io import ScanFileError, output_name, remove_stale_temps, write_scan
from flashsr.models.mc_dropout import dropout_layers
from flashsr.sensors import Sensor
from flashsr.sources import Capture, CaptureError, DecodeStats, is_bag, is_capture
from flashsr.sources.driver_fields import DenseCloud


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="scan files (.bin, .pcd.bin, .npy, .pcd, .ply), sensor captures (Velodyne/Ouster .pcap), "
                        "one ROS bag, or folders of one of these kinds (walked: KITTI layouts, ROS 2 bag folders; "
                        "hidden entries and files of no such kind, e.g. metadata .json or README, are not inputs)")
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
    add_amp(p)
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
    add_threads(p)
    p.add_argument("--organized", action="store_true",
                   help="ROS bag input: write organised clouds (height = the dense layout's rows, NaN where empty), "
                        "as ouster-ros does; default unorganised, as velodyne_pointcloud")
    p.add_argument("--out-topic", default=None, help="ROS bag input: topic of the up-sampled clouds (default "
                                                     "<topic>_upsampled, <namespace>/flashsr/points for packets)")
    fleet.add_arguments(p)


_KINDS = {"scans": "scan files", "capture": "sensor captures", "bag": "ROS bags"}


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    kinds: set[str] = set()
    pairs: list[tuple[Path, Path]] = []  # captures: (capture, its output folder); bags: (bag, output bag)
    for spec in map(Path, args.inputs):
        if spec.is_dir() and not is_bag(spec):
            held = {kind: paths for kind, paths in find_inputs(spec, out).items() if paths}
            if len(held) > 1:
                raise UsageError(f"{spec} holds {' and '.join(_KINDS[k] for k in held)} ("
                                 f"{', '.join(str(paths[0]) for paths in held.values())}, ...); up-sample them in "
                                 "separate runs, e.g. giving the captures or bags as inputs")
            kind = next(iter(held), "scans")
            pairs += [(p, out / p.relative_to(spec).parent if kind == "capture" else out / p.relative_to(spec))
                      for p in held.get(kind, []) if kind != "scans"]
        else:
            kind = _kind(str(spec))
            pairs.append((spec, out))
        kinds.add(kind)
    if len(kinds) > 1:
        raise UsageError("give scan files/folders, sensor captures (.pcap) and ROS bags in separate runs")
    kind = kinds.pop()
    if args.organized and kind != "bag":
        raise UsageError("--organized applies to ROS bag inputs only (their PointCloud2 output)")
    fleet.check_options(args)
    if args.ray and kind == "bag":
        raise UsageError("--ray spreads scan files and captures over a cluster; a ROS bag is one output written in "
                         "order: up-sample bags without --ray (docs/fleet.md)")
    with model_threads(args):
        return _run_scans(args) if kind == "scans" else (_run_captures if kind == "capture" else _run_bags)(args,
                                                                                                            pairs)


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
    upsampler = load_upsampler(args.model, device=args.device, sensor=sensor)
    apply_output_policy(upsampler, args)
    if (measured := apply_amp(upsampler, args)) is not None:
        print(f"precision: {measured}", file=sys.stderr)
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
    if args.ray:  # the same per-scan work on a Ray cluster's actors (flashsr.fleet, docs/fleet.md)
        return _finish(args, *fleet_upsample.upsample_scans(args, _load))
    check_out_dir(Path(args.out))
    sensor = load_sensor(args.sensor) if args.sensor else None
    try:
        pairs = plan_outputs(args.inputs, args.out, f".{args.format}")
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(first_line(e)) from None
    upsampler = _load(args, sensor)
    with tqdm(total=len(pairs), unit="scan", desc="upsample", disable=None) as bar:
        try:
            report = upsample_files(
                upsampler, pairs, batch=args.batch, columns=args.columns, overwrite=args.overwrite,
                on_message=tqdm.write, on_progress=bar.update, drop_beams=args.drop_beams,
                mc_samples=args.mc_samples, max_rel_std=args.max_rel_std, with_std=args.write_std,
                workers=args.workers)
        except WriteError as e:
            todo = len(pairs) - len(e.report.skipped)
            raise WorkError(f"{e}; stopped there, {len(e.report.written)} of {todo} scan(s) written") from None
    return _finish(args, pairs, report)


def _finish(args: argparse.Namespace, pairs: list, report: BatchReport) -> int:
    """Print the counts of a scan run and return its exit code (0), or raise its :func:`_failure`."""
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


def _run_captures(args: argparse.Namespace, pairs: list[tuple[Path, Path]]) -> int:
    """``flashsr upsample CAPTURE.pcap... -o OUT``: every complete rotation of each capture to
    ``<its output folder>/<capture stem>_r<index>.<format>``; finished outputs are kept and skipped (resume)."""
    _check_options(args)
    out = Path(args.out)
    check_out_dir(out)
    captures = [(load_capture(p, sensor=args.sensor, metadata=args.metadata), folder) for p, folder in pairs]
    stems = [folder / output_name(c.path, "") for c, folder in captures]
    if len(set(stems)) < len(stems):
        raise UsageError(f"two captures have the same name ({', '.join(map(str, stems))}); their outputs would "
                         "collide")
    upsampler = _load(args, None)
    targets = [_target(upsampler, c.sensor, args) for c, _ in captures]
    upsample_capture = (fleet_upsample.upsample_captures(args, captures, targets, _load, upsampler) if args.ray
                        else lambda *rest: _upsample_capture(upsampler, *rest))
    written = skipped = 0
    dropped = DecodeStats()
    for (capture, folder), target in zip(captures, targets):
        done, skips = upsample_capture(capture, folder, target, args, written)
        written, skipped = written + done, skipped + skips
        dropped += capture.stats
        print(f"{capture.path}: {capture.sensor.name}, {capture.rotations_total} complete rotation(s), "
              f"{capture.stats.summary()}, up-sampled onto {target.name} "
              f"({target.beams} x {target.width})")
    print(f"written {written} rotation(s), skipped {skipped} existing, {dropped.summary()} (in {out})")
    return 0


def _upsample_capture(upsampler: Upsampler, capture: "Capture", folder: Path, target: Sensor,
                      args: argparse.Namespace, before: int) -> tuple[int, int]:
    """Up-sample the rotations of ``capture`` into ``folder`` (``before``: rotations the run wrote already);
    returns ``(written, skipped existing)``. A corrupt capture or a failed write ends the run (:class:`WorkError`,
    saying what was written)."""
    outputs = CaptureOutputs(capture, folder, f".{args.format}", args.overwrite, tqdm.write)
    bar = tqdm(desc=output_name(capture.path, ""), unit="rotation", disable=None)
    pending: list = []
    written = 0

    def flush() -> None:
        nonlocal written
        dense = upsampler.upsample_batch([r.points for r, _ in pending], sensor=target, drop_beams=args.drop_beams,
                                         mc_samples=args.mc_samples, max_rel_std=args.max_rel_std,
                                         with_std=args.write_std, batch=args.batch,
                                         rows=[r.rows for r, _ in pending])
        for (_, path), points in zip(pending, dense):
            try:
                write_scan(path, points, overwrite=True, confidence=True)
            except OSError as e:
                raise WorkError(f"{path}: cannot write ({e.strerror or e}); stopped there, "
                                f"{_written_before(before, written)}") from None
            written += 1
        bar.update(len(pending))
        pending.clear()

    try:
        for rot, path in outputs.pending():
            pending.append((rot, path))
            if len(pending) == args.batch:
                flush()
        if pending:
            flush()
    except CaptureError as e:
        if pending:  # the complete rotations before the corruption
            flush()
        raise WorkError(f"{first_line(e)}; {_written_before(before, written)}") from None
    finally:
        bar.close()
    return written, outputs.skipped


def _written_before(before: int, this: int) -> str:
    """What a run that stops in a capture wrote: ``before`` rotations of earlier captures, ``this`` of it."""
    if not before + this:
        return "nothing was written"
    return f"{before + this} rotation(s) were written before it" + (f", {this} of them from this capture"
                                                                     if before else "")


def _run_bags(args: argparse.Namespace, pairs: list[tuple[Path, Path]]) -> int:
    """``flashsr upsample drive.bag [--topic T] -o dense.bag``: a bag in, the same bag plus up-sampled clouds out
    (:func:`flashsr.sources.rosbag.write_upsampled_bag`); ``flashsr upsample BAGS/ -o OUT``: each bag of the folder
    to ``OUT/<its path>``. Clouds of driver packets go onto their sensor made denser
    (:func:`flashsr.infer.target_sensor`), PointCloud2 clouds onto ``--sensor`` or the model's. Exit 2 for
    anything refused; nothing partial is left on error."""
    direct = [src for src, dst in pairs if dst == Path(args.out)]
    if (direct and len(args.inputs) != 1) or args.write_std:
        raise UsageError("a ROS bag input is up-sampled alone (one INPUT, -o the output bag; or one folder of bags, "
                         "-o their folder) and without --write-std")
    for src, dst in pairs:
        _run_bag(args, src, dst)
    return 0


def _run_bag(args: argparse.Namespace, src: Path, dst: Path) -> None:
    """One bag ``src`` up-sampled into ``dst`` (see :func:`_run_bags`)."""
    _check_options(args)
    try:
        from flashsr.sources import rosbag
    except ImportError as e:
        raise UsageError(f"reading ROS bags needs rosbags: pip install 'flashsr[sensors]' ({e})") from None
    sensor = load_sensor(args.sensor) if args.sensor else None
    try:
        rings = rosbag.beam_layout_known(src, args.topic)
        if sensor is None and not rings:
            raise rosbag.BagError(src, f"{args.topic or 'the cloud topic'} has PointCloud2 clouds without a ring "
                                       "field (e.g. Luminar: forward-facing, unorganised); flashsr has no beam table "
                                       "for such a sensor: pass --sensor FILE.yaml describing the high-res layout")
        if args.organized and not rings:
            raise rosbag.BagError(src, "--organized needs clouds with a ring field; these have none")
    except ValueError as e:
        raise UsageError(first_line(e)) from None
    upsampler = _load(args, sensor)

    def upsample(cloud: "rosbag.BagCloud") -> "np.ndarray | DenseCloud":
        target = _target(upsampler, cloud.sensor, args) if cloud.sensor else sensor or upsampler.sensor
        rows = cloud.rows(target, upsampler.factor, upsampler.offset, args.drop_beams)
        options = dict(sensor=target, drop_beams=args.drop_beams, rows=rows, mc_samples=args.mc_samples,
                       max_rel_std=args.max_rel_std)
        try:
            if cloud.ring is None:
                return upsampler.upsample(cloud.points, **options)
            return upsample_fields(upsampler, cloud.points, cloud.ring, cloud.time_s, **options)
        except ScanFileError as e:  # the cloud does not fit (another sensor's, a high-res one without drop_beams)
            where = f"cloud {cloud.index} of {args.topic or 'its cloud topic'}"
            raise rosbag.BagError(src, f"{where}: {e.problem}") from None

    remove_stale_temps([dst], tqdm.write)
    try:
        with tqdm(total=rosbag.message_count(src), unit="msg", desc="upsample", disable=None) as bar:
            report = rosbag.write_upsampled_bag(src, dst, args.topic, upsample, args.out_topic,
                                                overwrite=args.overwrite, on_progress=bar.update,
                                                organised=args.organized)
    except (FileExistsError, ValueError) as e:
        raise UsageError(first_line(e)) from None
    except OSError as e:
        raise WorkError(f"{dst}: cannot write ({e.strerror or e}); nothing of it was left") from None
    print(f"written {report.path}: {report.messages} messages copied, {report.clouds} clouds up-sampled onto "
          f"{report.out_topic} ({report.points_in} -> {report.points_out} points)")
