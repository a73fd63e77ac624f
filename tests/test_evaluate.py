"""``flashsr evaluate`` end to end on real KITTI scans: files, provenance, table layout, checkpoint and MC branches,
and clear errors."""
import csv
import json
import math
import os
import shutil
import subprocess
import sys

import pytest
import torch
import yaml

from flashsr.cli import main
from flashsr.evaluate import table_markdown
from flashsr.models import create_model
from flashsr.sensors import get_sensor
from flashsr.models.factory import save_weights

SCANS = ["kitti_raw_seqA_0000000000.bin", "kitti_raw_seqA_0000000003.bin"]


@pytest.fixture(scope="module")
def two_scans(real_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    for name in SCANS:
        shutil.copy(real_data / "kitti-hdl64" / name, root / name)
    return root


@pytest.fixture(scope="module")
def compared(two_scans, tmp_path_factory):
    """One run comparing the three interpolation baselines under both protocols."""
    out = tmp_path_factory.mktemp("eval")
    assert main(["evaluate", "--model", "bicubic", "--compare", "nearest", "bilinear", "--data", str(two_scans),
                 "--out", str(out)]) == 0
    return out


def read_rows(out):
    with open(out / "metrics.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.real
@pytest.mark.slow
def test_files_and_provenance(compared, two_scans):
    rows = read_rows(compared)
    assert len(rows) == 2 * 3 * 2  # frames x models x protocols
    assert {r["frame"] for r in rows} == set(SCANS)
    summary = json.loads((compared / "summary.json").read_text())
    assert summary["protocols"] == ["tulip", "valid"] and summary["models"] == ["bicubic", "nearest", "bilinear"]
    assert summary["n_frames"] == 2 and summary["dataset"] == str(two_scans.resolve())
    assert summary["sensor"]["name"] == "kitti-tulip" and summary["commit"]
    table = (compared / "table.md").read_text()
    for text in ("Table I", "Table II", "Table III", "## Protocol `tulip`", "## Protocol `valid`", "`nearest`",
                 summary["commit"], "near MAE", "far F1"):
        assert text in table
    assert not list(compared.glob(".*.tmp"))  # atomic writes leave no temporary files


@pytest.mark.real
@pytest.mark.slow
def test_baseline_means_are_sane(compared):
    """Observed on the real scans (and stable: parameter-free models): all MAE finite and positive; nearest has
    a lower MAE and CD than bicubic (interpolating across depth edges makes points in mid-air); the ``valid``
    protocol's MAE (valid GT pixels only) differs from ``tulip``'s (all pixels)."""
    res = json.loads((compared / "summary.json").read_text())["results"]
    for model in ("bicubic", "nearest", "bilinear"):
        for protocol in ("tulip", "valid"):
            mean = res[model][protocol]["mean"]
            assert 0 < mean["mae"] < 5 and 0 < mean["cd"] < 5 and 0 < mean["iou"] < 1 and 0 < mean["f1"] < 1
            assert all(n == 0 for n in res[model][protocol]["n_undefined"].values())
        assert res[model]["tulip"]["mean"]["mae"] != res[model]["valid"]["mean"]["mae"]
    for protocol in ("tulip", "valid"):
        assert res["nearest"][protocol]["mean"]["mae"] < res["bicubic"][protocol]["mean"]["mae"]
        assert res["nearest"][protocol]["mean"]["cd"] < res["bicubic"][protocol]["mean"]["cd"]


@pytest.mark.real
@pytest.mark.slow
def test_surface_section_for_every_model(compared, two_scans):
    """summary.json ``"surface"`` has every model and class, pooled over both frames (the numbers
    :class:`~flashsr.surface.SurfaceStats` gives for the same predictions), and table.md shows them side by side."""
    from flashsr.data import load_range_image
    from flashsr.evaluate import predict
    from flashsr.infer import Upsampler
    from flashsr.surface import CLASSES, SurfaceStats

    summary = json.loads((compared / "summary.json").read_text())
    surface = summary["surface"]
    assert list(surface) == summary["models"] and summary["surface_thresholds"]["edge"] == "jump > 0.1"
    for model, classes in surface.items():
        assert list(classes) == list(CLASSES)
        assert sum(c["fraction"] for c in classes.values()) == pytest.approx(1.0)
        for c in classes.values():
            assert c["n"] > 1000 and c["median_exact"]
            assert 0 < c["median_abs_m"] < c["mean_abs_m"] < 5 and 0 < c["within_1pct"] < 1
        assert classes["smooth"]["median_abs_m"] < classes["edge"]["median_abs_m"]
    assert len({tuple(c["n"] for c in classes.values()) for classes in surface.values()}) == 1  # same pixels
    sensor = get_sensor()
    up = Upsampler.load("bilinear", sensor=sensor)
    pooled = SurfaceStats()
    for name in SCANS:
        gt = torch.from_numpy(load_range_image(two_scans / name, sensor))
        pooled.add(predict(up, gt)[0], gt, up.factor, up.offset)
    for name, want in pooled.result().items():
        assert surface["bilinear"][name] == pytest.approx(want)
    table = (compared / "table.md").read_text()
    section = table[table.index("## Error by surface class"):]
    assert "## Protocol" not in section  # once, after both protocols
    for text in ("median |error|", "mean |error|", "fraction with |error| <= 1%", "| Class | pixels | `bicubic` | "
                 "`nearest` | `bilinear` |", "| smooth (< 2%) |", "| mid (2%-10%) |", "| edge (> 10%) |"):
        assert text in section
    smooth = next(line for line in section.splitlines() if line.startswith("| smooth"))
    assert f"| {surface['bicubic']['smooth']['median_abs_m']:.4f} |" in smooth


@pytest.mark.real
@pytest.mark.slow
def test_checkpoint_branch_matches_registry(compared, two_scans, tmp_path):
    from flashsr.models.factory import save_weights

    ckpt = tmp_path / "bicubic.safetensors"
    save_weights(ckpt, create_model("bicubic"), {"model": "bicubic", "sensor": get_sensor().to_dict(), "factor": 4})
    out = tmp_path / "out"
    assert main(["evaluate", "--model", str(ckpt), "--data", str(two_scans), "--protocol", "tulip",
                 "--out", str(out)]) == 0
    rows = read_rows(out)
    assert {r["model"] for r in rows} == {str(ckpt), "bilinear_skip"}  # the strongest baseline by default
    got = {r["frame"]: r for r in rows if r["model"] == str(ckpt)}
    ref = {r["frame"]: r for r in read_rows(compared) if r["model"] == "bicubic" and r["protocol"] == "tulip"}
    assert got.keys() == ref.keys()
    for frame, row in got.items():
        assert row["model"] == str(ckpt)
        assert {k: float(v) for k, v in row.items() if k not in ("model", "frame", "protocol")} == pytest.approx(
            {k: float(v) for k, v in ref[frame].items() if k not in ("model", "frame", "protocol")})


@pytest.fixture
def small_sensor(tmp_path):
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump({"name": "small", "beams": 16, "width": 256, "fov_up_deg": 2.0,
                                    "fov_down_deg": -24.8}))
    return path


@pytest.mark.real
def test_mc_dropout_and_custom_bins(two_scans, small_sensor, tmp_path):
    torch.manual_seed(0)
    out, ckpt = tmp_path / "mc", tmp_path / "lidarsr_tiny.safetensors"
    save_weights(ckpt, create_model("lidarsr_tiny"), {"model": "lidarsr_tiny", "model_kwargs": {},
                                                      "sensor": get_sensor(small_sensor).to_dict(), "factor": 4})
    assert main(["evaluate", "--model", str(ckpt), "--data", str(two_scans), "--limit", "1",
                 "--sensor", str(small_sensor), "--mc-samples", "2", "--protocol", "valid",
                 "--bins", "close:0:10", "mid:10:40", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mc_samples"] == 2 and summary["sensor"]["name"] == "small" and summary["n_frames"] == 1
    mean = summary["results"][str(ckpt)]["valid"]["mean"]
    assert set(mean) >= {"mae_close", "cd_mid", "f1_mid"} and math.isfinite(mean["mae"])
    assert "close MAE" in (out / "table.md").read_text()


@pytest.mark.real
@pytest.mark.parametrize("extra, code, message", [
    ([], 2, "give --model"),
    (["--model", "no_such_model"], 2, "neither a checkpoint file nor a model name"),
    (["--model", "bicubic", "--mc-samples", "2"], 2, "no dropout layer"),
    (["--model", "bicubic", "--bins", "far:60:30"], 2, "edges"),
])
def test_errors_are_clear(two_scans, tmp_path, capsys, extra, code, message):
    assert main(["evaluate", "--data", str(two_scans), "--limit", "1", "--out", str(tmp_path / "o"), *extra]) == code
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_no_scans_is_an_error(tmp_path, capsys):
    assert main(["evaluate", "--model", "nearest", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no scan files" in capsys.readouterr().err


def test_table_marks_undefined_and_nan():
    summary = {"bins": {"far": (30.0, 60.0)}, "dataset": "d", "n_frames": 2, "models": ["m"],
               "sensor": {"name": "s"}, "factor": {"m": 4}, "range_window": [2.0, 80.0], "voxel_size": 0.1,
               "mc_samples": 0, "flashsr_version": "0", "commit": "abc", "protocols": ["valid"],
               "results": {"m": {"valid": {"mean": {"mae": 1.0, "cd_far": math.nan}, "n_undefined": {"cd_far": 2}}}}}
    table = table_markdown(summary)
    assert "| `m` | 1.0000 |" in table and "n/a" in table and "`m` cd_far: 2" in table
    assert "surface class" not in table  # a summary without surface results (e.g. an older one)
    nan = {"n": 0, "fraction": 0.0, "median_abs_m": math.nan, "mean_abs_m": math.nan, "within_1pct": math.nan}
    summary["surface"] = {"m": {"smooth": {"n": 3, "fraction": 1.0, "median_abs_m": 0.5, "mean_abs_m": 0.25,
                                           "within_1pct": 0.75, "median_exact": False}, "mid": nan, "edge": nan}}
    table = table_markdown(summary)
    assert "| smooth (< 2%) | 3 (100.0%) | 0.5000 |" in table and "| edge (> 10%) | 0 (0.0%) | n/a |" in table
    assert "histogram (too many pixels to keep): `m` smooth" in table


def test_mae_is_taken_on_the_raw_prediction_of_a_learned_model(tmp_path):
    """score() takes the MAE on the model's raw prediction; clipping it or copying the measured rows back first
    (what Upsampler.finish does for point clouds) lowers the MAE of a learned model. Interpolations reproduce the
    measured rows, so only a learned model tells the two apart."""
    import numpy as np

    from flashsr.evaluate import scan_frames, score
    from flashsr.infer import Upsampler
    from flashsr.metrics import DEFAULT_BINS, evaluate_frame
    from flashsr.projection import downsample

    sensor = get_sensor("kitti-tulip")
    rng = np.random.default_rng(0)
    gt = rng.uniform(3, 60, (sensor.beams, sensor.width)).astype(np.float32)
    np.save(tmp_path / "frame.npy", gt)
    up = Upsampler.from_name("flash_tiny", random_weights=True)
    (_, _, _, metrics), = score({"m": up}, scan_frames([tmp_path / "frame.npy"], tmp_path, sensor), sensor,
                                ("tulip",), device="cpu", mc_samples=0, voxel_size=0.1, bins=DEFAULT_BINS)
    gt_t = torch.from_numpy(gt)
    low = downsample(gt_t, 4)[None]
    raw, _ = up.predict_raw(low)
    finished = torch.from_numpy(up.finish(low.numpy(), raw, keep="all").range)
    assert metrics["mae"] == pytest.approx(evaluate_frame(raw[0], gt_t, sensor, "tulip", 4)["mae"], rel=1e-6)
    assert evaluate_frame(finished[0], gt_t, sensor, "tulip", 4)["mae"] < 0.9 * metrics["mae"]  # tells them apart


def test_batched_scores_equal_one_frame_at_a_time(real_data):
    """score(batch=B) runs B frames per forward pass and gives the scores of batch=1, in the same order; frames
    of another shape start a new batch."""
    from flashsr.evaluate import scan_frames, score
    from flashsr.infer import Upsampler
    from flashsr.metrics import DEFAULT_BINS
    from flashsr.sensors import get_sensor

    sensor = get_sensor("kitti-tulip")
    files = sorted((real_data / "kitti-hdl64").glob("*.bin"))[:3]
    ups = {"learned": Upsampler.from_name("tulip_tiny", random_weights=True), "bilinear_skip":
           Upsampler.load("bilinear_skip")}
    runs = {b: score(ups, scan_frames(files, files[0].parent, sensor), sensor, ("tulip",), device="cpu",
                     mc_samples=0, voxel_size=0.1, bins=DEFAULT_BINS, batch=b) for b in (1, 2)}
    assert [r[:3] for r in runs[1]] == [r[:3] for r in runs[2]] and len(runs[1]) == 6
    for (_, _, _, one), (_, _, _, two) in zip(runs[1], runs[2]):
        assert one.keys() == two.keys()
        for k in one:
            assert one[k] == pytest.approx(two[k], rel=1e-5, abs=1e-6, nan_ok=True), k


@pytest.mark.real
def test_symlinked_sequence_is_scored(real_data, tmp_path, capfd):
    """A KITTI odometry tree whose ``sequences/00`` is a link to another disk: all 4 frames are scored, under
    their paths in the tree, and nothing reaches stderr."""
    scans = sorted((real_data / "kitti-hdl64").glob("kitti_raw_seqA_*.bin"))[:4]
    root, disk = tmp_path / "kitti", tmp_path / "disk2"
    for folder, frames in ((disk / "velodyne", scans[:2]), (root / "sequences" / "01" / "velodyne", scans[2:])):
        folder.mkdir(parents=True)
        for i, scan in enumerate(frames):
            shutil.copy(scan, folder / f"{i:06d}.bin")
    (root / "sequences" / "00").symlink_to(disk, target_is_directory=True)
    out = tmp_path / "out"
    assert main(["evaluate", "--model", "nearest", "--compare", "--data", str(root), "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["n_frames"] == 4
    assert {r["frame"] for r in read_rows(out)} == {f"sequences/{s}/velodyne/{i:06d}.bin" for s in ("00", "01")
                                                    for i in range(2)}
    assert capfd.readouterr().err == ""


@pytest.mark.real
def test_stderr_is_clean_when_a_bin_is_empty(real_data, tmp_path):
    """VLP-16 scans on their sensor leave the far bin of one frame empty: its metrics are undefined, which
    summary.json (n_undefined) and table.md report; no warning reaches stderr (a child process, since pytest
    would catch the warnings itself)."""
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "flashsr.cli", "evaluate", "--model", "nearest", "--compare",
                          "--data", str(real_data / "velodyne-vlp16"), "--sensor", "vlp16", "--columns", "5",
                          "--out", str(out)], capture_output=True, text=True, timeout=300,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"})
    assert (run.returncode, run.stderr) == (0, "")
    undefined = json.loads((out / "summary.json").read_text())["results"]["nearest"]["tulip"]["n_undefined"]
    assert undefined["mae_far"] == 1 and "Frames with an undefined value, excluded from that mean" in run.stdout


@pytest.mark.real
def test_points_dropped_are_one_note_line(real_data, tmp_path, capfd):
    """A scan with NaN points is scored without them; stderr holds one line naming the file, and no warning
    (two lines, the second a line of flashsr's source) is raised."""
    import warnings

    import numpy as np

    points = np.fromfile(real_data / "kitti-hdl64" / SCANS[0], np.float32).reshape(-1, 4)
    points[:5, 0] = np.nan
    (tmp_path / "data").mkdir()
    points.tofile(tmp_path / "data" / "nan.bin")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["evaluate", "--model", "nearest", "--compare", "--data", str(tmp_path / "data"),
                     "--out", str(tmp_path / "out")]) == 0
    assert not caught
    assert capfd.readouterr().err == (f"note: {tmp_path / 'data' / 'nan.bin'}: dropped 5 of {len(points)} points "
                                      "with NaN/Inf coordinates or coordinates beyond 10000 m\n")


class _FixedOutput(torch.nn.Module):
    """A stub model whose raw prediction is ``out_m`` ``(H, W)`` metres whatever its input."""

    upscale = 4

    def __init__(self, out_m):
        super().__init__()
        from flashsr.projection import to_network

        self.register_buffer("y", to_network(torch.as_tensor(out_m))[None, None])

    def forward(self, x):
        return self.y.expand(x.shape[0], -1, -1, -1)


@pytest.mark.parametrize("protocol", ["tulip", "valid"])
def test_mae_is_that_of_the_raw_prediction_by_hand(tmp_path, protocol):
    """evaluate's MAE is taken on the raw prediction with only the protocol's 2-80 m window applied, whatever
    the Upsampler's own output range (here 2-50 m). GT 20 m everywhere; the model predicts 23 m on the 16
    measured rows (error 3) and, on the 48 other rows, 90 m in columns 0-63 (outside the window: 0, error 20),
    60 m in columns 64-127 (error 40) and 21 m elsewhere (error 1). Copying the measured rows back before the
    MAE gives 3.46875 m, clipping to the Upsampler's 2-50 m (Upsampler.finish) 3.28125 m."""
    import numpy as np

    from flashsr.evaluate import scan_frames, score
    from flashsr.infer import Upsampler
    from flashsr.metrics import DEFAULT_BINS

    sensor = get_sensor("kitti-tulip")
    gt = np.full((sensor.beams, sensor.width), 20.0, np.float32)
    raw = np.full_like(gt, 21.0)
    raw[:, :64], raw[:, 64:128] = 90.0, 60.0
    raw[0::4] = 23.0
    np.save(tmp_path / "frame.npy", gt)
    up = Upsampler(_FixedOutput(raw), sensor=sensor, valid_range=(2.0, 50.0))
    (_, _, _, metrics), = score({"stub": up}, scan_frames([tmp_path / "frame.npy"], tmp_path, sensor), sensor,
                                (protocol,), device="cpu", mc_samples=0, voxel_size=0.1, bins=DEFAULT_BINS)
    by_hand = (16 * 1024 * 3 + 48 * 64 * 20 + 48 * 64 * 40 + 48 * 896 * 1) / (64 * 1024)
    assert by_hand == 4.21875
    assert metrics["mae"] == pytest.approx(by_hand, rel=1e-5)
    assert metrics["mae_near"] == pytest.approx(by_hand, rel=1e-5) and math.isnan(metrics["mae_far"])
