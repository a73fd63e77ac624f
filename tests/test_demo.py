"""The quick-start job: runs end to end on built-in data, and the default shipped model beats every interpolation
baseline on fresh simulated scans (and on the real KITTI scans, where they are found) on MAE, CD, IoU and F1."""
import json

import pytest

from flashsr.cli import main
from flashsr.models.interpolate import BASELINES
from flashsr.models.pretrained import default_model, shipped_models, weights_path
from flashsr.models.factory import read_meta


@pytest.mark.parametrize("name", sorted(shipped_models()))
def test_shipped_weights_are_flashsr_checkpoints_of_their_name(name):
    meta, entry = read_meta(weights_path(name)), shipped_models()[name]
    assert meta["model"] == entry.get("model", name) and meta["factor"] == 4
    assert meta["sensor"]["name"] == entry.get("sensor", "kitti-tulip")


def _beats_every_baseline(summary: dict, model: str) -> None:
    res = {m: res["tulip"]["mean"] for m, res in summary["results"].items()}
    for baseline in BASELINES:
        for metric, better in (("mae", min), ("cd", min), ("iou", max), ("f1", max)):
            ours, theirs = res[model][metric], res[baseline][metric]
            assert better(ours, theirs) == ours and ours != theirs, (metric, baseline, ours, theirs)


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, real_data):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    # trained on seed-0 simulated streets, scored on an unseen seed: the learned model must beat interpolation
    _beats_every_baseline(json.loads((out / "eval_sim" / "summary.json").read_text()), default_model())
    _beats_every_baseline(json.loads((out / "eval_kitti" / "summary.json").read_text()), default_model())
    assert (out / "upsampled" / "000000.ply").stat().st_size > 0
    assert (out / "figure.png").read_bytes()[:4] == b"\x89PNG"
    # re-running resumes the simulation and replaces only the demo's own outputs
    assert main(["demo", "--out", str(out)]) == 0
