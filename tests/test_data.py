"""Datasets: layouts, the pair Dataset, prepare (resumable, skips corrupt files) and split by drive."""
import json
import zlib

import numpy as np
import pytest
import torch

from flashsr.cli import main
from flashsr.data import Augment, RangePairDataset, check_disjoint, find_scans, group_of, read_split, split_dataset
from flashsr.data.prepare import prepare
from flashsr.data.split import split_groups
from flashsr.io import ScanFileError
from flashsr.projection import from_network, project
from flashsr.sensors import get_sensor

S = get_sensor("kitti-tulip")


def _cloud(seed, n=3000):
    rng = np.random.default_rng(seed)
    az, el = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(-24, 2, n))
    r = rng.uniform(3, 60, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                     rng.random(n)], 1).astype(np.float32)


@pytest.fixture
def kitti_tree(tmp_path):
    """A KITTI raw tree (2 drives) and an odometry tree (2 sequences), 3 frames each."""
    root = tmp_path / "kitti"
    for d in ("2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync"):
        for i in range(3):
            f = root / "raw" / "2011_09_26" / d / "velodyne_points" / "data" / f"{i:010d}.bin"
            f.parent.mkdir(parents=True, exist_ok=True)
            _cloud(zlib.crc32(f"{d}/{i}".encode())).tofile(f)  # str hash() differs per process
    for s in ("00", "01"):
        for i in range(3):
            f = root / "odo" / "sequences" / s / "velodyne" / f"{i:06d}.bin"
            f.parent.mkdir(parents=True, exist_ok=True)
            _cloud(zlib.crc32(f"{s}/{i}".encode())).tofile(f)
    return root


def test_layouts(kitti_tree):
    scans = find_scans(kitti_tree)
    assert len(scans) == 12 and scans == sorted(scans)
    groups = {group_of(s) for s in scans}
    assert groups == {"2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync", "seq00", "seq01"}


@pytest.fixture
def linked_tree(kitti_tree, tmp_path):
    """``kitti_tree`` assembled from several disks: ``odo/sequences/00`` is a link to a folder outside the tree,
    one frame of drive 0002 a link to a file outside it, and a link back to an ancestor makes a loop."""
    seq00 = kitti_tree / "odo" / "sequences" / "00"
    disk = tmp_path / "disk2" / "seq00"
    disk.parent.mkdir()
    seq00.rename(disk)
    seq00.symlink_to(disk, target_is_directory=True)
    frame = kitti_tree / "raw" / "2011_09_26" / "2011_09_26_drive_0002_sync" / "velodyne_points" / "data" / \
        "0000000001.bin"
    frame.rename(tmp_path / "disk2" / "frame.bin")
    frame.symlink_to(tmp_path / "disk2" / "frame.bin")
    (disk / "velodyne" / "loop").symlink_to(kitti_tree / "odo", target_is_directory=True)
    return kitti_tree


def test_symlinked_folders_and_files_are_followed_once(linked_tree):
    """A linked sequence folder and a linked frame are found under their paths in the tree (so they keep their
    group); a loop is walked once (its target is a folder already walked), not forever."""
    scans = find_scans(linked_tree)
    assert len(scans) == 12 and scans == sorted(scans) and len(set(scans)) == 12
    assert all(s.is_relative_to(linked_tree) for s in scans)
    assert {group_of(s) for s in scans} == {"2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync", "seq00",
                                            "seq01"}
    assert sum(group_of(s) == "seq00" for s in scans) == 3


def test_prepare_and_split_follow_symlinks(linked_tree, tmp_path):
    rep = prepare(linked_tree, tmp_path / "prepared", S, progress=False)
    assert len(rep.written) == 12 and not rep.failed
    assert len(list((tmp_path / "prepared" / "seq00").glob("*.npy"))) == 3
    split_dataset(linked_tree, tmp_path / "split", fractions=(0.5, 0.25, 0.25))
    lists = {k: read_split(tmp_path / "split" / f"{k}.txt") for k in ("train", "val", "test")}
    assert sum(len(v) for v in lists.values()) == 12 and all(p.is_file() for v in lists.values() for p in v)


