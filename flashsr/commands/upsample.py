"""``flashsr upsample INPUT... -o OUTDIR --model CKPT|NAME``: up-sample scan files or folders.

Exit codes: 0 all written, 1 some inputs failed (reported, the rest processed), 2 refused before writing anything
(an output would replace an input, outputs exist without ``--overwrite``, bad options).
"""
import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from flashsr.batch import plan_outputs, upsample_files
from flashsr.infer import Upsampler


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="scan files or folders (KITTI layouts are walked)")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder (input structure mirrored)")
    p.add_argument("--model", required=True, help="checkpoint (.safetensors, official .pth) or registry model name")
    p.add_argument("--sensor", default=None, help="high-res sensor name or YAML (default: the checkpoint's, "
                                                  "else kitti-tulip)")
    p.add_argument("--format", choices=["bin", "pcd", "ply", "npy"], default="bin", help="output format")
    p.add_argument("--mc-samples", type=int, default=0, help="MC-dropout passes (0: off)")
    p.add_argument("--max-rel-std", type=float, default=0.03, help="MC filter: drop points with std > R * range")
    p.add_argument("--write-std", action="store_true", help="append the MC std (m) as a column (pcd/ply/npy)")
    p.add_argument("--drop-beams", type=int, default=None, metavar="K",
                   help="inputs are high-res: keep rows 0::K first (to score against the original)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--amp", action="store_true", help="autocast (float16 on CUDA, bfloat16 on CPU)")
    p.add_argument("--batch", type=int, default=4, help="frames per forward pass")
    p.add_argument("--columns", type=int, default=None, help="float32 values per point in raw .bin inputs")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs (never inputs)")


def run(args: argparse.Namespace) -> int:
    if args.write_std and (not args.mc_samples or args.format == "bin"):
        print("error: --write-std needs --mc-samples > 0 and --format pcd, ply or npy", file=sys.stderr)
        return 2
    try:
        pairs = plan_outputs(args.inputs, args.out, f".{args.format}", overwrite=args.overwrite)
        upsampler = Upsampler.load(args.model, device=args.device, amp=args.amp, sensor=args.sensor)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with tqdm(total=len(pairs), unit="scan", desc="upsample") as bar:
        report = upsample_files(
            upsampler, pairs, batch=args.batch, columns=args.columns, overwrite=args.overwrite,
            on_message=lambda text: tqdm.write(text, file=sys.stderr), on_progress=bar.update,
            drop_beams=args.drop_beams, mc_samples=args.mc_samples, max_rel_std=args.max_rel_std,
            with_std=args.write_std)
    print(f"written {len(report.written)} to {Path(args.out)}, failed {len(report.failed)}")
    return 1 if report.failed else 0
