"""``--threads N`` on ``upsample`` and ``evaluate`` (``stream``'s in ``tests/test_stream_cli.py``): the model runs
with that many torch threads, the output does not depend on it, the process's setting is restored afterwards, and
a bad value is refused before any work."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flashsr.cli import main
from flashsr.commands import _errors

pytestmark = pytest.mark.real


def test_upsample_threads_are_used_and_restored(kitti_scan, tmp_path, monkeypatch):
    (tmp_path / "in").mkdir()
    kitti_scan.tofile(tmp_path / "in" / "scan.bin")
    seen, real_set = [], torch.set_num_threads
    monkeypatch.setattr(torch, "set_num_threads", lambda n: (seen.append(n), real_set(n))[1])
    before = torch.get_num_threads()
    outputs = {}
    for threads in ("1", "2"):
        out = tmp_path / f"out{threads}"
        assert main(["upsample", str(tmp_path / "in"), "-o", str(out), "--model", "bilinear_skip", "--sensor",
                     "hdl64e-kitti", "--drop-beams", "4", "--threads", threads]) == 0
        outputs[threads] = np.fromfile(out / "scan.bin", np.float32)
    assert seen == [1, before, 2, before] and torch.get_num_threads() == before
    np.testing.assert_array_equal(outputs["1"], outputs["2"])


@pytest.mark.parametrize("verb", ["upsample", "evaluate"])
def test_bad_threads_are_refused(verb, tmp_path, capsys):
    argv = {"upsample": ["upsample", "x.bin", "-o", str(tmp_path / "o"), "--model", "bilinear_skip"],
            "evaluate": ["evaluate", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--model", "nearest"]}
    assert main(argv[verb] + ["--threads", "0"]) == 2
    assert capsys.readouterr().err == "error: --threads must be >= 1, got 0\n"
    assert list(tmp_path.iterdir()) == []


def test_omp_num_threads_wins_over_a_default(monkeypatch):
    class Args:
        threads = None

    before = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    with _errors.model_threads(Args(), default=1) as n:
        assert n == before
    monkeypatch.delenv("OMP_NUM_THREADS")
    with _errors.model_threads(Args(), default=1) as n:
        assert n == 1
    assert torch.get_num_threads() == before
