"""flashsr.parallel, and the --workers paths of evaluate and upsample: same results as in one thread (with 3
threads, on a sensor with beam heights, over 13 frames)."""
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from flashsr.cli import main
from flashsr.io import ScanFileError
from flashsr.parallel import InlineExecutor, lookahead, prefetch, worker_pool


def _square_or_fail(x: int) -> int:
    if x == 3:
        raise ScanFileError(Path(f"scan{x}.bin"), "bad scan")
    return x * x


@pytest.mark.parametrize("workers", [0, 2])
def test_prefetch_keeps_order_and_delivers_each_error_with_its_item(workers):
    with worker_pool(workers) as pool:
        out = []
        for item, future in prefetch(pool, _square_or_fail, range(8), lookahead(pool, workers)):
            try:
                out.append((item, future.result()))
            except ScanFileError as e:
                out.append((item, (type(e).__name__, str(e.path), str(e))))
    assert out == [(i, i * i) if i != 3 else (3, ("ScanFileError", "scan3.bin", "scan3.bin: bad scan"))
                   for i in range(8)]


def test_prefetch_submits_at_most_ahead_items_beyond_the_one_consumed():
    submitted = []

    def record(x):
        submitted.append(x)
        return x

    seen = []
    for item, _ in prefetch(InlineExecutor(), record, range(6), ahead=2):
        seen.append((item, len(submitted)))
    assert seen == [(0, 3), (1, 4), (2, 5), (3, 6), (4, 6), (5, 6)]
    assert lookahead(InlineExecutor(), 3) == 0
    with pytest.raises(ValueError, match="workers must be >= 0"):
        with worker_pool(-1):
            pass


#: A sensor with beam heights: its projection iterates on the emitters and its clouds add per-row offsets, the
#: paths where threads sharing one Sensor (and its derived arrays) could race.
SENSOR = "hdl64e-kitti"
WORKERS = 3  # more threads than the 2 cores: their work interleaves


@pytest.fixture
def folder(tmp_path, real_data):
    """12 frames: the 6 real KITTI HDL-64E scans (raw, SemanticKITTI) and each turned by 90 degrees about z (a
    frame of its own), plus a truncated file and one with NaN points (dropped with a note)."""
    root = tmp_path / "in"
    root.mkdir()
    scans = sorted((real_data / "kitti-hdl64").glob("kitti_raw_*.bin")) + \
        [real_data / "kitti-hdl64" / "semantickitti_seq00_000000.bin"]
    for scan in scans:
        points = np.fromfile(scan, np.float32).reshape(-1, 4)
        points.tofile(root / scan.name)
        points[:, [0, 1]] = np.stack([-points[:, 1], points[:, 0]], 1)
        points.tofile(root / f"turned_{scan.name}")
    (root / "truncated.bin").write_bytes(scans[0].read_bytes()[:1001])
    points = np.fromfile(scans[1], np.float32).reshape(-1, 4)
    points[:5, 0] = np.nan
    points.tofile(root / "with_nan.bin")
    return root


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.mark.real
@pytest.mark.slow
def test_upsample_with_workers_writes_the_same_files(folder, tmp_path, capsys):
    outs = {}
    for workers in (0, WORKERS):
        out = tmp_path / f"out{workers}"
        rc = main(["upsample", str(folder), "-o", str(out), "--model", "bilinear_skip", "--sensor", SENSOR,
                   "--drop-beams", "4", "--batch", "2", "--workers", str(workers)])
        assert rc == 1
        captured = capsys.readouterr().out
        assert f"skipped {folder / 'truncated.bin'}" in captured
        assert f"warning: {folder / 'with_nan.bin'}: dropped 5 of " in captured  # noted in the worker, said here
        assert "written 13, skipped 0 existing, failed 1" in captured
        outs[workers] = _hashes(out)
    assert len(outs[0]) == 13 and outs[0] == outs[WORKERS]


@pytest.mark.real
@pytest.mark.slow
def test_evaluate_with_workers_gives_the_same_scores(folder, tmp_path, capsys):
    csv = {}
    for workers in (0, WORKERS):
        out = tmp_path / f"eval{workers}"
        rc = main(["evaluate", "--model", "bilinear", "--compare", "nearest", "--data", str(folder), "--out",
                   str(out), "--sensor", SENSOR, "--workers", str(workers)])
        assert rc == 1  # the truncated scan is listed and skipped
        assert "truncated.bin" in capsys.readouterr().out
        csv[workers] = (out / "metrics.csv").read_text()
    assert csv[0] == csv[WORKERS] and len(csv[0].splitlines()) == 1 + 13 * 2 * 2  # frames x models x protocols
    assert not np.isnan(np.loadtxt(csv[0].splitlines()[1:], delimiter=",", usecols=[3])).any()
