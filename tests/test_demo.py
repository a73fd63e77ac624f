"""The quick-start job: runs end to end on built-in data and the shipped weights beat bicubic on fresh scans."""
import json

import pytest

from flashsr.cli import main
from flashsr.demo import WEIGHTS
from flashsr.train.checkpoint import read_meta


def test_shipped_weights_are_a_flashsr_checkpoint():
    meta = read_meta(WEIGHTS)
    assert meta["model"] == "flash_tiny" and meta["factor"] == 4 and meta["sensor"]["name"] == "kitti-tulip"


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    summary = json.loads((out / "eval_sim" / "summary.json").read_text())
    res = summary["results"]
    mae = {m: res[m]["tulip"]["mean"]["mae"] for m in res}
    # trained on seed-0 simulated streets, scored on an unseen seed: the learned model must beat interpolation
    assert mae[str(WEIGHTS)] < mae["bicubic"]
    assert (out / "upsampled" / "000000.ply").stat().st_size > 0
    assert (out / "figure.png").read_bytes()[:4] == b"\x89PNG"
    # re-running resumes the simulation and replaces only the demo's own outputs
    assert main(["demo", "--out", str(out)]) == 0
