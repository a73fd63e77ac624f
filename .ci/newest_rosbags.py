"""Install the newest rosbags into a folder of its own, for the second step of ``.ci/run``.

``.venv`` holds the rosbags that ouster-sdk pins (0.9.23); users without ouster-sdk get the newest, so the bag tests
run against both. The newest goes into ``TARGET`` (``PYTHONPATH=TARGET`` puts it first) with ``--no-deps``; of its
requirements only those ``.venv`` lacks are added there (also without their dependencies, followed by hand), so
numpy, torch and the rest stay the venv's. A requirement ``.venv`` has in a version that does not satisfy it is an
error: the newest rosbags would then need an upgrade that could break the rest of the venv.

Usage: ``.venv/bin/python .ci/newest_rosbags.py TARGET``; prints the version installed.
"""
from __future__ import annotations

import importlib.metadata as md
import os
import subprocess
import sys
from pathlib import Path

from packaging.requirements import Requirement


def install(target: Path, specs: list[str]) -> None:
    """``pip install --no-deps --upgrade --target target specs``."""
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check", "--upgrade",
                    "--no-deps", "--target", str(target), *specs], check=True)


def missing_requirements(target: Path, name: str) -> list[str]:
    """The requirements of ``name`` (installed in ``target``) that apply here and that ``.venv`` lacks."""
    dist = next(md.distributions(name=name, path=[str(target)]))
    missing = []
    for text in dist.requires or []:
        req = Requirement(text)
        if req.marker and not req.marker.evaluate({"extra": ""}):
            continue
        try:
            have = md.version(req.name)
        except md.PackageNotFoundError:
            missing.append(str(req))
            continue
        if req.specifier and not req.specifier.contains(have, prereleases=True):
            sys.exit(f"error: {name} needs {req}, .venv has {req.name} {have}; upgrade .venv first")
    return missing


def main(target: Path) -> None:
    install(target, ["rosbags"])
    todo, done = ["rosbags"], set()
    while todo:
        name = todo.pop()
        done.add(name)
        missing = [r for r in missing_requirements(target, name) if Requirement(r).name not in done]
        if missing:
            install(target, missing)
            todo += [Requirement(r).name for r in missing]
    version = next(md.distributions(name="rosbags", path=[str(target)])).version
    # rosbags is a namespace package: a module of .venv's rosbags that the newest lacks would still import
    check = ("import importlib.metadata as m, pathlib, sys, rosbags.highlevel, rosbags.rosbag1, rosbags.rosbag2, "
             "rosbags.typesys; t = pathlib.Path(sys.argv[1]).resolve(); "
             "assert all(pathlib.Path(x.__file__).resolve().is_relative_to(t) for x in "
             "(rosbags.highlevel, rosbags.rosbag1, rosbags.rosbag2, rosbags.typesys)), 'rosbags not from target'; "
             "assert m.version('rosbags') == sys.argv[2], m.version('rosbags')")
    subprocess.run([sys.executable, "-c", check, str(target), version], check=True,
                   env={**os.environ, "PYTHONPATH": str(target)})
    print(f"rosbags {version} in {target}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: newest_rosbags.py TARGET")
    main(Path(sys.argv[1]))
