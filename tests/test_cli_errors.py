"""Bad command lines, table-driven: every row runs one sub-command in-process (``flashsr.cli.main``) in a prepared
workspace and checks the exit code (2: refused before writing anything, 1: the work failed), exactly one line on
stderr naming the problem, no traceback, every input byte-identical afterwards and no output (partial, temporary
or complete) left behind. Then the cases that do some work: failures during it (exit 1), --debug, and Ctrl-C
(exit 130) with the resume of the interrupted command."""
from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from flashsr.cli import main
from flashsr.data.split import split_dataset

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "flashsr" / "weights" / "flash_tiny_sim.safetensors"


@functools.lru_cache(maxsize=1)
def _checkpoint_without_sensor() -> bytes:
    """The bytes of the shipped checkpoint with the 'sensor' key taken out of its metadata."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save

    with safe_open(str(CHECKPOINT), framework="pt") as f:
        meta = {k: v for k, v in (f.metadata() or {}).items() if k != "sensor"}
    return save(load_file(str(CHECKPOINT)), metadata=meta)


def _cloud(seed: int, n: int = 2000, columns: int = 4, fov: tuple[float, float] = (-24, 2)) -> np.ndarray:
    """A random cloud within elevations ``fov`` degrees (KITTI's HDL-64E by default; (-15, 15): a VLP-16's)."""
    rng = np.random.default_rng(seed)
    az, el = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(*fov, n))
    r = rng.uniform(3, 60, n)
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return np.concatenate([xyz, rng.random((n, columns - 3))], 1).astype(np.float32)


@pytest.fixture
def workspace(tmp_path, monkeypatch) -> Path:
    """Inputs of every row; the tests run with it as the current folder (relative paths in the rows)."""
    ws = tmp_path / "ws"
    ws.mkdir()
    _cloud(0).tofile(ws / "scan.bin")
    (ws / "picture.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(32))
    (ws / "bad_syntax.yaml").write_text("name: x\nbeams: [64,\n")
    (ws / "bad_key.yaml").write_text("name: x\nbeams: 64\nwidth: 1024\nfov_up_deg: 2\nfov_down_deg: -24\ncolour: 1\n")
    (ws / "bad_value.yaml").write_text("name: x\nbeams: -3\nwidth: 1024\nfov_up_deg: 2\nfov_down_deg: -24\n")
    (ws / "bad_type.yaml").write_text("name: x\nbeams: many\nwidth: 1024\nfov_up_deg: 2\nfov_down_deg: -24\n")
    (ws / "a_list.yaml").write_text("- 1\n- 2\n")
    (ws / "empty").mkdir()
    (ws / "notes.txt").write_text("not a folder\n")
    (ws / "existing.npy").write_bytes(b"earlier result")
    _cloud(4, n=2003, columns=5).tofile(ws / "five.bin")  # 5 float32 per point (VLP-16, Ouster, nuScenes .bin files)
    _cloud(5, fov=(-15, 15)).tofile(ws / "vlp16.bin")  # a scan of another sensor than the models'
    (ws / "earlier_eval").mkdir()
    (ws / "earlier_eval" / "summary.json").write_text("{}\n")
    (ws / "study_empty.yaml").write_text("base: flash_tiny_sim\nvariants: {a: {}}\ndata: empty\n")
    for drive in range(3):  # a plain dataset of three drives
        d = ws / "data" / f"drive{drive}"
        d.mkdir(parents=True)
        for i in range(2):
            _cloud(10 * drive + i).tofile(d / f"{i:06d}.bin")
    split_dataset(ws / "data", ws / "earlier_split", seed=0, fractions=(1 / 3, 1 / 3, 1 / 3))  # earlier results
    shutil.copyfile(CHECKPOINT, ws / "v.safetensors")
    bad = ws / "bad"  # one broken scan per file: each refused on its own (upsample: exit 2, one line)
    bad.mkdir()
    (bad / "short.bin").write_bytes(b"\x00" * 10)
    (bad / "empty.bin").write_bytes(b"")
    np.full((2000, 4), np.nan, np.float32).tofile(bad / "nan.bin")
    np.full((2000, 4), np.inf, np.float32).tofile(bad / "inf.bin")
    _cloud(6, n=10).tofile(bad / "ten.bin")
    (bad / "header.pcd").write_bytes(b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4\nDATA ascii\n1 2 3\n")
    (bad / "header.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nend_header\n")
    (ws / "earlier_run").mkdir()  # a training run's folder
    shutil.copyfile(CHECKPOINT, ws / "earlier_run" / "last.safetensors")
    (ws / "nosensor.safetensors").write_bytes(_checkpoint_without_sensor())
    os.symlink("v.safetensors", ws / "link.safetensors")
    os.link(ws / "v.safetensors", ws / "hard.pt")
    monkeypatch.chdir(ws)
    return ws


def snapshot(root: Path) -> dict[str, str]:
    """Every entry under ``root`` (hidden ones too): content hash, symlink target or 'dir'."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as e:  # argparse, or a verb that exits with a message
        code = e.code if isinstance(e.code, int) else 1
        if not isinstance(e.code, int) and e.code is not None:
            print(e.code, file=__import__("sys").stderr)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


NO_CUDA = "cuda" if not torch.cuda.is_available() else "cuda:99"
UPSAMPLE = ["upsample", "scan.bin", "-o", "u", "--model", "bilinear_skip"]
EVALUATE = ["evaluate", "--model", "bilinear_skip", "--data", "data", "--out", "e", "--device", "cpu"]
FIGURE = ["figure", "scan.bin", "--model", "bilinear_skip", "--out", "f.png"]
SIMULATE = ["simulate", "--frames", "1", "--out", "s"]
BENCH = ["benchmark", "--models", "bicubic", "--modes", "eager", "--mc-samples", "0", "--width", "256",
         "--warmup", "0"]

