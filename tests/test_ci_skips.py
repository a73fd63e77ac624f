"""The CI skip policy of tests/conftest.py: in CI (``CI=true`` or ``FLASHSR_REQUIRE_REAL_DATA=1``) a skip whose
reason is not on ``CI_ALLOWED_SKIPS`` fails the run; outside CI skips stay skips. Runs pytest in-process
(``pytester``) on small test files next to a copy of this suite's conftest."""
from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py").read_text()

TESTS = '''
import pytest

def test_missing_extra():
    pytest.importorskip("flashsr_no_such_extra_module")

def test_allowed():
    pytest.skip("needs a CUDA device (none here)")

@pytest.fixture
def data():
    pytest.skip("data set not found")

def test_fixture_skip(data):
    pass

@pytest.mark.skipif(True, reason="some platform thing")
def test_marked():
    pass

@pytest.mark.xfail(reason="known bug", strict=False)
def test_xfail():
    assert False

def test_passes():
    pass
'''


@pytest.fixture
def suite(pytester, monkeypatch):
    for var in ("CI", "FLASHSR_REQUIRE_REAL_DATA"):
        monkeypatch.delenv(var, raising=False)
    pytester.makeconftest(CONFTEST)
    pytester.makepyfile(test_skips=TESTS)
    return pytester


def test_outside_ci_skips_stay_skips(suite):
    result = suite.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, skipped=4, xfailed=1)
    assert result.ret == 0


@pytest.mark.parametrize("env", [("CI", "true"), ("FLASHSR_REQUIRE_REAL_DATA", "1")])
def test_in_ci_unexpected_skips_fail(suite, monkeypatch, env):
    monkeypatch.setenv(*env)
    result = suite.runpytest("-p", "no:cacheprovider", "-rfE")
    # importorskip in the test fails it; a fixture's skip and a skipif marker error at setup; the allowed reason
    # still skips, an xfail stays an xfail
    result.assert_outcomes(passed=1, failed=1, errors=2, skipped=1, xfailed=1)
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.stdout.fnmatch_lines(["*not on CI_ALLOWED_SKIPS*flashsr_no_such_extra_module*"])


def test_in_ci_a_module_skipped_at_import_fails_the_session(suite, monkeypatch):
    suite.makepyfile(test_module_skip='import pytest\nonnx = pytest.importorskip("flashsr_no_such_extra_module")\n'
                                      'def test_x():\n    pass\n')
    monkeypatch.setenv("CI", "true")
    result = suite.runpytest("-p", "no:cacheprovider", "test_module_skip.py")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.stdout.fnmatch_lines(["*modules skipped in CI*", "*test_module_skip.py*flashsr_no_such_extra_module*"])
    monkeypatch.setenv("CI", "false")
    outside = suite.runpytest("-p", "no:cacheprovider", "test_module_skip.py")
    assert outside.ret == pytest.ExitCode.NO_TESTS_COLLECTED  # pytest's own code for "only skipped modules"
    assert "modules skipped in CI" not in outside.stdout.str()
