"""Scan I/O: every reader on a real file and on a corrupted copy; atomic, non-overwriting writes."""
import hashlib
import warnings

import numpy as np
import pytest

from flashsr.io import ScanFileError, atomic_write, output_name, read_range_image, read_scan, write_scan

pytestmark = pytest.mark.real


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _ascii_pcd(path, pts):
    """An ASCII PCD written independently of flashsr's writer (as PCL would)."""
    head = ("VERSION .7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n")
    path.write_text(head + "\n".join(" ".join(f"{v:.9g}" for v in p) for p in pts) + "\n")


def _binary_pcd_xyz_double(path, pts):
    """A binary PCD with float64 x y z and uint8 intensity (a layout flashsr itself never writes)."""
    head = ("VERSION .7\nFIELDS x y z intensity\nSIZE 8 8 8 1\nTYPE F F F U\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nPOINTS {len(pts)}\nDATA binary\n").encode()
    rec = np.zeros(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "u1")])
    rec["x"], rec["y"], rec["z"], rec["i"] = pts[:, 0], pts[:, 1], pts[:, 2], (pts[:, 3] * 255).astype(np.uint8)
    path.write_bytes(head + rec.tobytes())


def _ascii_ply(path, pts):
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n"
            "property float z\nproperty float intensity\nend_header\n")
    path.write_text(head + "\n".join(" ".join(f"{v:.9g}" for v in p) for p in pts) + "\n")


def _binary_ply_be(path, pts):
    head = (f"ply\nformat binary_big_endian 1.0\nelement vertex {len(pts)}\nproperty double x\nproperty double y\n"
            "property double z\nproperty float reflectance\nend_header\n").encode()
    rec = np.zeros(len(pts), dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("r", ">f4")])
    rec["x"], rec["y"], rec["z"], rec["r"] = pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3]
    path.write_bytes(head + rec.tobytes())


def _truncate(src, dst, cut=7):
    dst.write_bytes(src.read_bytes()[:-cut])
    return dst


def test_kitti_bin(real_data, tmp_path):
    f = real_data / "kitti-hdl64" / "kitti_object_training_000000.bin"
    pts = read_scan(f)
    assert pts.shape == (115384, 4) and pts.dtype == np.float32
    with pytest.raises(ScanFileError, match="not a multiple of the 16-byte record"):
        read_scan(_truncate(f, tmp_path / "bad.bin"))


def test_nuscenes_pcd_bin(real_data, tmp_path):
    f = next((real_data / "nuscenes-hdl32").glob("*.pcd.bin"))
    pts = read_scan(f)
    assert pts.shape[1] == 5 and 30000 < len(pts) < 40000
    assert set(np.unique(pts[:, 4])) <= set(range(32))  # ring column
    with pytest.raises(ScanFileError, match="20-byte record"):
        read_scan(_truncate(f, tmp_path / "bad.pcd.bin", cut=4))


def test_velodyne_bin_needs_columns_hint(real_data):
    f = real_data / "velodyne-hdl32e" / "hdl32e_frame0.bin"
    with pytest.raises(ScanFileError, match="pass --columns 5"):
        read_scan(f)
    assert read_scan(f, columns=5).shape == (44257, 5)


