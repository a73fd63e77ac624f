"""Two CPU processes under torchrun (gloo): both ranks end with the same weights, equal to rank 0's checkpoint."""
import json
import os
import socket
import subprocess
import sys

import pytest
import yaml

from flashsr.models.factory import load_model
from flashsr.train.distributed import state_hash

from conftest import tiny_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_ranks_end_identical(tiny_root, tmp_path):
    cfg = tmp_path / "ddp.yaml"
    cfg.write_text(yaml.safe_dump(tiny_config(tiny_root, tmp_path / "out", epochs=2)))
    hashes = tmp_path / "hashes"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={free_port()}", "-m", "flashsr.cli", "train", "--config", str(cfg)]
    env = os.environ | {"OMP_NUM_THREADS": "1", "FLASHSR_RANK_HASH_DIR": str(hashes)}
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "on cpu x2" in run.stdout
    h0, h1 = ((hashes / f"rank{r}.sha256").read_text() for r in (0, 1))
    assert h0 == h1
    model, _ = load_model(tmp_path / "out" / "last.safetensors")
    assert state_hash(model) == h0
    steps = [json.loads(line)["step"] for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    assert max(steps) == 4  # 8 frames / (2 ranks x batch 2) = 2 steps per epoch: the ranks split the data
