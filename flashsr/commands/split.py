"""``flashsr split DATA_ROOT --out DIR --seed N``."""
import argparse

from flashsr.data.split import split_dataset


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data_root", help="dataset folder (KITTI raw/odometry layout, prepared folder or plain)")
    p.add_argument("--out", required=True, help="folder for train.txt, val.txt, test.txt and split.json")
    p.add_argument("--seed", type=int, default=0, help="shuffle seed (default 0)")
    p.add_argument("--fractions", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                   help="share of drives/sequences per split (default 0.8 0.1 0.1)")


def run(args: argparse.Namespace) -> int:
    groups = split_dataset(args.data_root, args.out, seed=args.seed, fractions=tuple(args.fractions))
    for name, g in groups.items():
        print(f"{name}: {len(g)} group(s): {', '.join(g)}")
    return 0