def test_npy_range_image_and_points(real_data, tmp_path):
    f = next((real_data / "ouster-os1-64").glob("*_range_m_destaggered.npy"))
    img = read_range_image(f)
    assert img.shape == (64, 1024) and img.max() > 10
    with pytest.raises(ScanFileError, match="range image"):
        read_scan(f)
    with pytest.raises(ScanFileError, match="readable .npy"):
        read_range_image(_truncate(f, tmp_path / "bad.npy", cut=100))
    pts = read_scan(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000001.bin")
    np.save(tmp_path / "pts.npy", pts)
    assert np.array_equal(read_scan(tmp_path / "pts.npy"), pts)


@pytest.mark.parametrize("writer,suffix", [(_ascii_pcd, ".pcd"), (_binary_pcd_xyz_double, ".pcd"),
                                           (_ascii_ply, ".ply"), (_binary_ply_be, ".ply")])
def test_pcd_ply_readers_on_converted_real_scan(real_data, tmp_path, writer, suffix):
    pts = read_scan(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000002.bin")[:5000]
    f = tmp_path / f"scan{suffix}"
    writer(f, pts)
    got = read_scan(f)
    np.testing.assert_allclose(got[:, :3], pts[:, :3], atol=1e-6)
    with pytest.raises(ScanFileError):
        read_scan(_truncate(f, tmp_path / f"bad{suffix}", cut=len(f.read_bytes()) // 2))


def test_empty_and_missing_files(tmp_path):
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(ScanFileError, match="empty"):
        read_scan(tmp_path / "empty.bin")
    with pytest.raises(ScanFileError, match="no such file"):
        read_scan(tmp_path / "missing.bin")
    (tmp_path / "x.xyz").write_bytes(b"123")
    with pytest.raises(ScanFileError, match="unknown scan format"):
        read_scan(tmp_path / "x.xyz")


def test_nonfinite_points_dropped_with_warning_or_error(tmp_path):
    pts = np.ones((10, 4), np.float32)
    pts[3, 1] = np.nan
    pts[7, 2] = np.inf
    pts.tofile(tmp_path / "nan.bin")
    with pytest.warns(UserWarning, match="dropped 2 of 10"):
        assert len(read_scan(tmp_path / "nan.bin")) == 8
    with pytest.raises(ScanFileError, match="2 points have NaN/Inf"):
        read_scan(tmp_path / "nan.bin", nonfinite="error")
    np.full((4, 4), np.nan, np.float32).tofile(tmp_path / "allnan.bin")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ScanFileError, match="no points left"):
            read_scan(tmp_path / "allnan.bin")


def test_points_beyond_any_lidar_range_are_dropped_like_nan_ones(tmp_path):
    """One point at 1e30 m is dropped with a note; a scan whose every point is that far is refused (it used to
    be copied to the output, "written 1", with nothing up-sampled)."""
    pts = np.ones((10, 4), np.float32)
    pts[4, :3] = 1e30
    pts.tofile(tmp_path / "far.bin")
    notes: list[str] = []
    out = read_scan(tmp_path / "far.bin", notes=notes)
    assert len(out) == 9 and (np.abs(out[:, :3]) < 1e4).all() and "beyond 10000 m" in notes[0]
    (np.ones((10, 4), np.float32) * 1e30).tofile(tmp_path / "allfar.bin")
    with pytest.raises(ScanFileError, match="no points left"):
        read_scan(tmp_path / "allfar.bin", notes=[])


@pytest.mark.parametrize("suffix", [".bin", ".pcd", ".ply", ".npy"])
def test_write_read_round_trip_and_no_overwrite(real_data, tmp_path, suffix):
    src = real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000003.bin"
    before = _sha(src)
    pts = read_scan(src)
    out = write_scan(tmp_path / f"out{suffix}", pts)
    assert np.array_equal(read_scan(out), pts)
    with pytest.raises(FileExistsError):
        write_scan(out, pts[:10])
    assert np.array_equal(read_scan(out), pts)
    write_scan(out, pts[:10], overwrite=True)
    assert len(read_scan(out)) == 10
    assert _sha(src) == before
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no temp files left behind


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "x.bin"
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write(b"partial")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_bin_writer_pads_and_trims_to_four_columns(tmp_path):
    write_scan(tmp_path / "a.bin", np.ones((3, 3), np.float32))
    assert read_scan(tmp_path / "a.bin")[:, 3].tolist() == [0, 0, 0]
    write_scan(tmp_path / "b.bin", np.ones((3, 6), np.float32))
    assert read_scan(tmp_path / "b.bin").shape == (3, 4)


def test_output_name():
    assert output_name("a/n008__LIDAR_TOP__1.pcd.bin", ".ply") == "n008__LIDAR_TOP__1.ply"
    assert output_name("000001.bin", ".pcd") == "000001.pcd"
    assert output_name("Fahrt 1/scän 1 (copy).bin", ".ply") == "scän 1 (copy).ply"  # the input's name, as it is
    assert output_name("drive #2 – ü.pcap", "") == "drive #2 – ü"


def test_stale_temps_are_the_atomic_writers_files_and_folders_only(tmp_path):
    """Files of atomic_write and the staging folders of the bag writer (mkdtemp) beside the outputs; not a
    symlink, not another output's, not a look-alike name."""
    from flashsr.io import stale_temps

    (tmp_path / ".a.bin.k3_x9q2z.tmp").write_bytes(b"")
    (tmp_path / ".bag.a1b2c3d4.tmp").mkdir()
    (tmp_path / ".b.bin.k3_x9q2z.tmp").write_bytes(b"")
    (tmp_path / ".a.bin.K3_X9Q2Z.tmp").write_bytes(b"")
    (tmp_path / ".bag.zzzzzzzz.tmp").symlink_to(tmp_path / ".bag.a1b2c3d4.tmp")
    found = stale_temps([tmp_path / "a.bin", tmp_path / "bag"])
    assert sorted(p.name for p in found) == [".a.bin.k3_x9q2z.tmp", ".bag.a1b2c3d4.tmp"]


def test_written_files_get_normal_permissions(tmp_path):
    import os
    umask = os.umask(0o022)
    try:
        out = write_scan(tmp_path / "p.bin", np.ones((2, 4), np.float32))
    finally:
        os.umask(umask)
    assert oct(out.stat().st_mode & 0o777) == oct(0o644)
