"""``flashsr upsample``: folders mirrored, corrupt files skipped and reported, inputs never overwritten, finished
outputs kept on a rerun (resume)."""
import hashlib
import shutil

import numpy as np
import pytest

from flashsr.cli import main
from flashsr.infer import keep_rows
from flashsr.io import read_scan
from flashsr.models import create_model
from flashsr.sensors import get_sensor
from flashsr.models.factory import save_weights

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
    kept = keep_rows(src, get_sensor("kitti-tulip"), 4)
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


def _stale_and_look_alikes(folder, output: str) -> tuple:
    """A killed write's temporary file for ``output`` in ``folder``, and files that only look like one."""
    folder.mkdir(parents=True, exist_ok=True)
    stale = folder / f".{output}.k3_x9q2z.tmp"
    stale.write_bytes(b"half a file")
    keep = [folder / f".{output}.notes.tmp", folder / f".something_else.bin.k3_x9q2z.tmp"]
    for path in keep:
        path.write_bytes(b"not flashsr's to remove")
    return stale, keep


def test_rerun_removes_the_temporary_files_a_killed_capture_or_bag_write_left(real_data, tmp_path, capsys):
    """As for scans: the rerun removes the temporary file of each rotation it writes, and the temporary folder of
    the bag (the bag writer stages a whole bag in a hidden folder), nothing else."""
    out = tmp_path / "out"
    stale, keep = _stale_and_look_alikes(out, "velodyne_example_r000000.bin")
    assert main(["upsample", str(real_data / "pcap" / "velodyne_example.pcap"), "-o", str(out), "--model",
                 "bilinear_skip"]) == 0
    assert not stale.exists() and all(path.read_bytes() == b"not flashsr's to remove" for path in keep)
    assert f"removed {stale}" in capsys.readouterr().out
    bag_stage = tmp_path / ".dense.a1b2c3d4.tmp"
    (bag_stage / "dense").mkdir(parents=True)
    (bag_stage / "dense" / "dense_0.db3").write_bytes(b"half a bag")
    other = tmp_path / ".other.a1b2c3d4.tmp"
    other.mkdir()
    assert main(["upsample", str(real_data / "rosbag" / "nebula_vlp16"), "-o", str(tmp_path / "dense"), "--model",
                 "bilinear_skip"]) == 0
    assert not bag_stage.exists() and other.is_dir() and (tmp_path / "dense" / "metadata.yaml").is_file()


def test_output_names_mirror_the_input_names(real_data, tmp_path, capsys):
    """Spaces, non-ASCII letters: the outputs keep the inputs' names (scans, folders and captures)."""
    src = tmp_path / "in"
    (src / "Fahrt ü").mkdir(parents=True)
    shutil.copy(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", src / "Fahrt ü" / "scän 1.bin")
    shutil.copy(real_data / "pcap" / "velodyne_example.pcap", tmp_path / "Straße 2.pcap")
    out = tmp_path / "out"
    assert main(["upsample", str(src), "-o", str(out), "--model", "nearest", "--drop-beams", "4"]) == 0
    assert main(["upsample", str(src / "Fahrt ü" / "scän 1.bin"), "-o", str(out), "--model", "nearest",
                 "--drop-beams", "4", "--format", "ply"]) == 0
    assert main(["upsample", str(tmp_path / "Straße 2.pcap"), "-o", str(out), "--model", "bilinear_skip"]) == 0
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "Fahrt ü/scän 1.bin", "Straße 2_r000000.bin", "scän 1.ply"]


def test_captures_in_a_linked_folder_are_found_as_scans_are(real_data, tmp_path, capsys):
    """A folder input assembled from links (as a dataset from several disks) is walked as find_scans walks scan
    folders: a linked folder of captures is taken, a link back to an ancestor is walked once."""
    disk = tmp_path / "disk2"
    disk.mkdir()
    shutil.copy(real_data / "pcap" / "velodyne_example.pcap", disk / "vlp.pcap")
    caps = tmp_path / "caps"
    caps.mkdir()
    (caps / "day 1").symlink_to(disk, target_is_directory=True)
    (disk / "loop").symlink_to(caps, target_is_directory=True)
    out = tmp_path / "out"
    assert main(["upsample", str(caps), "-o", str(out), "--model", "bilinear_skip"]) == 0, capsys.readouterr()
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == ["day 1/vlp_r000000.bin"]


def test_captures_and_bags_in_a_folder_are_taken_as_if_given(real_data, tmp_path, capsys):
    """A folder of captures (their metadata JSON beside them) is up-sampled as the captures given one by one, the
    outputs under OUT mirroring the folder; a folder of bags likewise (each bag to OUT/<its path>); a folder that
    mixes scans, captures and bags is refused (exit 2, one line naming what it holds), as such inputs given
    directly are."""
    caps = tmp_path / "caps"
    (caps / "day 2").mkdir(parents=True)
    shutil.copy(real_data / "pcap" / "velodyne_example.pcap", caps / "vlp.pcap")
    shutil.copy(real_data / "pcap" / "OS-1-32-G_v2.1.1_1024x10.pcap", caps / "day 2" / "os32.pcap")
    shutil.copy(real_data / "pcap" / "OS-1-32-G_v2.1.1_1024x10.json", caps / "day 2" / "os32.json")
    (caps / "README").write_text("two drives\n")
    out = tmp_path / "out"
    assert main(["upsample", str(caps), "-o", str(out), "--model", "bilinear_skip"]) == 0, capsys.readouterr()
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "day 2/os32_r000000.bin", "vlp_r000000.bin"]
    assert main(["upsample", str(caps), "-o", str(out), "--model", "bilinear_skip"]) == 0  # a rerun resumes
    assert "written 0 rotation(s), skipped 2 existing" in capsys.readouterr().out

    bags = tmp_path / "bags"
    bags.mkdir()
    shutil.copytree(real_data / "rosbag" / "nebula_vlp16", bags / "run 1")
    assert main(["upsample", str(bags), "-o", str(tmp_path / "dense"), "--model", "bilinear_skip"]) == 0
    assert (tmp_path / "dense" / "run 1" / "metadata.yaml").is_file()
    capsys.readouterr()

    shutil.copy(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", caps / "scan.bin")
    assert main(["upsample", str(caps), "-o", str(tmp_path / "mixed"), "--model", "bilinear_skip"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and f"{caps} holds scan files and sensor captures" in err, err
    assert not (tmp_path / "mixed").exists()
