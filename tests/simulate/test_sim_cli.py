"""``flashsr simulate``: KITTI layout, byte-identical reruns, resume after interruption, refusal on other args."""
import json

import numpy as np
import pytest

from flashsr.cli import main
from flashsr.data.layouts import find_scans, group_of
from flashsr.io import read_scan
from flashsr.simulate import simulate_scan

ARGS = ["simulate", "--sensor", "hdl64e-kitti", "--frames", "3", "--seed", "7"]


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "a"
    assert main(ARGS + ["--out", str(out)]) == 0
    return out


def test_layout_and_readers(first):
    scans = find_scans(first)
    assert [p.relative_to(first).as_posix() for p in scans] == [
        f"sequences/00/velodyne/{i:06d}.bin" for i in range(3)]
    assert {group_of(p) for p in scans} == {"seq00"}
    pts = read_scan(scans[1])
    assert pts.shape[1] == 4 and len(pts) > 40_000
    assert np.array_equal(pts, simulate_scan("hdl64e-kitti", seed=7, frame=1).points)
    labels = np.fromfile(first / "sequences/00/labels/000001.label", dtype="<u4")
    assert len(labels) == len(pts)
    poses = np.loadtxt(first / "sequences/00/poses.txt").reshape(-1, 3, 4)
    assert len(poses) == 3 and np.allclose(poses[0], np.eye(4)[:3])
    assert 1.5 < np.linalg.norm(poses[2][:, 3]) < 2.5  # ~1 m per frame
    meta = json.loads((first / "simulation.json").read_text())
    assert meta["seed"] == 7 and meta["sensor"]["name"] == "hdl64e-kitti" and "flashsr_version" in meta
    assert meta["scene_config"]["street_width_m"] > 0


def test_same_seed_same_bytes_other_seed_differs(first, tmp_path):
    assert main(ARGS + ["--out", str(tmp_path / "b")]) == 0
    assert _files(first) == _files(tmp_path / "b")
    assert main(ARGS[:-1] + ["8", "--out", str(tmp_path / "c")]) == 0
    bins = [(root / "sequences/00/velodyne/000000.bin").read_bytes() for root in (first, tmp_path / "c")]
    assert bins[0] != bins[1]


def test_resume_fills_in_missing_frames_only(first, tmp_path):
    out = tmp_path / "r"
    assert main(ARGS + ["--out", str(out)]) == 0
    (out / "sequences/00/velodyne/000001.bin").unlink()
    (out / "sequences/00/labels/000002.label").unlink()  # interrupted between a frame's two files
    kept = out / "sequences/00/velodyne/000000.bin"
    stamp = kept.stat().st_mtime_ns
    assert main(ARGS + ["--out", str(out)]) == 0
    assert kept.stat().st_mtime_ns == stamp  # complete frames are not rewritten
    assert _files(out) == _files(first)


def test_refuses_other_arguments_and_foreign_folders(first, tmp_path, capsys):
    before = _files(first)
    assert main(ARGS[:-1] + ["8", "--out", str(first)]) == 2
    assert main(ARGS + ["--frames", "4", "--out", str(first)]) == 2
    assert main(ARGS + ["--set", "street_width_m=12", "--out", str(first)]) == 2
    assert "other arguments" in capsys.readouterr().err
    assert _files(first) == before
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert main(ARGS + ["--out", str(foreign)]) == 2
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]
    assert main(ARGS + ["--set", "no_such_key=1", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_overrides_and_other_sensors(tmp_path):
    out = tmp_path / "v"
    assert main(["simulate", "--sensor", "vlp16", "--frames", "1", "--sequences", "2", "--no-labels",
                 "--set", "setback_m=[1, 2]", "--set", "dropout_prob=0.01", "--out", str(out)]) == 0
    meta = json.loads((out / "simulation.json").read_text())
    assert meta["scene_config"]["setback_m"] == [1, 2] and meta["noise_config"]["dropout_prob"] == 0.01
    assert len(find_scans(out)) == 2 and not list(out.rglob("*.label"))
    a, b = (read_scan(out / f"sequences/{s:02d}/velodyne/000000.bin") for s in (0, 1))
    assert len(a) != len(b) or not np.array_equal(a, b)  # one scene per sequence


def test_legacy_preset(tmp_path):
    """``--preset legacy`` writes the first simulator's scans (one ray per column) and records its configs."""
    out = tmp_path / "legacy"
    assert main(["simulate", "--frames", "1", "--seed", "7", "--preset", "legacy", "--no-labels",
                 "--out", str(out)]) == 0
    from flashsr.simulate import NoiseConfig, SceneConfig
    pts = read_scan(out / "sequences/00/velodyne/000000.bin")
    want = simulate_scan("hdl64e-kitti", seed=7, scene_config=SceneConfig.legacy(), noise=NoiseConfig.legacy())
    assert np.array_equal(pts, want.points) and len(pts) < 65_000
    meta = json.loads((out / "simulation.json").read_text())
    assert meta["noise_config"]["firings_per_rev"] is None and meta["scene_config"]["clutter"] == 0
    assert main(["simulate", "--frames", "1", "--seed", "7", "--no-labels", "--out", str(out)]) == 2  # not a resume