def test_dangling_link_is_named_not_dropped(kitti_tree, tmp_path):
    """A link to a frame on a disk that is not mounted is found, and prepare reports it as failed."""
    dangling = kitti_tree / "odo" / "sequences" / "01" / "velodyne" / "000003.bin"
    dangling.symlink_to(tmp_path / "unmounted" / "000003.bin")
    (kitti_tree / "odo" / "notes.txt").symlink_to(tmp_path / "unmounted" / "notes.txt")
    assert dangling in find_scans(kitti_tree) and len(find_scans(kitti_tree)) == 13
    rep = prepare(kitti_tree, tmp_path / "prepared", S, progress=False)
    assert len(rep.written) == 12 and list(rep.failed) == [str(dangling)]
    assert "no such file" in rep.failed[str(dangling)]


def test_dataset_pairs_are_rows_of_the_target(kitti_tree):
    ds = RangePairDataset(find_scans(kitti_tree)[:2], S)
    low, high = ds[0]
    assert low.shape == (1, 16, 1024) and high.shape == (1, 64, 1024) and low.dtype == torch.float32
    assert torch.equal(low, high[:, 0::4])
    np.testing.assert_allclose(from_network(high[0]).numpy(), project(np.fromfile(ds.files[0], np.float32)
                                                                     .reshape(-1, 4), S).range, rtol=1e-5, atol=1e-4)


def test_dataset_augmentation_is_seeded_and_crops(kitti_tree):
    files = find_scans(kitti_tree)[:3]
    a = RangePairDataset(files, S, augment=Augment(crop_width=256), seed=3)
    b = RangePairDataset(files, S, augment=Augment(crop_width=256), seed=3)
    assert a[1][1].shape == (1, 64, 256)
    assert torch.equal(a[1][1], b[1][1])
    a.set_epoch(1)
    assert not torch.equal(a[1][1], b[1][1])
    win = RangePairDataset(files, S, range_window=(2.0, 30.0))
    r = from_network(win[0][1])
    assert float(r.max()) <= 30.0 + 1e-3 and float(r[r > 0].min()) >= 2.0 - 1e-3


def test_dataset_linear_encoding(kitti_tree):
    files = find_scans(kitti_tree)[:1]
    low, high = RangePairDataset(files, S, encoding="linear")[0]
    log_low, log_high = RangePairDataset(files, S)[0]
    torch.testing.assert_close(high * 100, from_network(log_high), rtol=1e-5, atol=1e-4)
    assert torch.equal(low, high[:, 0::4])
    with pytest.raises(ValueError, match="unknown range encoding"):
        RangePairDataset(files, S, encoding="lin")


def test_input_noise_on_measured_low_res_pixels_only(kitti_tree):
    files = find_scans(kitti_tree)[:2]
    clean = RangePairDataset(files, S, augment=Augment(roll=False, flip=False))
    noisy = RangePairDataset(files, S, augment=Augment(roll=False, flip=False, input_noise_m=0.05), seed=1)
    (low0, high0), (low, high) = clean[0], noisy[0]
    assert torch.equal(high, high0)  # the target stays clean
    r0, r = from_network(low0), from_network(low)
    measured = r0 > 0
    assert torch.equal(r[~measured], r0[~measured]) and (r[measured] > 0).all()  # empty stays empty, and vice versa
    d = (r - r0)[measured].double()
    n = d.numel()
    assert n > 500
    assert d.std().item() == pytest.approx(0.05, rel=5 / (2 * n) ** 0.5) and abs(d.mean().item()) < 5 * 0.05 / n ** 0.5
    assert torch.equal(noisy[0][0], low)  # seeded per (seed, epoch, frame)
    noisy.set_epoch(1)
    assert not torch.equal(noisy[0][0], low)
    with pytest.raises(ValueError, match="input_noise_m"):
        Augment(input_noise_m=-0.1)


def test_prepare_is_resumable_and_skips_corrupt(kitti_tree, tmp_path):
    bad = kitti_tree / "odo" / "sequences" / "01" / "velodyne" / "000009.bin"
    bad.write_bytes(b"\x00" * 10)
    out = tmp_path / "prepared"
    rep = prepare(kitti_tree, out, S, progress=False)
    assert len(rep.written) == 12 and list(rep.failed) == [str(bad)]
    assert "not a multiple" in rep.failed[str(bad)]
    again = prepare(kitti_tree, out, S, progress=False)
    assert len(again.written) == 0 and len(again.skipped_existing) == 12
    img = np.load(out / "seq00" / "000000.npy")
    assert img.shape == (64, 1024) and img.dtype == np.float32
    # a prepared folder is a dataset too, with the same groups
    assert {group_of(p) for p in find_scans(out)} == {group_of(p) for p in find_scans(kitti_tree)}
    ds = RangePairDataset(sorted((out / "seq00").glob("*.npy")), S)
    assert ds[0][1].shape == (1, 64, 1024)
    with pytest.raises(ValueError, match="another sensor"):
        prepare(kitti_tree, out, get_sensor("hdl64e-kitti"), progress=False)
    rep_json = json.loads((out / "prepare_report.json").read_text())
    assert list(rep_json["failed"]) == [str(bad)] and rep_json["skipped_existing"] == 12  # reported anew