# (id, argv, exit code, text the one stderr line must contain)
ROWS = [
    # project
    ("project-missing", ["project", "nope.bin", "--out", "o.npy"], 2, "nope.bin"),
    ("project-png-scan", ["project", "picture.png", "--out", "o.npy"], 2, "not a scan file"),
    ("project-folder-scan", ["project", "empty", "--out", "o.npy"], 2, "is a folder"),
    ("project-unknown-sensor", ["project", "scan.bin", "--out", "o.npy", "--sensor", "banana"], 2, "unknown sensor"),
    ("project-missing-sensor-yaml", ["project", "scan.bin", "--out", "o.npy", "--sensor", "gone.yaml"], 2,
     "no such sensor file"),
    ("project-yaml-syntax", ["project", "scan.bin", "--out", "o.npy", "--sensor", "bad_syntax.yaml"], 2,
     "not valid YAML"),
    ("project-yaml-key", ["project", "scan.bin", "--out", "o.npy", "--sensor", "bad_key.yaml"], 2, "colour"),
    ("project-yaml-value", ["project", "scan.bin", "--out", "o.npy", "--sensor", "bad_value.yaml"], 2, "positive"),
    ("project-yaml-type", ["project", "scan.bin", "--out", "o.npy", "--sensor", "bad_type.yaml"], 2,
     "bad_type.yaml"),
    ("project-yaml-list", ["project", "scan.bin", "--out", "o.npy", "--sensor", "a_list.yaml"], 2, "mapping"),
    ("project-out-exists", ["project", "scan.bin", "--out", "existing.npy"], 2, "exists"),
    ("project-out-is-input", ["project", "scan.bin", "--out", "scan.bin", "--overwrite"], 2, "input"),
    ("project-out-folder", ["project", "scan.bin", "--out", "empty"], 2, "folder"),
    ("project-out-under-file", ["project", "scan.bin", "--out", "notes.txt/o.npy"], 2, "not a folder"),
    ("project-out-format", ["project", "scan.bin", "--out", "o.txt"], 2, "use .npy or .png"),
    ("project-columns", ["project", "scan.bin", "--out", "o.npy", "--columns", "0"], 2, "--columns"),
    # prepare
    ("prepare-missing", ["prepare", "nope", "--out", "p"], 2, "nope"),
    ("prepare-png", ["prepare", "picture.png", "--out", "p"], 2, "not a scan file"),
    ("prepare-empty-folder", ["prepare", "empty", "--out", "p"], 2, "no scan files"),
    ("prepare-unknown-sensor", ["prepare", "data", "--out", "p", "--sensor", "banana"], 2, "unknown sensor"),
    ("prepare-yaml-syntax", ["prepare", "data", "--out", "p", "--sensor", "bad_syntax.yaml"], 2, "not valid YAML"),
    ("prepare-yaml-value", ["prepare", "data", "--out", "p", "--sensor", "bad_value.yaml"], 2, "positive"),
    ("prepare-out-file", ["prepare", "data", "--out", "notes.txt"], 2, "not a folder"),
    # split
    ("split-missing", ["split", "nope", "--out", "s"], 2, "nope"),
    ("split-png", ["split", "picture.png", "--out", "s"], 2, "not a scan file"),
    ("split-empty-folder", ["split", "empty", "--out", "s"], 2, "no scan files"),
    ("split-out-file", ["split", "data", "--out", "notes.txt"], 2, "not a folder"),
    ("split-earlier-results", ["split", "data", "--out", "earlier_split", "--seed", "5"], 2, "--overwrite"),
    ("split-fractions", ["split", "data", "--out", "s", "--fractions", "0.5", "0.5", "0.5"], 2, "fractions"),
    ("split-too-few-drives", ["split", "data/drive0", "--out", "s"], 2, "at least one group per split"),
    # export
    ("export-over-input", ["export", "--model", "v.safetensors", "--format", "torchscript", "--out", "v.safetensors",
                           "--overwrite"], 2, "input model"),
    ("export-over-symlinked-input", ["export", "--model", "v.safetensors", "--format", "torchscript", "--out",
                                     "link.safetensors", "--overwrite"], 2, "input model"),
    ("export-over-hard-linked-input", ["export", "--model", "v.safetensors", "--format", "torchscript", "--out",
                                       "hard.pt", "--overwrite"], 2, "input model"),
    ("export-via-symlinked-model", ["export", "--model", "link.safetensors", "--format", "torchscript", "--out",
                                    "v.safetensors", "--overwrite"], 2, "input model"),
    ("export-height-0", ["export", "--model", "v.safetensors", "--format", "torchscript", "--height", "0"], 2,
     "--height"),
    ("export-width-7", ["export", "--model", "v.safetensors", "--format", "torchscript", "--width", "7"], 2,
     "16x7"),
    ("export-out-folder", ["export", "--model", "v.safetensors", "--format", "torchscript", "--out", "empty"], 2,
     "directory"),
    ("export-missing-model", ["export", "--model", "gone.safetensors", "--format", "torchscript", "--out", "g.pt"],
     2, "gone.safetensors"),
    ("export-not-a-checkpoint", ["export", "--model", "notes.txt", "--format", "torchscript", "--out", "n.pt"], 2,
     "notes.txt"),
    # benchmark
    ("benchmark-repeats-0", BENCH + ["--repeats", "0"], 2, "repeats"),
    ("benchmark-batch-0", BENCH + ["--repeats", "1", "--batch", "0"], 2, "batch"),
    ("benchmark-device-banana", BENCH + ["--repeats", "1", "--device", "banana"], 2, "banana"),
    ("benchmark-device-no-cuda", BENCH + ["--repeats", "1", "--device", NO_CUDA], 2, NO_CUDA),
    ("benchmark-threads-0", BENCH + ["--repeats", "1", "--threads", "0"], 2, "threads"),
    ("benchmark-json-folder", BENCH + ["--repeats", "1", "--json", "empty"], 2, "--json empty: is a folder"),
    # upsample
    *[(f"upsample-{name}", UPSAMPLE + extra, 2, needle) for name, extra, needle in [
        ("batch-0", ["--batch", "0"], "--batch must be >= 1"),
        ("batch-negative", ["--batch", "-2"], "--batch must be >= 1"),
        ("workers-negative", ["--workers", "-1"], "--workers must be >= 0"),
        ("mc-negative", ["--mc-samples", "-1"], "--mc-samples must be >= 0"),
        ("mc-without-dropout", ["--mc-samples", "3"], "no dropout layer"),
        ("drop-beams-2", ["--drop-beams", "2"], "--drop-beams 2: bilinear_skip up-samples by 4"),
        ("drop-beams-0", ["--drop-beams", "0"], "--drop-beams 0: bilinear_skip up-samples by 4"),
        ("device-banana", ["--device", "banana"], "--device banana"),
        ("device-no-cuda", ["--device", NO_CUDA], NO_CUDA),
        ("columns-2", ["--columns", "2"], "--columns"),
        ("write-std-without-mc", ["--write-std"], "--write-std"),
        ("out-file", ["-o", "notes.txt"], "not a folder"),
        ("model-png", ["--model", "picture.png"], "--model picture.png"),
        ("model-untrained", ["--model", "tulip"], "no shipped weights"),
        ("model-sensor-mismatch", ["--model", "v.safetensors", "--sensor", "vlp16"], "trained for sensor"),
        ("model-without-sensor", ["--model", "nosensor.safetensors"], "nosensor.safetensors: no 'sensor' in its metadata"),
        ("unknown-sensor", ["--sensor", "banana"], "unknown sensor"),
    ]],
    # one bad scan, refused before anything is written: its name and the cause, nothing about "the others"
    *[(f"upsample-one-bad-scan-{name}", ["upsample", *files, "-o", "u", "--model", "bilinear_skip", *extra], 2,
       needle) for name, files, extra, needle in [
        ("wrong-size", ["bad/short.bin"], [], "bad/short.bin: size 10 bytes"),
        ("empty", ["bad/empty.bin"], [], "bad/empty.bin: file is empty"),
        ("all-nan", ["bad/nan.bin"], [], "bad/nan.bin: "),
        ("all-inf", ["bad/inf.bin"], [], "bad/inf.bin: "),
        ("ten-points", ["bad/ten.bin"], [], "bad/ten.bin: only 10 points: too few"),
        ("pcd-header", ["bad/header.pcd"], [], "bad/header.pcd: "),
        ("ply-header", ["bad/header.ply"], [], "bad/header.ply: "),
        ("wrong-columns", ["five.bin"], [], "five.bin: "),
        ("wrong-columns-given", ["scan.bin"], ["--columns", "5"], "scan.bin: "),
        ("two-bad", ["bad/short.bin", "bad/empty.bin"], [], "none of the 2 scan(s)"),
    ]],
    ("upsample-missing-input", ["upsample", "nope.bin", "-o", "u", "--model", "bilinear_skip"], 2, "nope.bin"),
    ("upsample-over-input", ["upsample", "scan.bin", "-o", ".", "--model", "bilinear_skip"], 2,
     "would replace an input"),
    # evaluate
    *[(f"evaluate-{name}", EVALUATE + extra, 2, needle) for name, extra, needle in [
        ("limit-negative", ["--limit", "-1"], "--limit must be >= 1"),
        ("limit-0", ["--limit", "0"], "--limit must be >= 1"),
        ("workers-negative", ["--workers", "-1"], "--workers must be >= 0"),
        ("out-file", ["--out", "notes.txt"], "not a folder"),
        ("earlier-results", ["--out", "earlier_eval"], "--overwrite"),
        ("device-banana", ["--device", "banana"], "--device banana"),
        ("device-no-cuda", ["--device", NO_CUDA], NO_CUDA),
        ("mc-negative", ["--mc-samples", "-1"], "--mc-samples must be >= 0"),
        ("mc-without-dropout", ["--mc-samples", "3"], "no dropout layer"),
        ("columns-2", ["--columns", "2"], "--columns"),
        ("model-nosuch", ["--model", "nosuch"], "--model nosuch"),
        ("model-untrained", ["--model", "flash"], "no shipped weights"),
        ("model-sensor-mismatch", ["--model", "v.safetensors", "--sensor", "vlp16"], "trained for sensor"),
        ("empty-data", ["--data", "empty"], "no scan files"),
        ("missing-data", ["--data", "nope"], "nope"),
        ("bad-bins", ["--bins", "far:60:30"], "--bins"),
    ]],
    # figure
    *[(f"figure-{name}", FIGURE + extra, 2, needle) for name, extra, needle in [
        ("out-txt", ["--out", "f.txt"], "unknown figure format '.txt'"),
        ("out-exists", ["--out", "picture.png"], "exists; pass --overwrite"),
        ("out-is-input", ["--out", "scan.bin", "--overwrite"], "input scan"),
        ("error-max-negative", ["--error-max", "-1"], "--error-max must be > 0"),
        ("mc-negative", ["--mc-samples", "-1"], "--mc-samples must be >= 0"),
        ("device-banana", ["--device", "banana"], "--device banana"),
        ("model-nosuch", ["--model", "nosuch"], "--model nosuch"),
    ]],
    ("figure-five-columns", ["figure", "five.bin", "--model", "bilinear_skip", "--out", "f.png"], 2,
     "pass --columns 5"),
    ("figure-other-sensors-scan", ["figure", "vlp16.bin", "--model", "bilinear_skip", "--out", "f.png"], 2,
     "outside the vertical field of view of sensor kitti-tulip"),
    # train
    ("train-config-png", ["train", "--config", "picture.png"], 2, "not a text file"),
    ("train-config-missing", ["train", "--config", "nope.yaml"], 2, "nope.yaml"),
    ("train-device-banana", ["train", "--config", "flash_tiny_sim", "train.device=banana", "train.out_dir=t"], 2,
     "train.device"),
    ("train-device-no-cuda", ["train", "--config", "flash_tiny_sim", f"train.device={NO_CUDA}",
                              "train.out_dir=t"], 2, NO_CUDA),
    ("train-batch-over-frames", ["train", "--config", "flash_tiny_sim", "data.root=data", "data.simulate=null",
                                 "data.split=[0.34,0.33,0.33]", "train.out_dir=t"], 2,
     "2 training frame(s) make no batch of data.batch_size=8"),
    ("train-resume-without-run", ["train", "--config", "flash_tiny_sim", "--resume", "train.out_dir=t"], 2,
     "--resume: t holds no last.safetensors"),
    ("train-resume-empty-folder", ["train", "--config", "flash_tiny_sim", "--resume", "train.out_dir=empty"], 2,
     "--resume: empty holds no last.safetensors"),
    ("train-over-earlier-run", ["train", "--config", "flash_tiny_sim", "train.out_dir=earlier_run"], 2,
     "earlier_run already holds a run; pass --resume"),
    # simulate
    ("simulate-set-type", SIMULATE + ["--set", "street_width_m=abc"], 2, "street_width_m must be float"),
    ("simulate-set-tuple", SIMULATE + ["--set", "setback_m=[1,x]"], 2, "setback_m must be tuple"),
    ("simulate-set-unknown", SIMULATE + ["--set", "colour=1"], 2, "unknown config key"),
    ("simulate-frames-0", ["simulate", "--frames", "0", "--out", "s"], 2, "--frames"),
    ("simulate-out-file", ["simulate", "--frames", "1", "--out", "notes.txt"], 2, "not a folder"),
    ("simulate-unknown-sensor", SIMULATE + ["--sensor", "banana"], 2, "unknown sensor"),
    # study (the order docs/training.md gives: FILE --out DIR key=value)
    ("study-empty-data", ["study", "study_empty.yaml", "--out", "so", "train.epochs=3"], 2, "no scan files"),
    ("study-missing-file", ["study", "nope.yaml", "--out", "so"], 2, "nope.yaml"),
    ("study-out-file", ["study", "study_empty.yaml", "--out", "notes.txt"], 2, "not a folder"),
    # demo
    ("demo-model-nosuch", ["demo", "--model", "nosuch", "--out", "d"], 2, "--model nosuch"),
    ("demo-model-untrained", ["demo", "--model", "tulip", "--out", "d"], 2, "no shipped weights"),
    ("demo-out-file", ["demo", "--out", "notes.txt"], 2, "not a folder"),
    ("demo-frames-0", ["demo", "--frames", "0", "--out", "d"], 2, "--frames"),
    # models
    ("models-no-match", ["models", "nosuch*"], 2, "nosuch*"),
    # the command line itself: one line too, not argparse's usage block
    ("unknown-verb", ["banana"], 2, "invalid choice: 'banana'"),
    ("bad-int", UPSAMPLE + ["--batch", "abc"], 2, "--batch: invalid int value: 'abc'"),
    ("missing-option", ["evaluate", "--data", "data"], 2, "the following arguments are required: --out"),
    ("unknown-option", UPSAMPLE + ["--colour", "red"], 2, "unrecognized arguments: --colour red"),
]


