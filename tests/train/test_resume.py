"""A run killed (SIGKILL) in the middle of an epoch and resumed ends bit-identical to an uninterrupted one."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from flashsr.models.factory import read_meta
from flashsr.train.checkpoint import load_state

from conftest import tiny_config

ENV = os.environ | {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


#: The child's ``sitecustomize``: before the 7th optimiser step (after step 6 was taken and logged) touch the file
#: and wait to be killed.
HALT_AFTER_STEP_6 = """
import time
from pathlib import Path

import flashsr.train.loop as loop

_step = loop._step


def _halting_step(run, *args, **kwargs):
    if run.step == 6:
        Path({halted!r}).touch()
        time.sleep(3600)
    return _step(run, *args, **kwargs)


loop._step = _halting_step
"""


def command(cfg_path: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "flashsr.cli", "train", "--config", str(cfg_path), *extra]


def write_config(root: Path, folder: Path) -> Path:
    path = folder / f"{folder.name}.yaml"
    folder.mkdir()
    path.write_text(yaml.safe_dump(tiny_config(root, folder / "out", epochs=3)))
    return path


def losses(out: Path) -> list[tuple]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r.get("loss"), r.get("lr"), r.get("val_mae")) for r in rows]


@pytest.mark.slow
def test_killed_run_resumes_bit_exactly(tiny_root, tmp_path):
    full_cfg, part_cfg = write_config(tiny_root, tmp_path / "full"), write_config(tiny_root, tmp_path / "part")
    full = subprocess.run(command(full_cfg), env=ENV, capture_output=True, text=True, timeout=300)
    assert full.returncode == 0, full.stderr

    halted = tmp_path / "halted"  # the child touches it after step 6 (epoch 2 of 3, 4 steps per epoch), then waits
    hook = tmp_path / "hook"
    hook.mkdir()  # the child's sitecustomize wraps the loop's optimiser step: no test hook in the package
    (hook / "sitecustomize.py").write_text(HALT_AFTER_STEP_6.format(halted=str(halted)))
    with open(tmp_path / "child.log", "w") as log:
        child = subprocess.Popen(command(part_cfg), env=ENV | {"PYTHONPATH": os.pathsep.join(
                                     [str(hook), *filter(None, [os.environ.get("PYTHONPATH")])])},
                                 stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300
        while not halted.exists() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=60) == -signal.SIGKILL, (tmp_path / "child.log").read_text()
    out = tmp_path / "part" / "out"
    assert read_meta(out / "last.safetensors")["epoch"] == 1  # killed after the epoch-1 checkpoint
    assert max(step for step, *_ in losses(out)) == 6

    resumed = subprocess.run(command(part_cfg, "--resume"), env=ENV, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    a, b = load_file(str(tmp_path / "full/out/last.safetensors")), load_file(str(out / "last.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sa, sb = load_state(tmp_path / "full/out/last.state.pt"), load_state(out / "last.state.pt")
    moments = [(s["optimizer"]["state"][i]["exp_avg"], s["optimizer"]["state"][i]["exp_avg_sq"])
               for s in (sa, sb) for i in (0, len(s["optimizer"]["state"]) - 1)]
    assert all(torch.equal(x, y) for x, y in zip(moments[0] + moments[1], moments[2] + moments[3]))
    assert (sa["step"], sa["epoch"]) == (sb["step"], sb["epoch"]) == (12, 3) and sa["best_mae"] == sb["best_mae"]
    assert losses(out) == losses(tmp_path / "full" / "out")  # same curve, no duplicate steps from the killed run