def test_prepare_cli_exit_code(kitti_tree, tmp_path):
    (kitti_tree / "odo" / "sequences" / "00" / "velodyne" / "bad.bin").write_bytes(b"")
    assert main(["prepare", str(kitti_tree), "--out", str(tmp_path / "p")]) == 1
    assert len(find_scans(tmp_path / "p")) == 12


def test_split_by_drive_seeded_and_disjoint(kitti_tree, tmp_path):
    g1 = split_dataset(kitti_tree, tmp_path / "s1", seed=1, fractions=(0.5, 0.25, 0.25))
    g2 = split_dataset(kitti_tree, tmp_path / "s2", seed=1, fractions=(0.5, 0.25, 0.25))
    assert g1 == g2
    assert sorted(sum(g1.values(), [])) == sorted({group_of(p) for p in find_scans(kitti_tree)})
    lists = {k: read_split(tmp_path / "s1" / f"{k}.txt") for k in ("train", "val", "test")}
    check_disjoint(lists)
    assert all(p.is_file() for v in lists.values() for p in v)
    assert sum(len(v) for v in lists.values()) == 12
    others = {tuple(split_groups(list(map(str, range(10))), (0.8, 0.1, 0.1), s)["val"]) for s in range(10)}
    assert len(others) > 1  # the seed matters


def test_split_refuses_overlap_and_too_few_groups(kitti_tree):
    scans = find_scans(kitti_tree)
    with pytest.raises(ValueError, match="share drive/sequence"):
        check_disjoint({"train": scans[:2], "val": scans[1:2]})
    with pytest.raises(ValueError, match="at least one group per split"):
        split_groups(["a", "b"], (0.8, 0.1, 0.1), 0)
    with pytest.raises(ValueError, match="fractions"):
        split_groups(["a", "b", "c"], (0.8, 0.3, 0.1), 0)


def test_split_cli(kitti_tree, tmp_path, capsys):
    assert main(["split", str(kitti_tree), "--out", str(tmp_path / "s"), "--seed", "4",
                 "--fractions", "0.5", "0.25", "0.25"]) == 0
    assert "train: 2 group(s)" in capsys.readouterr().out


def test_dataset_cache_reads_each_frame_once(kitti_tree, tmp_path):
    src = find_scans(kitti_tree)[0]
    f = tmp_path / "one.bin"
    f.write_bytes(src.read_bytes())
    cached = RangePairDataset([f], S, cache=True)
    first = cached[0][1].clone()
    f.unlink()  # a second read would fail now
    assert torch.equal(cached[0][1], first)
    with pytest.raises(ScanFileError, match="no such file"):
        RangePairDataset([f], S)[0]


def test_disk_cache_is_one_shared_stack_equal_to_projecting(kitti_tree, tmp_path):
    files = find_scans(kitti_tree)[:3]
    plain = RangePairDataset(files, S, range_window=(2.0, 80.0))
    disk = RangePairDataset(files, S, range_window=(2.0, 80.0), cache="disk", cache_dir=tmp_path / "c")
    stacks = list((tmp_path / "c").glob("frames-*.npy"))
    assert len(stacks) == 1 and not list((tmp_path / "c").glob(".*tmp"))
    assert np.load(stacks[0], mmap_mode="r").shape == (3, S.beams, S.width)
    for i in range(3):
        assert all(torch.equal(a, b) for a, b in zip(plain[i], disk[i]))
    mtime = stacks[0].stat().st_mtime_ns
    RangePairDataset(files, S, cache="disk", cache_dir=tmp_path / "c")  # reused, not rebuilt
    assert stacks[0].stat().st_mtime_ns == mtime
    copy = tmp_path / "x.bin"
    copy.write_bytes(files[0].read_bytes())
    RangePairDataset([copy], S, cache="disk", cache_dir=tmp_path / "c")  # other files: another stack
    assert len(list((tmp_path / "c").glob("frames-*.npy"))) == 2
    with pytest.raises(ValueError, match="cache"):
        RangePairDataset(files, S, cache="ram")