@pytest.mark.parametrize("argv,code,needle", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_command_line(workspace, capsys, argv, code, needle):
    before = snapshot(workspace)
    rc, out, err = run_cli(argv, capsys)
    assert rc == code, (rc, out, err)
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and needle in lines[0], lines[0]
    assert snapshot(workspace) == before  # inputs untouched, nothing written (no partial or temporary files)


def test_upsample_into_a_read_only_folder_is_refused_before_any_work(workspace, capsys, monkeypatch):
    """-o an existing folder this user cannot write: exit 2 and one line naming it, before the model runs (not a
    'cannot write' per scan after computing them all). Root ignores permission bits, so there ``os.access`` is
    made to answer for the folder as the bits (0o555) say it would for any other user."""
    ro = workspace / "readonly"
    ro.mkdir()
    ro.chmod(0o555)
    if os.access(ro, os.W_OK):  # running as root: the check sees what a normal user would
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda path, mode, **kw: (
            not mode & os.W_OK if Path(path).resolve() == ro.resolve() else real_access(path, mode, **kw)))
    try:
        before = snapshot(workspace)
        rc, out, err = run_cli(["upsample", "scan.bin", "-o", "readonly", "--model", "bilinear_skip",
                                 "--drop-beams", "4"], capsys)
        assert rc == 2 and err.splitlines() == ["error: --out readonly: is not writable"], (rc, out, err)
        assert snapshot(workspace) == before
    finally:
        ro.chmod(0o755)


