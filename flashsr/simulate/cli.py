"""``flashsr simulate --sensor S --frames N --seed S --out DIR``: write simulated scans in KITTI-odometry layout.

Output: ``DIR/sequences/NN/velodyne/FFFFFF.bin`` (float32 x, y, z, intensity), ``labels/FFFFFF.label``
(SemanticKITTI uint32, unless ``--no-labels``), ``poses.txt`` (KITTI 3x4 sensor poses in the first frame's frame)
and ``times.txt`` per sequence (one street scene each), plus ``DIR/simulation.json`` with the arguments.

Re-running into the same folder resumes: with the same arguments (``simulation.json`` matches) frames already
written completely are skipped and the rest written; with different arguments it refuses (exit 2) and writes
nothing. Every ``--set`` value is checked against its field's type before anything is written. Exit codes: 0
done, 2 refused, 130 interrupted (finished frames are kept; rerun to resume).

The one verb outside :mod:`flashsr.commands`: training writes its simulated data set by running this verb
(:func:`flashsr.train.loop.simulate_data`), so it sits beside the simulator and imports only from below it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from flashsr import __version__
from flashsr.checks import check_at_least, check_out_dir, load_sensor
from flashsr.errors import UsageError
from flashsr.io import atomic_write, write_scan, write_text_atomic
from flashsr.odometry import kitti_poses_text
from flashsr.sensors import get_sensor
from flashsr.simulate import NoiseConfig, SceneConfig, Simulator, generate_scene

FRAME_PERIOD_S = 0.1  # 10 Hz, like KITTI


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the ``simulate`` options on ``p``."""
    p.add_argument("--sensor", default="hdl64e-kitti", help="built-in sensor name or YAML file (default hdl64e-kitti)")
    p.add_argument("--frames", type=int, default=20, help="frames per sequence (default 20)")
    p.add_argument("--sequences", type=int, default=1, help="sequences, one street scene each (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--out", required=True, help="output folder (KITTI odometry layout)")
    p.add_argument("--no-labels", action="store_true", help="do not write SemanticKITTI .label files")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a SceneConfig or NoiseConfig field, e.g. --set street_width_m=12 "
                        "--set setback_m=[1,4] (YAML values; repeatable)")
    p.add_argument("--preset", choices=("default", "legacy"), default="default",
                   help="starting configs: the defaults, or 'legacy' (the first simulator: one ray per column, "
                        "rectangular self-occlusion, flat roads, sparser streets); --set applies on top")


def _configs(overrides: list[str], preset: str = "default") -> tuple[SceneConfig, NoiseConfig]:
    """Configs of ``preset`` (``"default"`` or ``"legacy"``) with ``KEY=VALUE`` overrides applied (``ValueError``
    on unknown keys or bad values)."""
    if preset not in ("default", "legacy"):
        raise ValueError(f"unknown preset {preset!r}; use 'default' or 'legacy'")
    scene, noise = (SceneConfig(), NoiseConfig()) if preset == "default" else (SceneConfig.legacy(),
                                                                              NoiseConfig.legacy())
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set needs KEY=VALUE, got {item!r}")
        value = yaml.safe_load(text)
        value = tuple(tuple(v) if isinstance(v, list) else v for v in value) if isinstance(value, list) else value
        target = scene if key in {f.name for f in dataclasses.fields(scene)} else noise
        if key not in {f.name for f in dataclasses.fields(target)}:
            raise ValueError(f"unknown config key {key!r}; see SceneConfig and NoiseConfig in flashsr.simulate")
        hint = typing.get_type_hints(type(target))[key]
        if not _fits(value, hint):
            raise ValueError(f"--set {item}: {key} must be {_type_name(hint)}, got {text!r}")
        if target is scene:
            scene = dataclasses.replace(scene, **{key: value})
        else:
            noise = dataclasses.replace(noise, **{key: value})
    return scene, noise


def _fits(value: Any, hint: Any) -> bool:
    """Whether a ``--set`` value (parsed YAML, lists as tuples) has the type of the config field's ``hint``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool or hint is str:
        return isinstance(value, hint)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is tuple and args:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(map(_fits, value, args))
    return True


def _type_name(hint: Any) -> str:
    """``float``, ``tuple[float, float]``, ...: how an error message names a field's type."""
    return hint.__name__ if isinstance(hint, type) else str(hint)


