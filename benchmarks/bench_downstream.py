"""Downstream benchmark: what a robot's own odometry makes of the up-sampled clouds.

For each drive (consecutive scans plus reference poses) every input variant is fed to KISS-ICP
(:func:`flashsr.odometry.kiss_icp_poses`: deskew off, voxel 1.0 m, range 2-100 m) and its trajectory scored
against the reference: ATE RMSE (m, after rigid alignment) and RPE (m / frame) (:mod:`flashsr.odometry`).
Variants: the high-res scan, the low-res input (rows ``0::4``), and each model (interpolations, shipped models)
under each output policy (``keep``: ``all`` or a confidence threshold; the default policy is ``confident``),
the confident policy with the model's own ground brackets or, with ``--ground-brackets on off``, both ways,
with the model's own point screen (:mod:`flashsr.screen`) or, with ``--screen model off``, also without it,
and each policy with its own placement of predicted points or, with ``--placement grid measured``, each
(:data:`flashsr.infer.PLACEMENTS`).

KISS-ICP keeps the first point of each voxel, so the order of the points alone moves RPE by about 10 %. Each
variant is therefore run ``--orders`` times, the measured points and the predicted points each shuffled with
a seeded permutation (measured points stay first, as flashsr writes them), and the mean and std over the runs
are reported. Over several drives, the pooled table adds each variant's paired difference from the input
(mean ± standard error over the drives): the drives differ far more than the orders of one drive do, so that
error says whether a pooled verdict is more than a tie. A second client, where ``--map`` is given, builds the
map of each variant's clouds with the reference poses (0.2 m voxels) and reports its Chamfer distance (m²) to
the high-res scans' map.

Drives:
- ``sim:SEED[:FRAMES]``: a simulated drive of the model's sensor (``flashsr simulate``, KITTI-format poses);
- ``kitti-real``: the 5 consecutive real KITTI frames of ``shared/data/real`` (no poses ship with them: the
  reference is the fine point-to-plane registration of the 64-beam scans, :func:`flashsr.odometry.refine_poses`);
- ``capture:FILE.pcap:POSES.txt``: the complete rotations of a Velodyne/Ouster capture with a KITTI-format
  poses file (the OS1-128 capture of ``shared/data/real/pcap`` ships one: ``os1-128-real``);
- a folder in KITTI odometry layout (:func:`flashsr.odometry.kitti_drive`): a sequence folder (``velodyne/*.bin``
  and ``poses.txt``) or the KITTI odometry ``dataset`` folder (``sequences/NN`` with ``calib.txt``, and
  ``poses/NN.txt``, the camera's poses, moved into the LiDAR frame); ``--frames START:STOP`` picks a window.

The first model's sensor is the high-res sensor of the run (baselines are put on it; simulated drives are of
the sensor its training scans were simulated with, the HDL-64E for the ``kitti-*`` projections); per-sensor
models run one at a time:

    .venv/bin/python benchmarks/bench_downstream.py --models tulip_tiny_os1-128 bilinear_skip \
        --drives os1-128-real sim:3:100

    .venv/bin/python benchmarks/bench_downstream.py --drives kitti-real sim:7 sim:11 \\
        --models bilinear_skip tulip_tiny --keep all 0.5 0.7 confident --orders 5
"""
from __future__ import annotations

import argparse
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibrate_confidence import simulated_sensor  # noqa: E402

from flashsr.data import real_data_root
from flashsr.infer import KEEP_CONFIDENT, PLACEMENTS, Upsampler, keep_rows, low_res_input
from flashsr.io import read_scan
from flashsr.odometry import (ate_rmse, kiss_icp_poses, kitti_drive, map_chamfer, read_kitti_poses, refine_poses, rpe,
                              world_map)