def test_project_into_a_read_only_folder_is_refused(workspace, capsys, monkeypatch):
    """--out a file in a folder this user cannot write: exit 2 naming the folder (the output-path check every verb
    shares), not a failed write (exit 1). As root, ``os.access`` answers as the bits say for another user."""
    ro = workspace / "readonly"
    ro.mkdir()
    ro.chmod(0o555)
    if os.access(ro, os.W_OK):
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda path, mode, **kw: (
            not mode & os.W_OK if Path(path).resolve() == ro.resolve() else real_access(path, mode, **kw)))
    try:
        before = snapshot(workspace)
        rc, out, err = run_cli(["project", "scan.bin", "--out", "readonly/x.npy"], capsys)
        assert rc == 2 and err.splitlines() == ["error: --out readonly/x.npy: readonly is not writable"], (rc, err)
        assert snapshot(workspace) == before
    finally:
        ro.chmod(0o755)


def test_prepare_corrupt_scans_fail_the_work(workspace, capsys):
    """Exit 1 when scans fail during the work: the others are written, one stderr line points at the report."""
    (workspace / "data" / "drive1" / "000001.bin").write_bytes(b"\x00" * 10)
    before = snapshot(workspace)
    rc, out, err = run_cli(["prepare", "data", "--out", "p"], capsys)
    assert rc == 1 and "Traceback" not in err
    assert len(err.splitlines()) == 1 and "1 of 6 scan(s) failed" in err and "prepare_report.json" in err
    assert "not a multiple" in out  # the per-scan reasons on stdout
    after = snapshot(workspace)
    assert {k: v for k, v in after.items() if k != "p" and not k.startswith("p/")} == before
    assert sorted(k for k in after if k.startswith("p/")) == sorted(
        ["p/prepare.json", "p/prepare_report.json"] + [f"p/drive{d}" for d in range(3)]
        + [f"p/drive{d}/{i:06d}.npy" for d in range(3) for i in range(2) if (d, i) != (1, 1)])


def test_project_write_failure_is_exit_1(workspace, capsys, monkeypatch):
    import flashsr.commands.project as project

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(project, "atomic_write", full_disk)
    before = snapshot(workspace)
    rc, _, err = run_cli(["project", "scan.bin", "--out", "o.npy"], capsys)
    assert rc == 1 and err.splitlines() == ["error: o.npy: cannot write (No space left on device)"]
    assert snapshot(workspace) == before


