"""``--ray``: up-sampling and evaluation on a Ray cluster (:mod:`flashsr.fleet`) give the one-machine outputs byte
for byte, resume after the driver is killed, survive a killed worker, and refuse a bad address or a missing Ray.

One local Ray instance (``num_cpus=2``) is shared by the module; the runs that must start their own (a killed
driver, a bad address) run the command in a subprocess."""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from flashsr.cli import main

ray = pytest.importorskip("ray", reason="the ray extra is not installed: pip install 'flashsr[ray]'")

REPO = Path(__file__).resolve().parents[1]
UPSAMPLE = ["--model", "tulip_tiny", "--drop-beams", "4", "--batch", "2"]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def scans(tmp_path_factory, real_data) -> Path:
    """20 real KITTI scans (5 drives' frames, each thinned 4 ways: every 4th point from another offset)."""
    root = tmp_path_factory.mktemp("in") / "drive"
    root.mkdir()
    for i in range(5):
        points = np.fromfile(real_data / "kitti-hdl64" / f"kitti_raw_seqA_000000000{i}.bin", np.float32)
        for k in range(4):
            points.reshape(-1, 4)[k::4].tofile(root / f"scan_{i}{k}.bin")
    return root


@pytest.fixture(scope="module")
def one_machine(scans, tmp_path_factory) -> Path:
    """The scans up-sampled without --ray (the reference)."""
    out = tmp_path_factory.mktemp("one")
    assert main(["upsample", str(scans), "-o", str(out), *UPSAMPLE]) == 0
    return out


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "flashsr.cli", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_scans_upsampled_on_ray_are_byte_identical(scans, one_machine, tmp_path, capsys):
    out = tmp_path / "ray"
    assert main(["upsample", str(scans), "-o", str(out), *UPSAMPLE, "--ray", "--actors", "2"]) == 0
    captured = capsys.readouterr()
    assert "written 20, skipped 0 existing, failed 0" in captured.out
    assert "ray: 20 scan(s) in" in captured.err and "on 2 actor(s), peak memory per actor" in captured.err
    assert _hashes(out) == _hashes(one_machine) and len(_hashes(out)) == 20


def test_a_capture_upsampled_on_ray_is_byte_identical(real_data, tmp_path, capsys):
    capture = str(real_data / "pcap" / "hdl32_example.pcap")
    args = ["--model", "bilinear_skip", "--batch", "2"]
    assert main(["upsample", capture, "-o", str(tmp_path / "one"), *args]) == 0
    assert main(["upsample", capture, "-o", str(tmp_path / "ray"), *args, "--ray"]) == 0
    one, out = _hashes(tmp_path / "one"), _hashes(tmp_path / "ray")
    assert out == one and len(one) >= 2
    lines = [line.split(" (in ")[0] for line in capsys.readouterr().out.splitlines()]
    assert lines[:2] == lines[2:] and lines[1].startswith("written ")  # the same counts as one machine


def test_file_uris_in_and_out(scans, one_machine, tmp_path):
    some = tmp_path / "some"
    some.mkdir()
    for name in ("scan_00.bin", "scan_01.bin", "scan_10.bin", "scan_11.bin"):  # two chunks, as in one_machine
        shutil.copy(scans / name, some)
    out = tmp_path / "uri_out"
    assert main(["upsample", some.as_uri(), "-o", out.as_uri(), *UPSAMPLE, "--ray"]) == 0
    assert _hashes(out) == {n: h for n, h in _hashes(one_machine).items() if n in _hashes(some)}


def test_evaluate_on_ray_gives_the_same_table(scans, tmp_path, capsys):
    args = ["evaluate", "--model", "tulip_tiny", "--compare", "bilinear", "--data", str(scans), "--limit", "3",
            "--device", "cpu"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), "--ray", "--actors", "2"]) == 0
    for name in ("metrics.csv", "summary.json", "table.md"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "one" / name).read_bytes(), name


def test_a_killed_worker_loses_no_scan(scans, one_machine, tmp_path, capsys):
    out = tmp_path / "ray"
    rc: list[int] = []
    run = threading.Thread(target=lambda: rc.append(main(["upsample", str(scans), "-o", str(out), *UPSAMPLE,
                                                          "--ray", "--actors", "2"])))
    run.start()
    deadline = time.monotonic() + 90
    while not list(out.glob("*.bin")) and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = [pid for pid in _descendants(os.getpid()) if "MapWorker" in _cmdline(pid)]
    assert workers, "no Ray worker found to kill"
    os.kill(workers[0], signal.SIGKILL)
    run.join(180)
    assert rc == [0]
    assert _hashes(out) == _hashes(one_machine)  # every scan, none half-written, no temporary file left


def test_a_rerun_after_the_driver_was_killed_resumes(scans, one_machine, tmp_path, capsys):
    out = tmp_path / "ray"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    driver = subprocess.Popen([sys.executable, "-m", "flashsr.cli", "upsample", str(scans), "-o", str(out),
                               *UPSAMPLE, "--ray", "local"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("*.bin"))) < 2 and time.monotonic() < deadline and driver.poll() is None:
            time.sleep(0.05)
    finally:
        os.killpg(driver.pid, signal.SIGKILL)  # the driver and the Ray it started
        driver.wait()
    assert main(["upsample", str(scans), "-o", str(out), *UPSAMPLE, "--ray"]) == 0
    skipped = int(re.search(r"skipped (\d+) existing", capsys.readouterr().out)[1])
    assert 2 <= skipped < 20, skipped  # what the killed run finished is kept, the rest is done now
    assert set(_hashes(out)) == set(_hashes(one_machine))  # every scan, no temporary file left
    # A resumed run batches the scans still to do differently (a last chunk of one), and the actor runs 1 torch
    # thread where one machine runs 2: a learned model's outputs then equal a fresh run's up to float32 rounding.
    for name in _hashes(out):
        got, want = (np.fromfile(root / name, np.float32).reshape(-1, 4) for root in (out, one_machine))
        assert got.shape == want.shape and np.abs(got - want).max() < 1e-3, name


def test_a_bad_address_is_one_line_and_exit_2(scans, tmp_path):
    done = _cli("upsample", str(scans), "-o", str(tmp_path / "o"), *UPSAMPLE, "--ray", "127.0.0.1:1")
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [done.stderr.strip()] and "--ray 127.0.0.1:1: no Ray cluster answers" \
        in done.stderr
    assert not (tmp_path / "o").exists()


def test_without_ray_the_option_says_what_to_install(scans, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    rc = main(["upsample", str(scans), "-o", str(tmp_path / "o"), *UPSAMPLE, "--ray"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "pip install 'flashsr[ray]'" in err and len(err.strip().splitlines()) == 1
    assert main(["upsample", str(scans), "-o", str(tmp_path / "o"), *UPSAMPLE, "--actors", "3"]) == 2
    assert "--actors applies to --ray runs only" in capsys.readouterr().err


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""
