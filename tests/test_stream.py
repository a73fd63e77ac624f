"""Streaming with a deterministic clock: drop-oldest keeps latency bounded, block processes every frame."""
import numpy as np
import pytest

from flashsr.infer import Upsampler
from flashsr.stream import stream


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        assert dt >= -1e-12
        self.t += max(dt, 0.0)


class SlowUpsampler:
    """Takes ``cost`` seconds of the fake clock per frame; returns the points doubled."""

    def __init__(self, clock, cost):
        self.clock, self.cost, self.seen = clock, cost, []

    def upsample(self, points, **kwargs):
        self.seen.append(int(points[0, 0]))
        self.clock.t += self.cost
        return np.concatenate([points, points])


def _frames(n):
    return (np.full((3, 4), i, np.float32) for i in range(n))  # a generator: pulled lazily


def _run(n, cost, policy, rate=10.0):
    clock = FakeClock()
    up = SlowUpsampler(clock, cost)
    results = list(stream(_frames(n), up, rate_hz=rate, policy=policy, clock=clock, sleep=clock.sleep))
    return results, up


def test_drop_oldest_when_slow():
    results, up = _run(10, 0.25, "drop-oldest")
    assert [r.frame_id for r in results] == [0, 2, 5, 7, 9] == up.seen
    assert [r.dropped_before for r in results] == [0, 1, 2, 1, 1]
    assert len(results) + sum(r.dropped_before for r in results) == 10
    assert np.allclose([r.latency_s for r in results], [0.25, 0.30, 0.25, 0.30, 0.35])
    assert np.allclose([r.compute_s for r in results], 0.25)
    assert all(len(r.points) == 6 and (r.points[:, 0] == r.frame_id).all() for r in results)


def test_fast_processing_waits_for_frames_and_drops_nothing():
    results, _ = _run(6, 0.04, "drop-oldest")
    assert [r.frame_id for r in results] == list(range(6))
    assert all(r.dropped_before == 0 for r in results)
    assert np.allclose([r.latency_s for r in results], 0.04)


def test_block_processes_everything_and_latency_grows():
    results, _ = _run(5, 0.25, "block")
    assert [r.frame_id for r in results] == list(range(5))
    assert all(r.dropped_before == 0 for r in results)
    assert np.allclose([r.latency_s for r in results], [0.25 + 0.15 * i for i in range(5)])


def test_directory_source_with_real_upsampler(tmp_path, kitti_scan):
    for i in range(3):
        kitti_scan[i::3].tofile(tmp_path / f"{i:06d}.bin")
    results = list(stream(tmp_path, Upsampler.from_name("nearest"), rate_hz=1000.0, policy="block", drop_beams=4))
    assert [r.frame_id for r in results] == [0, 1, 2]
    assert all(len(r.points) > len(kitti_scan) // 12 and r.latency_s >= r.compute_s > 0 for r in results)


def test_bad_arguments():
    with pytest.raises(ValueError, match="rate_hz"):
        next(stream([], None, rate_hz=0))
    with pytest.raises(ValueError, match="policy"):
        next(stream([], None, policy="newest"))