def test_split_overwrite_replaces_earlier_results(workspace, capsys):
    old = (workspace / "earlier_split" / "split.json").read_text()
    rc, _, err = run_cli(["split", "data", "--out", "earlier_split", "--seed", "5", "--overwrite"], capsys)
    assert rc == 0, err
    new = (workspace / "earlier_split" / "split.json").read_text()
    assert new != old and '"seed": 5' in new
    assert sorted(p.name for p in (workspace / "earlier_split").iterdir()) == [
        "split.json", "test.txt", "train.txt", "val.txt"]  # no temporary files left


def test_prepare_writes_scans_that_share_a_frame_name(workspace, capsys):
    """``scan.bin`` and ``scan.pcd.bin`` in one folder are two frames: both written, under distinct names."""
    both = workspace / "both" / "d"
    both.mkdir(parents=True)
    _cloud(1).tofile(both / "scan.bin")
    _cloud(2, columns=5).tofile(both / "scan.pcd.bin")
    _cloud(3).tofile(both / "other.bin")
    rc, out, err = run_cli(["prepare", "both", "--out", "p"], capsys)
    assert rc == 0 and err == "" and "written 3, already there 0, failed 0" in out
    names = sorted(p.name for p in (workspace / "p" / "d").iterdir())
    assert names == ["other.npy", "scan.bin.npy", "scan.pcd.bin.npy"]
    a, b = (np.load(workspace / "p" / "d" / n) for n in ("scan.bin.npy", "scan.pcd.bin.npy"))
    assert not np.array_equal(a, b)  # each from its own scan
    rc, out, _ = run_cli(["prepare", "both", "--out", "p"], capsys)
    assert rc == 0 and "written 0, already there 3, failed 0" in out


def test_evaluate_goes_on_after_unreadable_scans(workspace, capsys):
    """A corrupt scan and another sensor's scan among good ones: both listed on stdout, the others scored and
    written, one line on stderr, exit 1."""
    (workspace / "data" / "drive1" / "000002.bin").write_bytes(b"\x00" * 10)
    shutil.copyfile(workspace / "vlp16.bin", workspace / "data" / "drive2" / "000002.bin")
    rc, out, err = run_cli(EVALUATE, capsys)
    assert rc == 1 and err.splitlines() == [
        "error: 2 of 8 scan(s) could not be scored (listed above); the table holds the other 6"], err
    assert "skipped data/drive1/000002.bin: size 10 bytes" in out
    assert "skipped data/drive2/000002.bin: " in out and "outside the vertical field of view" in out
    summary = json.loads((workspace / "e" / "summary.json").read_text())
    # failures are named as the frames of metrics.csv: relative to --data
    assert summary["n_frames"] == 6 and sorted(summary["failed"]) == ["drive1/000002.bin", "drive2/000002.bin"]
    rc, _, err = run_cli(EVALUATE + ["--overwrite", "--limit", "2"], capsys)  # --overwrite replaces them
    assert rc == 0 and json.loads((workspace / "e" / "summary.json").read_text())["n_frames"] == 2, err


def test_evaluate_does_not_score_a_scan_that_upsample_refuses(workspace, capsys):
    """A 10-point scan among good ones is refused by evaluate as by upsample, not scored (it used to move the
    folder's mean MAE from about 1.03 m to 0.77 m)."""
    scan = np.fromfile(workspace / "data" / "drive1" / "000000.bin", np.float32).reshape(-1, 4)
    scan[:10].tofile(workspace / "data" / "drive1" / "000002.bin")
    rc, out, err = run_cli(EVALUATE, capsys)
    assert rc == 1 and "skipped data/drive1/000002.bin: only 10 points: too few" in out, (out, err)
    assert sorted(json.loads((workspace / "e" / "summary.json").read_text())["failed"]) == ["drive1/000002.bin"]


@pytest.mark.real
def test_five_column_real_scans_are_scored_with_columns(real_data, tmp_path, capsys):
    """VLP-16 .bin files hold 5 float32 per point: --columns 5 (and the sensor) scores them; a KITTI model is
    refused for them (--sensor vlp16: exit 2), and without --sensor the scans do not fit its sensor (exit 1)."""
    data = real_data / "velodyne-vlp16"
    argv = ["evaluate", "--model", "bilinear_skip", "--data", str(data), "--device", "cpu", "--columns", "5"]
    rc, out, err = run_cli(argv + ["--sensor", "vlp16", "--out", str(tmp_path / "ok")], capsys)
    assert rc == 0 and "vlp16" in (tmp_path / "ok" / "table.md").read_text(), err
    rc, _, err = run_cli(argv + ["--model", "flash_small", "--sensor", "vlp16", "--out", str(tmp_path / "a")],
                         capsys)
    assert rc == 2 and "was trained for sensor kitti-tulip" in err and len(err.splitlines()) == 1, err
    rc, out, err = run_cli(argv + ["--model", "flash_small", "--out", str(tmp_path / "b")], capsys)
    assert rc == 1 and len(err.splitlines()) == 1 and "none of the 2 scan(s) could be scored" in err, err
    assert out.count("outside the vertical field of view of sensor kitti-tulip") == 2
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_simulate_refused_set_leaves_nothing_for_the_corrected_retry(workspace, capsys):
    rc, _, err = run_cli(SIMULATE + ["--sequences", "1", "--set", "street_width_m=abc"], capsys)
    assert rc == 2 and not (workspace / "s").exists(), err
    rc, out, err = run_cli(SIMULATE + ["--sequences", "1", "--set", "street_width_m=12"], capsys)
    assert rc == 0 and "written 1 scans" in out, err


