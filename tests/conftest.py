"""Shared fixtures. Real scans are found through ``FLASHSR_REAL_DATA`` (default ``../shared/data/real`` next to the
repository); tests that need them skip with a reason when the folder is absent (a user's clone), and CI sets
``FLASHSR_REQUIRE_REAL_DATA=1`` (see .ci/run) so that a missing folder fails there instead of skipping.

In CI (``CI=true`` or ``FLASHSR_REQUIRE_REAL_DATA=1``) any skip fails the run unless its reason is on
``CI_ALLOWED_SKIPS`` below: a missing extra (onnx, onnxruntime, matplotlib) or a broken flashsr module must not
pass as a quiet skip there (tests/test_ci_skips.py checks the hooks)."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from flashsr.data import real_data_root


# The commands' --amp auto times bf16 against float32 where the CPU does bf16 natively (AMX, AVX-512 bf16) and says
# so; the tests run float32 everywhere, so that their outputs and messages do not depend on the session's CPU
# (subprocesses inherit it). tests/test_precision.py tests the auto mode itself.
os.environ["FLASHSR_AMP"] = "off"

pytest_plugins = ("pytester",)  # tests/test_ci_skips.py runs pytest on small test files with this conftest


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Folder of real scans (``kitti-hdl64/``, ``nuscenes-hdl32/``, ...)."""
    root = real_data_root()
    if not (root / "kitti-hdl64").is_dir():
        if os.environ.get("FLASHSR_REQUIRE_REAL_DATA") == "1":
            pytest.fail(f"real data required but not found at {root} (set FLASHSR_REAL_DATA)")
        pytest.skip(f"real scans not found at {root}; set FLASHSR_REAL_DATA to the shared/data/real folder")
    return root


@pytest.fixture(scope="session")
def kitti_scan(real_data: Path) -> np.ndarray:
    """A real KITTI raw scan in native order, ``(N, 4)`` float32."""
    return np.fromfile(real_data / "kitti-hdl64" / "kitti_raw_seqA_0000000000.bin", dtype=np.float32).reshape(-1, 4)


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    np.random.seed(0)
    yield


# ------------------------------------------------------------------------------------------- skips in CI
# A skip hides a broken install: ``importorskip("onnxruntime")`` (or of a flashsr module) turns a missing extra
# into a quiet "s". In CI (``CI=true``, or ``FLASHSR_REQUIRE_REAL_DATA=1`` as .ci/run sets) every skip fails the
# run unless its reason matches an entry here. Keep the list short; each entry says why that skip is legitimate
# on a CI machine. Deselected tests (``-m "not slow"``) and xfails are not skips.
CI_ALLOWED_SKIPS: list[tuple[str, str]] = [
    # CI machines are CPU-only (the Makefile installs the CPU build of torch); GPU checks run where a GPU is lent,
    # and a test that needs one skips with a reason starting "needs a CUDA device".
    (r"^needs a CUDA device", "CPU-only CI machines"),
]


def ci_strict_skips() -> bool:
    """Whether unexpected skips fail the run (CI=true, or FLASHSR_REQUIRE_REAL_DATA=1)."""
    return (os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
            or os.environ.get("FLASHSR_REQUIRE_REAL_DATA") == "1")


def skip_reason(report: pytest.CollectReport | pytest.TestReport) -> str:
    longrepr = report.longrepr
    text = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return text.removeprefix("Skipped: ")


def skip_allowed(reason: str) -> bool:
    return any(re.search(pattern, reason) for pattern, _ in CI_ALLOWED_SKIPS)


def _unexpected_skip(report: pytest.CollectReport | pytest.TestReport) -> bool:
    return (report.skipped and not hasattr(report, "wasxfail") and ci_strict_skips()
            and not skip_allowed(skip_reason(report)))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A test that skips in CI for a reason not on ``CI_ALLOWED_SKIPS`` fails instead (the reason is kept)."""
    outcome = yield
    report = outcome.get_result()
    if _unexpected_skip(report):
        report.outcome = "failed"
        report.longrepr = (f"skipped in CI for a reason not on CI_ALLOWED_SKIPS (tests/conftest.py): "
                           f"{skip_reason(report)}\n(a missing extra or data set? install it, or allow the reason "
                           "there with a comment saying why)")


_COLLECT_SKIPS: list[tuple[str, str]] = []


def pytest_sessionstart(session):
    _COLLECT_SKIPS.clear()


def pytest_collectreport(report):
    """A whole module skipped at import (module-level ``importorskip``) in CI: recorded, fails the session."""
    if _unexpected_skip(report):
        _COLLECT_SKIPS.append((report.nodeid, skip_reason(report)))


def pytest_sessionfinish(session, exitstatus):
    if _COLLECT_SKIPS and exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter):
    if _COLLECT_SKIPS:
        terminalreporter.section("modules skipped in CI (not on CI_ALLOWED_SKIPS in tests/conftest.py)", red=True)
        for nodeid, reason in _COLLECT_SKIPS:
            terminalreporter.line(f"FAILED {nodeid}: skipped: {reason}", red=True)