def _plain(value: Any) -> Any:
    """JSON-ready copy (tuples become lists) so that a stored manifest compares equal to a fresh one."""
    return json.loads(json.dumps(value))


def manifest(args: argparse.Namespace, scene: SceneConfig, noise: NoiseConfig) -> dict:
    """Everything that determines the output bytes (written as ``simulation.json``)."""
    return _plain({
        "flashsr_version": __version__, "sensor": get_sensor(args.sensor).to_dict(), "seed": args.seed,
        "frames": args.frames, "sequences": args.sequences, "labels": not args.no_labels,
        "scene_config": scene.to_dict(), "noise_config": noise.to_dict(),
        "format": "KITTI velodyne .bin: float32 x, y, z, intensity (0-1), sensor frame, metres; "
                  ".label: uint32 instance << 16 | SemanticKITTI class",
    })


def _check_folder(out: Path, wanted: dict) -> None:
    """Refuse (``FileExistsError``) a non-empty folder without a matching ``simulation.json``."""
    meta = out / "simulation.json"
    if meta.is_file():
        stored = json.loads(meta.read_text())
        if stored != wanted:
            diff = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))
            raise FileExistsError(f"{out} holds a simulation made with other arguments (differ: {', '.join(diff)});"
                                  " use another --out or the same arguments to resume")
    elif out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty and has no simulation.json; refusing to write into it")


def _complete(bin_path: Path, label_path: Path | None) -> bool:
    """A frame is complete when its files exist and agree on the point count (writes are atomic)."""
    if not bin_path.is_file() or bin_path.stat().st_size % 16:
        return False
    return label_path is None or (label_path.is_file() and label_path.stat().st_size * 4 == bin_path.stat().st_size)


def _kitti_poses(poses: list[np.ndarray]) -> str:
    """KITTI pose lines (:func:`flashsr.odometry.kitti_poses_text`) relative to the first pose."""
    first = np.linalg.inv(poses[0])
    return kitti_poses_text(np.stack([first @ p for p in poses]))


def run(args: argparse.Namespace) -> int:
    """Simulate ``args.sequences`` x ``args.frames`` scans into ``args.out``; returns the exit code."""
    out = Path(args.out)
    check_at_least("--frames", args.frames, 1)
    check_at_least("--sequences", args.sequences, 1)
    check_out_dir(out)
    sensor = load_sensor(args.sensor)
    try:
        scene_cfg, noise_cfg = _configs(args.set, getattr(args, "preset", "default"))
        wanted = manifest(args, scene_cfg, noise_cfg)
        _check_folder(out, wanted)
    except (ValueError, FileExistsError) as e:
        raise UsageError(str(e)) from None
    if not (out / "simulation.json").is_file():
        write_text_atomic(out / "simulation.json", json.dumps(wanted, indent=2) + "\n")
    written = 0
    with tqdm(total=args.sequences * args.frames, unit="scan", desc="simulate", disable=None) as bar:
        for seq in range(args.sequences):
            root = out / "sequences" / f"{seq:02d}"
            paths = [(root / "velodyne" / f"{f:06d}.bin",
                      None if args.no_labels else root / "labels" / f"{f:06d}.label") for f in range(args.frames)]
            todo = [f for f, (b, lab) in enumerate(paths) if not _complete(b, lab)]
            bar.update(args.frames - len(todo))
            if not todo and (root / "poses.txt").is_file() and (root / "times.txt").is_file():
                continue
            scene = generate_scene(scene_cfg, args.seed, seq, args.frames)
            sim = Simulator(sensor, scene, noise_cfg, seed=args.seed, sequence=seq)
            for frame in todo:
                scan = sim.scan(frame)
                bin_path, label_path = paths[frame]
                # an incomplete frame (interrupted between its two files) is rewritten; the bytes are the same
                write_scan(bin_path, scan.points, overwrite=True)
                if label_path is not None:
                    with atomic_write(label_path, overwrite=True) as f:
                        f.write(scan.labels.astype("<u4").tobytes())
                written += 1
                bar.update(1)
            for name, text in (("poses.txt", _kitti_poses([sim.sensor_pose(f) for f in range(args.frames)])),
                               ("times.txt", "".join(f"{f * FRAME_PERIOD_S:.6e}\n" for f in range(args.frames)))):
                if not (root / name).is_file():
                    write_text_atomic(root / name, text)
    skipped = args.sequences * args.frames - written
    print(f"written {written} scans to {out} ({skipped} already complete)")
    return 0