def test_first_line_is_the_one_cause_helper():
    """The one helper that quotes a cause (errors.first_line): a first sentence where asked (torch's paragraphs),
    several arguments joined as words rather than a tuple, a KeyError without quotes, a header joined with its
    first detail."""
    from flashsr.errors import first_line

    assert first_line(RuntimeError("Weights only load failed. Re-running it may work.\nmore"), sentence=True) \
        == "Weights only load failed"
    assert first_line(Exception("truncated", "at byte 12")) == "truncated at byte 12"
    assert first_line(OSError(2, "No such file or directory")) == "[Errno 2] No such file or directory"
    assert first_line(KeyError("beams")) == "beams" and first_line(ValueError()) == "ValueError"
    assert first_line(ValueError("Issues:\n  bad serial\n  bad mode")) == "Issues: bad serial"


def test_debug_prints_the_traceback_too(workspace, capsys, monkeypatch):
    rc, _, err = run_cli(["--debug", "models", "nosuch"], capsys)
    assert rc == 2 and "Traceback" in err and err.splitlines()[-1].startswith("error: no registered or shipped model")
    monkeypatch.setenv("FLASHSR_DEBUG", "1")
    rc, _, err = run_cli(["models", "nosuch"], capsys)
    assert rc == 2 and "Traceback" in err


def test_stop_signals_exit_as_the_shell_reports_them():
    """Ctrl-C 130; a stop signal turned into an interrupt (flashsr stream) 128 + its number, named in the line."""
    from flashsr.errors import Stopped, error_line, exit_code

    assert exit_code(KeyboardInterrupt()) == 130
    assert (exit_code(Stopped(signal.SIGTERM)), exit_code(Stopped(signal.SIGHUP))) == (143, 129)
    assert error_line(Stopped(signal.SIGTERM)).startswith("stopped by SIGTERM; finished outputs are kept")


def test_stop_signals_raise_in_the_main_thread_and_wait_while_held():
    from flashsr.errors import Stopped, stop_signals

    before = signal.getsignal(signal.SIGTERM)
    with stop_signals() as stop:
        with pytest.raises(Stopped) as raised:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises before this ends
        assert raised.value.signum == signal.SIGTERM
        finished = []
        with pytest.raises(Stopped) as raised:
            with stop.held():
                os.kill(os.getpid(), signal.SIGHUP)
                os.kill(os.getpid(), signal.SIGINT)  # held too; the first signal is the one raised
                time.sleep(0.05)
                finished.append(True)
        assert finished and raised.value.signum == signal.SIGHUP
    assert signal.getsignal(signal.SIGTERM) is before


