"""Inputs and outputs named by URI (``s3://bucket/drive``, ``gs://...``, ``file:///data/drive``): fsspec file systems.

The per-scan functions read and write local files, so an actor stages a chunk: it downloads the chunk's inputs
into a temporary folder of its own (keeping their names, so that formats are told by suffix as for local files),
runs the one-machine work there and uploads each finished output. An upload is atomic: object stores make an
object visible only once it is whole; on a file system (``file://``, a mounted share) the file is uploaded under
the atomic writer's temporary name beside the output and renamed onto it. Reading ``s3://`` needs ``s3fs``,
``gs://`` ``gcsfs`` (fsspec names the package to install when one is missing).
"""
from __future__ import annotations

import contextlib
import re
import secrets
import string
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Sequence

from flashsr.io import is_scan_file, output_name, remove_stale_temps

_URI = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://")

#: An input and its output, local paths or URIs.
Pair = tuple["str | Path", "str | Path"]


def is_uri(spec: "str | Path") -> bool:
    """Whether ``spec`` names a file by URI (``scheme://...``) rather than a local path."""
    return isinstance(spec, str) and bool(_URI.match(spec))


def _fs(uri: str):
    import fsspec

    try:
        return fsspec.core.url_to_fs(uri)
    except (ImportError, ValueError) as e:
        raise ValueError(f"{uri}: {e}") from None


def _is_local(fs) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return isinstance(fs, LocalFileSystem)


def plan_uri_outputs(inputs: Sequence[str], outdir: str, suffix: str) -> list[tuple[str, str]]:
    """:func:`flashsr.batch.plan_outputs` for URIs: ``(input, output)`` for the scan files of each input (a file,
    or a folder walked with its hidden entries skipped, its structure mirrored under ``outdir``). Raises
    ``FileNotFoundError`` for a missing input or no scans, ``ValueError`` for an output that is an input or that
    two inputs would write."""
    out = outdir.rstrip("/")
    pairs: list[tuple[str, str]] = []
    for item in inputs:
        fs, root = _fs(item)
        if fs.isdir(root):
            for path in sorted(fs.find(root)):
                rel = path[len(root.rstrip("/")) + 1:]
                if is_scan_file(path) and not any(part.startswith(".") for part in rel.split("/")):
                    parent = rel.rpartition("/")[0]
                    pairs.append((fs.unstrip_protocol(path),
                                  f"{out}/{parent + '/' if parent else ''}{output_name(path, suffix)}"))
        elif fs.isfile(root):
            pairs.append((fs.unstrip_protocol(root), f"{out}/{output_name(root, suffix)}"))
        else:
            raise FileNotFoundError(f"{item}: no such file or directory")
    if not pairs:
        raise FileNotFoundError(f"no scan files found in {', '.join(inputs)}")
    outputs = [_fs(dst) for _, dst in pairs]
    names = [fs.unstrip_protocol(path) for fs, path in outputs]
    clash = sorted(set(names) & {src for src, _ in pairs})
    if clash:
        raise ValueError(f"{clash[0]}: output would replace an input ({len(clash)} such outputs); choose another "
                         "output folder or format")
    if len(set(names)) < len(names):
        raise ValueError(f"{next(n for n in names if names.count(n) > 1)}: several inputs would write this output")
    return pairs


def exists(spec: "str | Path") -> bool:
    """Whether the file ``spec`` (path or URI) exists."""
    if not is_uri(spec):
        return Path(spec).exists()
    fs, path = _fs(str(spec))
    return fs.exists(path)


def remove_stale(outputs: Sequence["str | Path"], on_message: Callable[[str], None]) -> None:
    """:func:`flashsr.io.remove_stale_temps` for outputs on a file system (local paths, ``file://``); object
    stores keep no partial object, so there is nothing to remove there."""
    local = [Path(_fs(str(o))[1]) if is_uri(o) else Path(o) for o in outputs
             if not is_uri(o) or _is_local(_fs(str(o))[0])]
    remove_stale_temps(local, on_message)


def publish(local: Path, uri: str) -> None:
    """Upload the finished file ``local`` to ``uri`` atomically (module docstring)."""
    fs, path = _fs(uri)
    parent = path.rpartition("/")[0]
    if parent:
        fs.makedirs(parent, exist_ok=True)
    if not _is_local(fs):
        fs.put_file(str(local), path)
        return
    name = path.rpartition("/")[2]
    temp = f"{parent}/.{name}.{''.join(secrets.choice(string.ascii_lowercase + string.digits) for _ in range(8))}.tmp"
    try:
        fs.put_file(str(local), temp)
        fs.mv(temp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            fs.rm_file(temp)
        raise


@contextlib.contextmanager
def staged(pairs: Sequence[Pair]) -> Iterator[tuple[list[tuple[Path, Path]], Callable[[Path], "str | Path"]]]:
    """``(local pairs, publish)`` for ``pairs``: inputs given by URI downloaded into a temporary folder, outputs
    given by URI written there first; ``publish(local output)`` uploads one (:func:`publish`) and returns the
    name it was given as. Pairs of local paths pass through as they are. The folder is removed after."""
    if not any(is_uri(p) for pair in pairs for p in pair):
        yield [(Path(s), Path(d)) for s, d in pairs], lambda path: path
        return
    with tempfile.TemporaryDirectory(prefix="flashsr-fleet-") as tmp:
        local, names = [], {}
        for i, (src, dst) in enumerate(pairs):
            here = Path(tmp) / str(i)
            (here / "in").mkdir(parents=True)
            if is_uri(src):
                fs, path = _fs(str(src))
                fs.get_file(path, str(here / "in" / path.rpartition("/")[2]))
                src = here / "in" / path.rpartition("/")[2]
            out = here / "out" / Path(str(dst)).name if is_uri(dst) else Path(dst)
            local.append((Path(src), out))
            names[out] = dst

        def upload(path: Path) -> "str | Path":
            if is_uri(names[path]):
                publish(path, str(names[path]))
            return names[path]

        yield local, upload
