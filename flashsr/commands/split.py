"""``flashsr split DATA_ROOT --out DIR --seed N``.

Exit codes: 0 written; 2 refused, nothing written (missing root, a file that is not a dataset folder, no scans,
bad fractions, too few drives, ``--out`` that is a file or already holds a split without ``--overwrite``); 1 a
write failed. Errors are one line on stderr.
"""
import argparse
from pathlib import Path

from flashsr.commands._errors import UsageError, WorkError, check_input, check_results_dir, first_line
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
    check_input(root, folder=True)
    if not root.is_dir():
        raise UsageError(f"{root}: is a file; give the dataset folder (frames are split by drive/sequence)")
    check_results_dir(out, SPLIT_FILES, args.overwrite)
    try:
        groups = split_dataset(root, out, seed=args.seed, fractions=tuple(args.fractions), overwrite=args.overwrite)
    except (ValueError, FileExistsError) as e:  # bad fractions, too few drives, no scans: found before writing
        raise UsageError(first_line(e)) from None
    except OSError as e:
        raise WorkError(f"writing the split to {out} failed: {first_line(e)}") from None
    for name, g in groups.items():
        print(f"{name}: {len(g)} group(s): {', '.join(g)}")
    return 0
