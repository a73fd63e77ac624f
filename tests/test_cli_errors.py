"""Bad command lines, table-driven: every row runs one sub-command in-process (``flashsr.cli.main``) in a prepared
workspace and checks the exit code (2: refused before writing anything, 1: the work failed), exactly one line on
stderr naming the problem, no traceback, every input byte-identical afterwards and no output (partial, temporary
or complete) left behind."""
from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from flashsr.cli import main
from flashsr.data.split import split_dataset

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "flashsr" / "weights" / "flash_tiny_sim.safetensors"


def _cloud(seed: int, n: int = 2000, columns: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az, el = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(-24, 2, n))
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
    for drive in range(3):  # a plain dataset of three drives
        d = ws / "data" / f"drive{drive}"
        d.mkdir(parents=True)
        for i in range(2):
            _cloud(10 * drive + i).tofile(d / f"{i:06d}.bin")
    split_dataset(ws / "data", ws / "earlier_split", seed=0, fractions=(1 / 3, 1 / 3, 1 / 3))  # earlier results
    shutil.copyfile(CHECKPOINT, ws / "v.safetensors")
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