def _sigint_as_a_terminal_gives_it() -> None:
    """In the child before exec: SIGINT unblocked and at its default, as a shell starts a command. A child
    inherits a blocked or ignored SIGINT from the test process (in the full suite some library thread state left
    it so: the child then finished every scan and exited 0), and Python installs no KeyboardInterrupt for it."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    signal.signal(signal.SIGINT, signal.SIG_DFL)


#: hard links to one scan: enough that the run outlasts the moment its first output appears by seconds
N_SCANS = 100


@pytest.mark.slow
def test_ctrl_c_ends_with_one_line_and_a_rerun_resumes(tmp_path):
    """SIGINT in the middle of an upsample: exit 130, one stderr line, only complete outputs (no temporary
    files); the rerun keeps them, skips them and writes the rest."""
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    _cloud(7, n=120_000).tofile(src / "000000.bin")
    for i in range(1, N_SCANS):
        os.link(src / "000000.bin", src / f"{i:06d}.bin")
    before = snapshot(src)
    cmd = [sys.executable, "-m", "flashsr.cli", "upsample", str(src), "-o", str(out), "--model", "bilinear_skip",
           "--batch", "1", "--drop-beams", "4"]  # a random cloud has points on every row: a high-res scan
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=_sigint_as_a_terminal_gives_it)
    deadline = time.monotonic() + 120
    while child.poll() is None and not any(out.glob("*.bin")) and time.monotonic() < deadline:
        time.sleep(0.01)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=60)
    assert child.returncode == 130, err
    assert err.splitlines() == ["error: interrupted (Ctrl-C); finished outputs are kept, unfinished ones were not "
                                "written"]
    kept = {p.name: p.read_bytes() for p in out.iterdir()}
    assert kept and len(kept) < N_SCANS and not [n for n in kept if n.startswith(".")]  # no partial (temporary) file
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"written {N_SCANS - len(kept)}, skipped {len(kept)} existing, failed 0" in rerun.stdout
    assert {n: (out / n).read_bytes() for n in kept} == kept
    assert len({p.read_bytes() for p in out.iterdir()}) == 1  # one input, many names: every output complete
    assert snapshot(src) == before


# ------------------------------------------------------------------ sensor captures, ROS bags and live streams
@pytest.fixture
def sensor_workspace(real_data, tmp_path, monkeypatch) -> Path:
    """Copies of real captures and a real bag, and broken ones, as the current folder."""
    ws = tmp_path / "sws"
    ws.mkdir()
    pcap = real_data / "pcap"
    shutil.copy(pcap / "velodyne_example.pcap", ws / "vlp16.pcap")
    shutil.copy(pcap / "velodyne_vlp16.pcap", ws / "wrong_id.pcap")  # HDL-32E product id, VLP-16 packets
    shutil.copy(pcap / "ouster_example.pcap", ws / "os64.pcap")
    (ws / "os64_no_metadata").mkdir()
    shutil.copy(pcap / "ouster_example.pcap", ws / "os64_no_metadata" / "capture.pcap")
    shutil.copy(pcap / "ouster_example.json", ws / "os64.json")
    data = (pcap / "velodyne_example.pcap").read_bytes()
    (ws / "truncated.pcap").write_bytes(data[: len(data) // 2 + 7])
    (ws / "text.pcap").write_text("not a capture\n")
    shutil.copytree(real_data / "rosbag" / "nebula_vlp16", ws / "vlp16_bag")
    (ws / "vlp16_no_metadata").mkdir()  # the .db3 (and the stray .pcd beside it) without its metadata.yaml
    for f in (real_data / "rosbag" / "nebula_vlp16").iterdir():
        if f.name != "metadata.yaml":
            shutil.copyfile(f, ws / "vlp16_no_metadata" / f.name)
    shutil.copy(real_data / "rosbag" / "embag_luminar_test.bag", ws / "luminar.bag")
    shutil.copy(pcap / "OS-1-128_v2.3.0_1024x10.json", ws / "os128.json")  # another sensor's metadata
    (ws / "incomplete.json").write_text('{"a": 1}')  # the SDK's error: a heading line ending in ':', then details
    (ws / "garbled_start.pcap").write_bytes(data[:24] + bytes(5000) + data[24:])  # no packet before the corruption
    (ws / "earlier.mcap").write_bytes(b"an earlier recording")
    (ws / "link.mcap").symlink_to("vlp16.pcap")
    monkeypatch.chdir(ws)
    return ws


SENSOR_CASES = [
    ("upsample-capture-model-of-another-sensor", ["upsample", "vlp16.pcap", "-o", "o", "--model", "flash_small"],
     2, "trained for sensor kitti-tulip"),
    ("upsample-capture-full-res-needs-drop-beams", ["upsample", "os64.pcap", "-o", "o", "--model",
                                                   "tulip_tiny_os1-64"], 2, "add --drop-beams 4"),
    ("upsample-capture-truncated", ["upsample", "truncated.pcap", "-o", "o", "--model", "bilinear_skip"], 2,
     "truncated"),
    ("upsample-capture-not-a-pcap", ["upsample", "text.pcap", "-o", "o", "--model", "bilinear_skip"], 2,
     "not a pcap file"),
    ("upsample-capture-wrong-product-id", ["upsample", "wrong_id.pcap", "-o", "o", "--model", "bilinear_skip"], 2,
     "--sensor vlp16"),
    ("upsample-capture-no-metadata", ["upsample", "os64_no_metadata/capture.pcap", "-o", "o", "--model",
                                      "bilinear_skip"], 2, "metadata"),
    ("upsample-capture-other-sensors-metadata", ["upsample", "os64.pcap", "--metadata", "os128.json", "-o", "o",
                                                 "--model", "bilinear_skip"], 2,
     "os64.pcap: metadata os128.json does not fit the capture: it describes lidar packets of 8448 bytes"),
    ("upsample-capture-incomplete-metadata", ["upsample", "os64.pcap", "--metadata", "incomplete.json", "-o", "o",
                                              "--model", "bilinear_skip"], 2,
     "Critical Metadata Issues Exist: $.lidar_data_format.columns_per_frame: Missing field"),
    ("upsample-capture-corrupt-before-any-packet", ["upsample", "garbled_start.pcap", "-o", "o", "--model",
                                                    "bilinear_skip"], 2,
     "garbled_start.pcap: corrupt record at byte offset 24 (not a pcap record header"),
    ("upsample-captures-with-scans", ["upsample", "vlp16.pcap", "os64.json", "-o", "o", "--model",
                                      "bilinear_skip"], 2, "separate runs"),
    ("upsample-bag-no-such-topic", ["upsample", "vlp16_bag", "--topic", "/nope", "-o", "o", "--model",
                                    "bilinear_skip"], 2, "/velodyne_packets"),
    ("upsample-bag-onto-itself", ["upsample", "vlp16_bag", "-o", "vlp16_bag", "--model", "bilinear_skip"], 2,
     "vlp16_bag"),
    ("upsample-bag-without-metadata", ["upsample", "vlp16_no_metadata", "-o", "o", "--model", "bilinear_skip"], 2,
     "1673400471837873222_0.db3: a ROS 2 bag without its metadata.yaml"),
    ("upsample-bag-db3-without-metadata", ["upsample", "vlp16_no_metadata/1673400471837873222_0.db3", "-o", "o",
                                           "--model", "bilinear_skip"], 2, "ros2 bag reindex vlp16_no_metadata"),
    ("upsample-bag-without-rings", ["upsample", "luminar.bag", "--topic", "/luminar_pointcloud", "-o", "o.bag",
                                    "--model", "bilinear_skip"], 2, "no beam table"),
    ("upsample-bag-model-of-another-sensor", ["upsample", "vlp16_bag", "-o", "o", "--model", "flash_small"], 2,
     "trained for sensor kitti-tulip"),
    ("evaluate-capture-model-of-another-sensor", ["evaluate", "--model", "flash_small", "--data", "os64.pcap",
                                                 "--out", "e"], 2, "trained for sensor kitti-tulip"),
    ("evaluate-truncated-capture", ["evaluate", "--model", "bilinear_skip", "--data", "truncated.pcap", "--out",
                                    "e"], 2, "truncated"),
    ("prepare-truncated-capture", ["prepare", "truncated.pcap", "--out", "p"], 2, "truncated"),
    ("figure-rotation-not-there", ["figure", "vlp16.pcap", "--rotation", "3", "--model", "bilinear_skip", "--out",
                                   "f.png"], 2, "1 complete rotation(s)"),
    ("stream-unknown-sensor", ["stream", "--pcap", "vlp16.pcap", "--sensor", "banana", "--mcap", "s.mcap"], 2,
     "--sensor banana"),
    ("stream-truncated-pcap", ["stream", "--pcap", "truncated.pcap", "--mcap", "s.mcap"], 2, "truncated"),
    ("stream-no-output", ["stream", "--pcap", "vlp16.pcap"], 2, "--mcap"),
    ("stream-udp-port-too-large", ["stream", "--udp", "70000", "--mcap", "s.mcap"], 2, "--udp 70000"),
    ("stream-udp-port-negative", ["stream", "--udp", "-5", "--mcap", "s.mcap"], 2, "--udp -5"),
    ("stream-bad-device", ["stream", "--udp", "0", "--mcap", "s.mcap", "--device", "tpu"], 2, "tpu"),
    ("stream-existing-mcap", ["stream", "--pcap", "vlp16.pcap", "--mcap", "earlier.mcap"], 2, "earlier.mcap"),
    # an output that is an input: refused before --overwrite is looked at (paths compared resolved, links followed)
    ("stream-mcap-is-the-pcap", ["stream", "--pcap", "vlp16.pcap", "--mcap", "vlp16.pcap"], 2,
     "--mcap vlp16.pcap: is the input --pcap vlp16.pcap"),
    ("stream-mcap-is-the-pcap-overwrite", ["stream", "--pcap", "vlp16.pcap", "--mcap", "vlp16.pcap", "--overwrite"],
     2, "is the input --pcap"),
    ("stream-mcap-is-the-pcap-spelt-otherwise", ["stream", "--pcap", "vlp16.pcap", "--mcap", "../sws/vlp16.pcap",
                                                 "--overwrite"], 2, "is the input --pcap"),
    ("stream-mcap-links-to-the-pcap", ["stream", "--pcap", "vlp16.pcap", "--mcap", "link.mcap", "--overwrite"], 2,
     "is the input --pcap"),
    ("stream-mcap-is-the-metadata", ["stream", "--pcap", "os64.pcap", "--metadata", "os64.json", "--mcap",
                                     "os64.json", "--overwrite"], 2, "is the input --metadata os64.json"),
    ("stream-mcap-is-the-metadata-found", ["stream", "--pcap", "os64.pcap", "--mcap", "os64.json", "--overwrite"],
     2, "is the input --metadata os64.json"),
    ("stream-pcap-other-sensors-metadata", ["stream", "--pcap", "os64.pcap", "--metadata", "os128.json", "--mcap",
                                            "s.mcap"], 2, "metadata os128.json does not fit the capture"),
    ("stream-ouster-without-metadata", ["stream", "--pcap", "os64_no_metadata/capture.pcap", "--mcap", "s.mcap"],
     2, "metadata"),
]


@pytest.mark.parametrize("argv, code, needle", [c[1:] for c in SENSOR_CASES], ids=[c[0] for c in SENSOR_CASES])
def test_bad_sensor_command_line(sensor_workspace, capsys, argv, code, needle):
    before = snapshot(sensor_workspace)
    rc, out, err = run_cli(argv, capsys)
    assert rc == code, (rc, out, err)
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if not line.startswith("stream: ")]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and needle in lines[0], lines[0]
    assert snapshot(sensor_workspace) == before


def _record_offsets(data: bytes) -> list[int]:
    """Byte offsets of the record headers of a little-endian classic pcap."""
    offsets, at = [], 24
    while at < len(data):
        offsets.append(at)
        at += 16 + int.from_bytes(data[at + 8:at + 12], "little")
    return offsets


def test_upsample_capture_with_corrupt_bytes_stops_there_with_exit_1(real_data, sensor_workspace, capsys):
    """5 KB of garbage between two records of a capture: named for what it is (a corrupt record at its byte
    offset, not a capture cut off), the rotations before it are written, then exit 1 (decision: no resync, see
    flashsr.sources.check_pcap); the message says how many were written."""
    from flashsr.sources import open_capture

    data = (real_data / "pcap" / "hdl32_example.pcap").read_bytes()
    at = _record_offsets(data)[600]
    garbage = np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    (sensor_workspace / "garbled.pcap").write_bytes(data[:at] + garbage + data[at:])
    (sensor_workspace / "cut.pcap").write_bytes(data[:at])  # the capture up to the corruption
    before_it = len(list(open_capture(sensor_workspace / "cut.pcap")))
    assert 0 < before_it < 5
    rc, out, err = run_cli(["upsample", "garbled.pcap", "-o", "o", "--model", "bilinear_skip"], capsys)
    assert rc == 1 and err.splitlines() == [
        f"error: garbled.pcap: corrupt record at byte offset {at} (not a pcap record header; the {len(data) + 5000 - at}"
        f" bytes from there were not read); {before_it} rotation(s) were written before it"], err
    assert sorted(p.name for p in (sensor_workspace / "o").iterdir()) == [
        f"garbled_r{i:06d}.bin" for i in range(before_it)]  # no temporary file either
    # two captures: the count says which were written where
    rc, out, err = run_cli(["upsample", "vlp16.pcap", "garbled.pcap", "-o", "o2", "--model", "bilinear_skip"], capsys)
    assert rc == 1 and err.endswith(f"{before_it + 1} rotation(s) were written before it, {before_it} of them from "
                                    "this capture\n"), err
    # the stream replays up to it and fails there (exit 1), naming it the same way
    rc, out, err = run_cli(["stream", "--pcap", "garbled.pcap", "--rate", "max", "--mcap", "s.mcap"], capsys)
    assert rc == 1 and f"corrupt record at byte offset {at}" in err, err


def test_upsample_stops_at_the_first_write_that_fails(workspace, capsys, monkeypatch):
    """Disk full (ENOSPC, here from fsync, where delayed allocation reports it): the run stops at the first failed
    write, exit 1 and one line naming the file, the model is not run on the remaining scans, no temporary file
    is left; the same for the rotations of a capture."""
    import errno

    import flashsr.io
    from flashsr.infer import Upsampler

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    runs = []
    predict = Upsampler.predict
    monkeypatch.setattr(Upsampler, "predict", lambda self, *a, **k: runs.append(1) or predict(self, *a, **k))
    monkeypatch.setattr(flashsr.io.os, "fsync", full)
    before = snapshot(workspace)
    rc, out, err = run_cli(["upsample", "data", "-o", "u", "--model", "bilinear_skip", "--batch", "1",
                            "--drop-beams", "4"], capsys)
    assert rc == 1 and err.splitlines() == [
        "error: u/drive0/000000.bin: cannot write (No space left on device); stopped there, 0 of 6 scan(s) written"
    ], err
    assert len(runs) == 1
    assert {k: v for k, v in snapshot(workspace).items() if k != "u" and not k.startswith("u/")} == before
    assert not [f for _, _, files in os.walk(workspace / "u") for f in files]  # no temporary file


@pytest.mark.real
def test_upsample_capture_stops_at_the_first_write_that_fails(real_data, tmp_path, capsys, monkeypatch):
    import errno

    import flashsr.io

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(flashsr.io.os, "fsync", full)
    monkeypatch.chdir(tmp_path)
    shutil.copy(real_data / "pcap" / "hdl32_example.pcap", "hdl32.pcap")
    rc, out, err = run_cli(["upsample", "hdl32.pcap", "-o", "o", "--model", "bilinear_skip", "--batch", "1"], capsys)
    assert rc == 1 and err.splitlines() == [
        "error: o/hdl32_r000000.bin: cannot write (No space left on device); stopped there, nothing was written"], err
    assert not list((tmp_path / "o").iterdir())