def load_drive(spec: str, sensor: str, workdir: Path,
               window: tuple[int | None, int | None] = (None, None)) -> tuple[str, list[np.ndarray], np.ndarray | None]:
    """``(name, scans (F, (N_i, C)), reference poses (F, 4, 4) or None)`` of a drive spec (module docstring);
    ``window``: the ``[start, stop)`` slice of a folder's scans."""
    if spec == "kitti-real":
        files = sorted((real_data_root() / "kitti-hdl64").glob("kitti_raw_seqA_*.bin"))
        return spec, [read_scan(f) for f in files], None
    if spec == "os1-128-real":
        stem = real_data_root() / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3"
        spec = f"capture:{stem}.pcap:{stem}_poses_kitti.txt"
    if spec.startswith("capture:"):
        from flashsr.sources import open_capture

        _, pcap, poses = spec.split(":")
        scans = [rot.points[:, :4] for rot in open_capture(pcap)]
        ref = read_kitti_poses(poses)
        if len(ref) < len(scans):
            raise SystemExit(f"{poses}: {len(ref)} poses for the {len(scans)} complete rotations of {pcap}")
        return Path(pcap).name, scans, ref[:len(scans)]
    name = spec
    if spec.startswith("sim:"):
        seed, frames = (spec.split(":")[1:] + ["100"])[:2]
        out = workdir / f"sim{seed}"
        subprocess.run([sys.executable, "-m", "flashsr.cli", "simulate", "--sensor", sensor, "--frames", frames,
                        "--seed", seed, "--out", str(out), "--no-labels"], check=True, stdout=subprocess.DEVNULL)
        spec = str(out)
    files, poses = kitti_drive(spec)
    start, stop = window
    return name, [read_scan(f) for f in files[start:stop]], poses[start:stop]


def policy_clouds(up: Upsampler, scans: list[np.ndarray], keeps: list[str]) -> dict[str, list[np.ndarray]]:
    """Each output policy's clouds of high-res ``scans`` (rows ``offset::factor`` as the input), as
    ``up.upsample(scan, drop_beams=up.factor, keep=keep)`` gives them, with the model run once per scan."""
    out: dict[str, list[np.ndarray]] = {keep: [] for keep in keeps}
    for scan in scans:
        points, low = low_res_input(scan, up.sensor, up.factor, up.offset, drop_beams=up.factor)
        raw, _ = up.predict_raw(torch.from_numpy(low.range[None]))
        for keep in keeps:
            pred = up.finish(low.range[None], raw, keep=keep)
            out[keep].append(up.merge_points(points, pred.range[0], pred.confidence[0], None, up.sensor, low.index,
                                             keep))
    return out


def shuffled(cloud: np.ndarray, n_measured: int, rng: np.random.Generator) -> np.ndarray:
    """``cloud`` with its first ``n_measured`` points and the rest each permuted (measured points stay first)."""
    order = np.concatenate([rng.permutation(n_measured), n_measured + rng.permutation(len(cloud) - n_measured)])
    return cloud[order]


def score(clouds: list[np.ndarray], measured: list[int], ref: np.ndarray, orders: int,
          hi_map: np.ndarray | None) -> dict:
    """Mean/std of ATE and RPE over ``orders`` point orders, points per frame, map Chamfer (module docstring)."""
    ate, rel = [], []
    for k in range(orders):
        rng = np.random.default_rng(k)
        est = kiss_icp_poses([shuffled(c, m, rng) if k else c for c, m in zip(clouds, measured)])
        ate.append(ate_rmse(est, ref))
        rel.append(rpe(est, ref))
    row = {"points": float(np.mean([len(c) for c in clouds])), "ate": np.mean(ate), "ate_std": np.std(ate),
           "rpe": np.mean(rel), "rpe_std": np.std(rel)}
    if hi_map is not None:
        row["map_cd"] = map_chamfer(world_map(clouds, ref), hi_map)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drives", nargs="+", default=["kitti-real", "sim:7", "sim:11"])
    p.add_argument("--models", nargs="+", default=["bilinear_skip", "tulip_tiny"])
    p.add_argument("--keep", nargs="+", default=["all", "confident"], help="output policies to compare")
    p.add_argument("--ground-brackets", nargs="+", default=["model"], choices=("model", "on", "off"),
                   help="the confident policy's ground brackets for each model: its own (default), on or off "
                        "(several: one variant each)")
    p.add_argument("--screen", nargs="+", default=["model"], choices=("model", "off"),
                   help="the confident policy's point screen for each model that has one (flashsr.screen): its "
                        "own (default) or none (several: one variant each)")
    p.add_argument("--placement", nargs="+", default=["policy"], choices=("policy", *PLACEMENTS),
                   help="where predicted points go: each policy's own placement (default), or each of these "
                        "(several: one variant each)")
    p.add_argument("--orders", type=int, default=5, help="point orders per variant (mean and std reported)")
    p.add_argument("--map", action="store_true", help="also the map Chamfer distance (drives with poses)")
    p.add_argument("--frames", default=":", metavar="START:STOP",
                   help="the window of a folder drive's scans (Python slice bounds; default: all)")
    args = p.parse_args()
    print(f"# {' '.join(shlex.quote(a) for a in sys.argv)}\n# CPU: {platform.processor() or platform.machine()}, "
          f"{_cpu_name()}; KEEP_CONFIDENT = {KEEP_CONFIDENT}")
    first = Upsampler.load(args.models[0])
    ups = {m: first if i == 0 else Upsampler.load(m, sensor=first.sensor) for i, m in enumerate(args.models)}
    simulated = simulated_sensor(first.sensor)
    with tempfile.TemporaryDirectory() as tmp:
        drives = [bench_drive(spec, ups, args, simulated, Path(tmp)) for spec in args.drives]
    if len(drives) > 1:
        print_pooled(drives)


