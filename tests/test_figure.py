"""``flashsr figure`` on a real KITTI scan: the figure is written, its numbers are ``flashsr evaluate``'s for that
frame, MC panels, and refusals."""
import csv
import json

import numpy as np
import pytest

from flashsr.cli import main
from flashsr.sensors import get_sensor, sensor_from_dict
from flashsr.models import create_model
from flashsr.models.factory import save_weights
from flashsr.viz import Panel, comparison_figure

pytest.importorskip("matplotlib")

SCAN = "kitti_raw_seqA_0000000000.bin"


@pytest.mark.real
@pytest.mark.slow
def test_figure_numbers_are_the_evaluation_numbers(real_data, tmp_path, capsys):
    scan = real_data / "kitti-hdl64" / SCAN
    fig = tmp_path / "fig.png"
    assert main(["figure", str(scan), "--model", "bicubic", "nearest", "--out", str(fig)]) == 0
    printed = {line.split(":")[0]: line for line in capsys.readouterr().out.splitlines()}
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 50_000
    frame = tmp_path / "one"
    frame.mkdir()
    (frame / SCAN).symlink_to(scan)
    assert main(["evaluate", "--model", "bicubic", "--compare", "nearest", "--data", str(frame), "--protocol",
                 "valid", "--out", str(tmp_path / "eval")]) == 0
    with open(tmp_path / "eval" / "metrics.csv") as f:
        rows = {r["model"]: r for r in csv.DictReader(f)}
    surface = json.loads((tmp_path / "eval" / "summary.json").read_text())["surface"]
    for model in ("bicubic", "nearest"):
        r = rows[model]
        assert (f"{model}: MAE {float(r['mae']):.3f} m, CD {float(r['cd']):.3f} m², IoU {float(r['iou']):.3f}, "
                f"F1 {float(r['f1']):.3f} (valid protocol)") == printed[model]
        s = {c: f"{surface[model][c]['median_abs_m']:.3f}" for c in ("smooth", "mid", "edge")}
        assert (f"{model} by surface: median |error| smooth {s['smooth']}, mid {s['mid']}, edge {s['edge']} m"
                == printed[f"{model} by surface"])
    # an existing output needs --overwrite; the input is never the output
    assert main(["figure", str(scan), "--model", "bicubic", "--out", str(fig)]) == 2
    assert main(["figure", str(scan), "--model", "bicubic", "--out", str(fig), "--overwrite", "--bev", "0"]) == 0
    assert main(["figure", str(scan), "--model", "bicubic", "--out", str(scan), "--overwrite"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


@pytest.mark.real
def test_figure_with_mc_checkpoint_and_mixed_factors(real_data, tmp_path, capsys):
    scan = real_data / "kitti-hdl64" / SCAN
    ckpt = tmp_path / "run" / "best.safetensors"
    ckpt.parent.mkdir()
    save_weights(ckpt, create_model("tulip_tiny", dropout=0.2), {
        "model": "tulip_tiny", "model_kwargs": {"dropout": 0.2}, "sensor": get_sensor().to_dict(), "factor": 4})
    fig = tmp_path / "fig.svg"
    assert main(["figure", str(scan), "--model", str(ckpt), "bicubic", "--mc-samples", "2", "--bev", "0",
                 "--out", str(fig)]) == 0
    out = capsys.readouterr().out
    assert "run/best: MAE" in out and "MC(2)" in out and "bicubic: MAE" in out and "run/best by surface: median" in out
    svg = fig.read_text()
    assert "MC-dropout std" in svg and "run/best: |error|" in svg and "bicubic: |error|" in svg
    assert "median |error| smooth" in svg
    # models that keep different input rows cannot share one input panel
    two = tmp_path / "two.safetensors"
    save_weights(two, create_model("bicubic", upscale=2), {"model": "bicubic", "model_kwargs": {"upscale": 2},
                                                            "sensor": get_sensor().to_dict(), "factor": 2})
    assert main(["figure", str(scan), "--model", str(two), "bicubic", "--out", str(tmp_path / "x.png")]) == 2
    assert "different input rows" in capsys.readouterr().err


def test_comparison_figure_draws_every_panel(tmp_path):
    gt = np.random.default_rng(0).uniform(2, 60, (16, 64)).astype(np.float32)
    gt[3] = 0
    panels = [Panel("a: x", gt * 1.01, np.full_like(gt, 0.1)), Panel("b: y", gt)]
    sensor = sensor_from_dict({"name": "s", "beams": 16, "width": 64, "fov_up_deg": 2.0, "fov_down_deg": -24.8})
    svg = comparison_figure(tmp_path / "f.svg", gt, panels, factor=4, sensor=sensor, bev_m=100).read_text()
    for title in ("input: 4 of 16 beams", "ground truth", "a: x", "a: |error|", "a: MC-dropout std", "b: y",
                  "b: |error|", "ground truth: 960 points", "b: 960 points"):
        assert title in svg
    assert "b: MC-dropout std" not in svg
    no_bev = comparison_figure(tmp_path / "g.svg", gt, panels[1:], factor=4).read_text()
    assert "points" not in no_bev and "a: x" not in no_bev
