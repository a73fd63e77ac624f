"""``flashsr stream`` when the file system fails under it: a full disk (here a file-size limit, which fails the
MCAP writes the same way without needing a full disk) ends the stream with exit 1, one stderr line naming the MCAP
file and the OS's reason, and no temporary file; a failure found only when the file is finished is reported the
same way."""
from __future__ import annotations

import resource
import signal
import subprocess
import sys

import numpy as np
import pytest

from flashsr.live.publish import Publisher, PublishError

pytestmark = pytest.mark.real


def _limited(limit_bytes: int):
    def apply() -> None:  # in the child: a write past the limit fails with EFBIG instead of killing it
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return apply


def test_a_failing_mcap_write_is_one_line_and_leaves_nothing(real_data, tmp_path):
    out = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "flashsr.cli", "stream", "--pcap", str(real_data / "pcap" / "hdl32_example.pcap"),
           "--rate", "max", "--policy", "block", "--model", "bilinear_skip", "--mcap", str(out)]
    child = subprocess.run(cmd, capture_output=True, text=True, timeout=120, preexec_fn=_limited(300_000))
    lines = child.stderr.strip().splitlines()
    assert child.returncode == 1, child.stderr
    assert lines[-1] == f"error: stream failed: --mcap {out}: cannot write (File too large); the unfinished file " \
                        "is deleted", child.stderr
    assert len(lines) == 2 and lines[0].startswith("stream: replaying"), child.stderr  # the start line, the error
    assert list(tmp_path.iterdir()) == []


class _FailingWriter:
    def close(self) -> None:
        raise RuntimeError("FoxgloveError: MCAP error: No space left on device (os error 28)")


def test_a_file_that_cannot_be_finished_is_deleted_and_raised(tmp_path):
    out = tmp_path / "run.mcap"
    publisher = Publisher(mcap=out)
    points = np.zeros((10, 5), np.float32)
    publisher.publish(points, points, "velodyne", 0.0)
    real, publisher._writer = publisher._writer, _FailingWriter()
    with pytest.raises(PublishError, match=r"cannot finish the file \(MCAP error: No space left on device"):
        publisher.close()
    real.close()
    publisher.close()  # safe to call again: nothing more to report
    assert list(tmp_path.iterdir()) == []