HIGH, LOW = "high-res scan", "low-res input (rows 0::4)"


def bench_drive(spec: str, ups: dict[str, Upsampler], args: argparse.Namespace, simulated: str,
                workdir: Path) -> dict[str, dict]:
    """Score every variant on one drive, print its table and verdicts; ``{label: row}`` (:func:`score`)."""
    name, scans, ref = load_drive(spec, simulated, workdir, _window(args.frames))
    source = "poses file" if ref is not None else "fine registration of the high-res scans"
    ref_est = ref if ref is not None else refine_poses(scans, kiss_icp_poses(scans))
    hi_map = world_map(scans, ref_est) if args.map else None
    print(f"\n## {name}: {len(scans)} frames, reference: {source}")
    extra = ("", "") if hi_map is None else (" map CD m² |", "---|")
    print("| input | points / frame | ATE RMSE m | RPE m / frame |" + extra[0])
    print("|---|---|---|---|" + extra[1])
    rows: dict[str, dict] = {}

    def report(label: str, clouds: list[np.ndarray], measured: list[int]) -> None:
        t = time.perf_counter()
        r = rows[label] = score(clouds, measured, ref_est, args.orders, hi_map)
        cd = f" {r['map_cd']:.4f} |" if "map_cd" in r else ""
        print(f"| {label} | {r['points']:,.0f} | {r['ate']:.4f} ± {r['ate_std']:.4f} | "
              f"{r['rpe']:.4f} ± {r['rpe_std']:.4f} |{cd}", flush=True)
        tqdm.write(f"  ({label}: {time.perf_counter() - t:.0f} s)", file=sys.stderr)

    sensor = next(iter(ups.values())).sensor
    report(HIGH, scans, [len(s) for s in scans])
    low = [keep_rows(s, sensor, 4) for s in scans]
    report(LOW, low, [len(s) for s in low])
    for model, up in ups.items():
        own = up.ground_brackets, up.screen
        for placement in args.placement:
            up.placement = None if placement == "policy" else placement
            for i, (brackets, screen) in enumerate(confident_variants(args, up)):
                keeps = args.keep if i == 0 else [k for k in args.keep if k == "confident"]
                up.ground_brackets = own[0] if brackets == "model" else brackets == "on"
                up.screen = own[1] if screen == "model" else None
                for keep, dense in policy_clouds(up, scans, keeps).items():
                    notes = [str(KEEP_CONFIDENT)] if keep == "confident" else []
                    if keep == "confident":
                        notes += [f"ground brackets {brackets}"] if brackets != "model" else []
                        notes += ["no screen"] if screen == "off" else []
                    notes += [f"{placement} placement"] if placement != "policy" else []
                    report(f"`{model}` keep={keep}" + (f" ({', '.join(notes)})" if notes else ""), dense,
                           [len(s) for s in low])
        (up.ground_brackets, up.screen), up.placement = own, None
    if not _judges(rows):
        print("\nThe high-res scan itself does not beat the input on ATE and RPE here: this drive cannot "
              "judge an up-sampling.")
    _print_verdicts(rows)
    return rows


