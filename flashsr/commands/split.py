"""``flashsr split DATA_ROOT --out DIR --seed N``.

Exit codes: 0 written; 2 refused, nothing written (missing root, a file that is not a dataset folder, no scans,
bad fractions, too few drives, ``--out`` that is a file or already holds a split without ``--overwrite``); 1 a
write failed. Errors are one line on stderr.
"""
import argparse
from pathlib import Path

from flashsr.commands._errors import UsageError, check_input, check_out_dir, first_line, report
from flashsr.data.split import SPLIT_FILES, split_dataset


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_root", help="dataset folder (KITTI raw/odometry layout, prepared folder or plain)")
    p.add_argument("--out", required=True, help="folder for train.txt, val.txt, test.txt and split.json")
    p.add_argument("--seed", type=int, default=0, help="shuffle seed (default 0)")
    p.add_argument("--fractions", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                   help="share of drives/sequences per split (default 0.8 0.1 0.1)")
    p.add_argument("--overwrite", action="store_true", help="replace a split already in --out")


def run(args: argparse.Namespace) -> int:
    root, out = Path(args.data_root), Path(args.out)
    try:
        check_input(root, folder=True)
        if not root.is_dir():
            raise UsageError(f"{root}: is a file; give the dataset folder (frames are split by drive/sequence)")
        check_out_dir(out)
        earlier = [name for name in SPLIT_FILES if (out / name).exists()]
        if earlier and not args.overwrite:
            raise UsageError(f"--out {out}: holds an earlier split ({', '.join(earlier)}); pass --overwrite to "
                             "replace it")
        groups = split_dataset(root, out, seed=args.seed, fractions=tuple(args.fractions), overwrite=args.overwrite)
    except (UsageError, ValueError, FileExistsError) as e:
        return report(first_line(e), 2)
    except OSError as e:
        return report(f"writing the split to {out} failed: {first_line(e)}", 1)
    for name, g in groups.items():
        print(f"{name}: {len(g)} group(s): {', '.join(g)}")
    return 0
