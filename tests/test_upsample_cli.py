"""``flashsr upsample``: folders mirrored, corrupt files skipped and reported, inputs never overwritten, finished
outputs kept on a rerun (resume)."""
import hashlib
import shutil

import numpy as np
import pytest

from flashsr.cli import main
from flashsr.infer import Upsampler
from flashsr.io import read_scan
from flashsr.models import create_model
from flashsr.sensors import get_sensor
from flashsr.train.checkpoint import save_weights

DRIVE = "2011_09_26/2011_09_26_drive_0001_sync/velodyne_points/data"


def _hashes(root):
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def scans(tmp_path, real_data):
    """A KITTI-raw folder with two real scans, plus a truncated, an empty and a NaN-only file beside it."""
    root = tmp_path / "in"
    (root / DRIVE).mkdir(parents=True)
    for i in range(2):
        shutil.copy(real_data / "kitti-hdl64" / f"kitti_raw_seqA_000000000{i}.bin", root / DRIVE)
    good = (root / DRIVE / "kitti_raw_seqA_0000000000.bin").read_bytes()
    (root / "truncated.bin").write_bytes(good[:1001])
    (root / "empty.bin").write_bytes(b"")
    np.full((50, 4), np.nan, np.float32).tofile(root / "nan.bin")
    return root


def test_folder_with_corrupt_files(scans, tmp_path, capsys):
    before = _hashes(scans)
    out = tmp_path / "out"
    rc = main(["upsample", str(scans), "-o", str(out), "--model", "bicubic", "--drop-beams", "4", "--batch", "2"])
    assert rc == 1
    captured = capsys.readouterr()
    for name in ("truncated.bin", "empty.bin", "nan.bin"):
        assert f"skipped {scans / name}" in captured.out  # one line per file on stdout, one error line on stderr
    assert "written 2, skipped 0 existing, failed 3" in captured.out
    assert captured.err.splitlines() == ["error: 3 of 5 scan(s) failed (listed above); the others were written"]
    assert _hashes(scans) == before
    written = sorted(p.relative_to(out) for p in out.rglob("*.bin"))
    assert [str(p) for p in written] == [f"{DRIVE}/kitti_raw_seqA_000000000{i}.bin" for i in range(2)]
    src = read_scan(scans / DRIVE / "kitti_raw_seqA_0000000000.bin")
    kept = Upsampler.from_name("bicubic").keep_beams(src, get_sensor("kitti-tulip"), 4)
    res = read_scan(out / written[0])
    assert res[:len(kept)].tobytes() == kept.tobytes()  # measured points first, bit-exactly
    # 3 predicted per low-res pixel, ~1.8 input points per pixel; the default policy emits the confident ones
    assert 1.5 * len(kept) < len(res) < 3 * len(kept)


def test_refuses_to_overwrite_inputs_or_outputs(scans, tmp_path, capsys):
    before = _hashes(scans)
    assert main(["upsample", str(scans), "-o", str(scans), "--model", "nearest"]) == 2
    assert "would replace an input" in capsys.readouterr().err
    assert _hashes(scans) == before
    good = scans / DRIVE / "kitti_raw_seqA_0000000000.bin"
    out = tmp_path / "out"
    assert main(["upsample", str(good), "-o", str(out), "--model", "nearest", "--drop-beams", "4"]) == 0
    first = _hashes(out)
    capsys.readouterr()
    assert main(["upsample", str(good), "-o", str(out), "--model", "nearest", "--drop-beams", "4"]) == 0
    assert "written 0, skipped 1 existing, failed 0" in capsys.readouterr().out and _hashes(out) == first
    assert main(["upsample", str(good), "-o", str(out), "--model", "nearest", "--drop-beams", "4",
                 "--overwrite"]) == 0
    assert "written 1, skipped 0 existing, failed 0" in capsys.readouterr().out
    assert _hashes(scans) == before


def test_write_std_needs_mc_and_a_wide_format(scans, tmp_path, capsys):
    good = scans / DRIVE / "kitti_raw_seqA_0000000000.bin"
    ckpt = tmp_path / "lidarsr_tiny.safetensors"  # an (untrained) checkpoint with MC-dropout layers
    save_weights(ckpt, create_model("lidarsr_tiny"), {"model": "lidarsr_tiny", "model_kwargs": {},
                                                      "sensor": get_sensor().to_dict(), "factor": 4})
    assert main(["upsample", str(good), "-o", str(tmp_path / "o"), "--model", str(ckpt), "--write-std",
                 "--mc-samples", "2"]) == 2
    assert main(["upsample", str(good), "-o", str(tmp_path / "o"), "--model", str(ckpt), "--write-std",
                 "--mc-samples", "2", "--format", "npy", "--drop-beams", "4"]) == 0
    pts = np.load(tmp_path / "o" / "kitti_raw_seqA_0000000000.npy")
    assert pts.shape[1] == 6 and (pts[:, 4] >= 0).all()  # x, y, z, intensity, std, confidence


def test_an_untrained_learned_model_is_refused_and_not_checkpoints_say_why(scans, tmp_path, capsys):
    good = scans / DRIVE / "kitti_raw_seqA_0000000000.bin"
    assert main(["upsample", str(good), "-o", str(tmp_path / "o"), "--model", "tulip"]) == 2
    assert "no shipped weights" in capsys.readouterr().err
    for name, blob in (("passwd", b"root:x:0:0:root:/root:/bin/bash\n"), ("m.safetensors", b"\x00" * 64)):
        bad = tmp_path / name
        bad.write_bytes(blob)
        assert main(["upsample", str(good), "-o", str(tmp_path / "o"), "--model", str(bad)]) == 2
        err = capsys.readouterr().err
        assert str(bad) in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_rerun_removes_the_temporary_files_a_killed_write_left(scans, tmp_path, capsys):
    """A write killed by SIGKILL leaves its hidden temporary file (``.<name>.<8 random>.tmp``, the atomic
    writer's own pattern) beside the output it never finished; the rerun that writes that output removes it, and
    nothing else: other hidden files, another output's temp file, a look-alike with another random part."""
    out = tmp_path / "out"
    folder = out / DRIVE
    folder.mkdir(parents=True)
    stale = folder / ".kitti_raw_seqA_0000000000.bin.k3_x9q2z.tmp"
    stale.write_bytes(b"half a scan")
    keep = [folder / ".kitti_raw_seqA_0000000000.bin.notes.tmp",  # not 8 characters
            folder / ".kitti_raw_seqA_0000000000.bin.ABCDEFGH.tmp",  # mkstemp never uses capitals
            folder / ".kitti_raw_seqA_0000000000.bin.k3_x9q2z.tmp.bak",
            folder / ".something_else.bin.k3_x9q2z.tmp",  # another output's, not written by this run
            folder / "kitti_raw_seqA_0000000000.bin.k3_x9q2z.tmp"]  # not hidden
    for path in keep:
        path.write_bytes(b"not flashsr's to remove")
    good = scans / DRIVE
    rc = main(["upsample", str(good), "-o", str(folder), "--model", "bicubic", "--drop-beams", "4"])
    assert rc == 0, capsys.readouterr()
    assert not stale.exists() and (folder / "kitti_raw_seqA_0000000000.bin").is_file()
    assert all(path.read_bytes() == b"not flashsr's to remove" for path in keep)
