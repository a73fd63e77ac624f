"""``flashsr models``: registered models with parameter counts, then the shipped (pretrained) ones with what they
were trained on and their measured scores on the real KITTI scans."""
import argparse
import fnmatch

from flashsr.errors import UsageError
from flashsr.models import create_model, list_models
from flashsr.models.pretrained import default_model, shipped_models

_METRICS = ("mae", "cd", "iou", "f1")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("pattern", nargs="?", default="*", help="shell pattern, e.g. 'flash*'")


def _cells(scores: dict[str, float]) -> str:
    return ", ".join(f"{m.upper()} {scores[m]:.3f}" for m in _METRICS if m in scores)


def run(args: argparse.Namespace) -> int:
    names = list_models(args.pattern)
    shipped = {k: v for k, v in shipped_models().items() if fnmatch.fnmatch(k, args.pattern)}
    if not names and not shipped:
        raise UsageError(f"no registered or shipped model matches {args.pattern!r}; `flashsr models` lists them all")
    for name in names:
        n = sum(p.numel() for p in create_model(name).parameters())
        tag = "  [shipped weights]" if name in shipped_models() else ""
        print(f"{name:24s} {n:>12,d} parameters{tag}")
    if not shipped:
        return 0
    print(f"\nshipped weights (Upsampler.load(NAME), create_model(NAME, pretrained=True), --model NAME); "
          f"default: {default_model()}")
    for name, entry in shipped.items():
        print(f"\n{name}: {entry['file']}\n  trained on: {entry['trained_on']}")
        if "recipe" in entry:
            print(f"  recipe:     {entry['recipe']}")
        print(f"  command:    {entry['command']}\n  cost:       {entry['cost']}")
        if screen := entry.get("screen"):
            print(f"  screen:     {screen['file']} (threshold {screen['threshold']}; {screen['command']})")
        for data, scores in entry.get("scores", {}).items():
            print(f"  {data}: {_cells(scores)}")
            for baseline, theirs in entry.get("baselines", {}).get(data, {}).items():
                print(f"    {baseline} on the same frames: {_cells(theirs)}")
    return 0
