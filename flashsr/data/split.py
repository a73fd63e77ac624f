"""Split a dataset by drive/sequence, reproducibly, and refuse splits that share a drive (SPEC 6: TULIP's leak)."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from flashsr.data.layouts import find_scans, group_of

SPLITS = ("train", "val", "test")
SPLIT_FILES = tuple(f"{name}.txt" for name in SPLITS) + ("split.json",)


def split_groups(groups: list[str], fractions: tuple[float, float, float], seed: int) -> dict[str, list[str]]:
    """Assign whole groups to train/val/test with a seeded shuffle; every non-zero fraction gets >= 1 group."""
    if len(fractions) != 3 or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        raise ValueError(f"fractions must be three non-negative numbers summing to 1, got {fractions}")
    uniq = sorted(set(groups))
    needed = sum(f > 0 for f in fractions)
    if len(uniq) < needed:
        raise ValueError(f"only {len(uniq)} drive/sequence group(s) ({', '.join(uniq)}) for {needed} non-empty "
                         "splits; splitting by drive needs at least one group per split")
    order = list(np.random.default_rng(seed).permutation(uniq))
    counts = [int(round(f * len(uniq))) if f > 0 else 0 for f in fractions]
    for i, f in enumerate(fractions):  # every requested split gets a group, train takes the remainder
        if f > 0 and counts[i] == 0:
            counts[i] = 1
    counts[0] = len(uniq) - counts[1] - counts[2]
    if counts[0] < (1 if fractions[0] > 0 else 0):
        raise ValueError(f"cannot split {len(uniq)} groups as {fractions}")
    out, start = {}, 0
    for name, n in zip(SPLITS, counts):
        out[name] = sorted(order[start:start + n])
        start += n
    return out


def check_disjoint(splits: dict[str, list[Path]]) -> None:
    """Raise ``ValueError`` if two splits share a file or a drive/sequence group."""
    seen: dict[str, str] = {}
    for name, files in splits.items():
        for g in {group_of(f) for f in files}:
            if g in seen and seen[g] != name:
                raise ValueError(f"splits {seen[g]!r} and {name!r} share drive/sequence {g!r}: frames would leak")
            seen[g] = name


def plan_split(root: "str | Path", seed: int = 0, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
               ) -> tuple[dict[str, list[str]], dict[str, list[Path]]]:
    """The split :func:`split_dataset` writes, computed without writing anything: ``(groups, files)`` per split
    name. ``ValueError`` for no scans, too few drives or bad fractions."""
    root = Path(root)
    files = find_scans(root)
    if not files:
        raise ValueError(f"{root}: no scan files found")
    groups = split_groups([group_of(f) for f in files], fractions, seed)
    lists = {name: [f for f in files if group_of(f) in set(groups[name])] for name in SPLITS}
    check_disjoint(lists)
    return groups, lists


def split_dataset(root: "str | Path", out_dir: "str | Path", seed: int = 0,
                  fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), *,
                  overwrite: bool = True) -> dict[str, list[str]]:
    """Write ``train.txt``, ``val.txt``, ``test.txt`` (paths relative to ``root``) and ``split.json`` to ``out_dir``.

    Problems with the data (no scans, too few drives, bad fractions) raise ``ValueError`` before anything is
    written; the four files are then written together (each to a temporary file first, renamed only when all are
    complete). ``overwrite=False`` raises ``FileExistsError`` if ``out_dir`` holds any of them (``flashsr split``
    passes its ``--overwrite``; the training loop re-writes its own split on resume).
    """
    root = Path(root)
    groups, lists = plan_split(root, seed, fractions)
    out_dir = Path(out_dir)
    meta = {"root": str(root.resolve()), "seed": seed, "fractions": list(fractions), "groups": groups,
            "frames": {k: len(v) for k, v in lists.items()}}
    texts = {f"{name}.txt": "".join(f"{f.relative_to(root)}\n" for f in lists[name]) for name in SPLITS}
    texts["split.json"] = json.dumps(meta, indent=2)
    _write_together(out_dir, texts, overwrite=overwrite)
    return groups


def _write_together(out_dir: Path, texts: dict[str, str], *, overwrite: bool) -> None:
    """Write ``out_dir/<name>`` for every entry: all temporary files first, then the renames; a failure before
    the renames leaves ``out_dir`` as it was (no partial split)."""
    if not overwrite:
        there = [name for name in texts if (out_dir / name).exists()]
        if there:
            raise FileExistsError(f"{out_dir}: holds {', '.join(there)} already; refusing to overwrite")
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    temps: dict[str, str] = {}
    try:
        for name, text in texts.items():
            fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.", suffix=".tmp")
            temps[name] = tmp
            with os.fdopen(fd, "wb") as f:
                f.write(text.encode("utf-8"))
                f.flush()
                os.fsync(f.fileno())
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
    except BaseException:
        for tmp in temps.values():
            Path(tmp).unlink(missing_ok=True)
        if created:
            try:
                out_dir.rmdir()
            except OSError:
                pass
        raise
    for name, tmp in temps.items():
        os.replace(tmp, out_dir / name)


def read_split(list_file: "str | Path", root: "str | Path | None" = None) -> list[Path]:
    """Read a split list (one path per line, relative to ``root`` or to the list's folder's ``split.json`` root)."""
    list_file = Path(list_file)
    if root is None:
        meta = list_file.parent / "split.json"
        root = json.loads(meta.read_text())["root"] if meta.is_file() else list_file.parent
    lines = [ln.strip() for ln in list_file.read_text().splitlines() if ln.strip()]
    return [Path(root) / ln for ln in lines]
