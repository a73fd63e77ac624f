"""``flashsr models``: list registered models and their parameter counts."""
import argparse

from flashsr.models import create_model, list_models


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("pattern", nargs="?", default="*", help="shell pattern, e.g. 'flash*'")


def run(args: argparse.Namespace) -> int:
    for name in list_models(args.pattern):
        n = sum(p.numel() for p in create_model(name).parameters())
        print(f"{name:24s} {n:>12,d} parameters")
    return 0