def confident_variants(args: argparse.Namespace, up: Upsampler) -> list[tuple[str, str]]:
    """The ``(ground brackets, screen)`` settings of the confident policy to run for ``up``: the first is also
    each other policy's run; ``--screen off`` adds a variant only for a model that has a screen."""
    screens = [s for s in args.screen if s == "model" or up.screen is not None] or ["model"]
    return [(b, s) for s in screens for b in args.ground_brackets]


def print_pooled(drives: list[dict[str, dict]]) -> None:
    """The mean of every variant's row over all drives and over the drives that can judge (:func:`_judges`),
    each with its verdicts: one check on all the consecutive data, less noisy than any one drive's."""
    judging = [d for d in drives if _judges(d)]
    for title, group in ((f"all {len(drives)} drives", drives), (f"the {len(judging)} drives that can judge",
                                                                 judging)):
        if not group:
            continue
        print(f"\n## Mean over {title}\n| input | points / frame | ATE RMSE m | RPE m / frame | "
              f"ATE - input | RPE - input |\n|---|---|---|---|---|---|")
        pooled = {label: {k: float(np.mean([d[label][k] for d in group])) for k in ("points", "ate", "rpe")}
                  for label in group[0]}
        paired = {label: {k: _paired(group, label, k) for k in ("ate", "rpe")} for label in pooled if label != LOW}
        for label, r in pooled.items():
            cells = [_format_paired(*paired[label][k]) if label in paired else "-" for k in ("ate", "rpe")]
            print(f"| {label} | {r['points']:,.0f} | {r['ate']:.4f} | {r['rpe']:.4f} | {' | '.join(cells)} |")
        ties = {label: [k.upper() for k, (mean, se) in stats.items() if se is not None and abs(mean) < se]
                for label, stats in paired.items()}
        _print_verdicts(pooled, ties)


def _paired(drives: list[dict[str, dict]], label: str, key: str) -> tuple[float, float | None]:
    """Mean and standard error (None from one drive) over ``drives`` of the variant's ``key`` minus the input's
    on the same drive: how far the pooled verdict is from a tie."""
    diff = np.array([d[label][key] - d[LOW][key] for d in drives])
    return float(diff.mean()), float(np.std(diff, ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else None


def _format_paired(mean: float, se: float | None) -> str:
    return f"{mean:+.4f}" + ("" if se is None else f" ± {se:.4f}")


def _judges(rows: dict[str, dict]) -> bool:
    """Whether a drive can judge an up-sampling: its high-res scan beats the input on ATE and RPE."""
    return rows[HIGH]["ate"] < rows[LOW]["ate"] and rows[HIGH]["rpe"] < rows[LOW]["rpe"]


def _print_verdicts(rows: dict[str, dict], ties: dict[str, list[str]] | None = None) -> None:
    """Each variant's verdict (:func:`_verdict`); ``ties``: the metrics (``"ATE"``, ``"RPE"``) of each variant whose
    pooled difference from the input lies within one standard error of zero, named after its verdict."""
    lines = []
    for label, r in rows.items():
        if label not in (HIGH, LOW):
            tied = (ties or {}).get(label)
            note = f" ({' and '.join(tied)} within one standard error of the input's: a tie)" if tied else ""
            lines.append(f"- {label} {_verdict(r, rows[LOW])}{note}")
    print("\nAgainst the input (ATE and RPE no worse, at least 2x its points):\n" + "\n".join(lines))


def _window(text: str) -> tuple[int | None, int | None]:
    """``"START:STOP"`` (either may be empty) -> slice bounds."""
    try:
        start, stop = text.split(":")
        return (int(start) if start else None, int(stop) if stop else None)
    except ValueError:
        raise SystemExit(f"--frames: expected START:STOP, got {text!r}") from None


def _verdict(row: dict, base: dict) -> str:
    """Whether a variant's row passes the issue's check against the low-res input's row."""
    checks = {"ATE": row["ate"] <= base["ate"], "RPE": row["rpe"] <= base["rpe"],
              "2x points": row["points"] >= 2 * base["points"]}
    failed = [name for name, ok in checks.items() if not ok]
    return "passes" if not failed else "fails " + ", ".join(failed)


def _cpu_name() -> str:
    try:
        return next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        return "unknown CPU"


if __name__ == "__main__":
    main()
