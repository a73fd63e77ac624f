"""One Ouster path (issue 22): evaluate, prepare, upsample and stream see a rotation the same way, its points
projected on the rows of their rings (the SDK's destaggered image lies 10x farther from the measured points)."""
import numpy as np
import pytest

from flashsr.evaluate import capture_frames
from flashsr.infer import Upsampler, low_res_input
from flashsr.projection import downsample, project, unproject
from flashsr.sources import open_capture

OS1_128 = "pcap/OS-1-128_v2.3.0_1024x10_lb_n3.pcap"


@pytest.fixture(scope="module")
def capture(real_data):
    return open_capture(real_data / OS1_128)


def test_evaluate_and_upsample_see_the_same_points_for_a_rotation(capture):
    """evaluate's ground truth of a rotation is the image upsample projects from its points, and the rows 0::4
    evaluate gives the model are upsample's ``--drop-beams 4`` input, pixel for pixel."""
    sensor = capture.sensor
    name, load = next(capture_frames(capture, sensor, limit=1))
    rot = next(iter(capture))
    truth = load()
    np.testing.assert_array_equal(truth, project(rot.points, sensor, rows=rot.rows).range)
    up = Upsampler.from_name("bilinear_skip")
    _, model_input = low_res_input(rot.points, sensor, up.factor, up.offset, drop_beams=4, rows=rot.rows)
    np.testing.assert_array_equal(downsample(truth, 4), model_input.range)
    assert name.endswith("_r000000")


def test_prepare_writes_the_image_evaluate_scores(capture, tmp_path):
    from flashsr.data.prepare import prepare_capture

    prepare_capture(capture, tmp_path, progress=False)
    written = sorted(tmp_path.glob("*/*.npy"))
    assert len(written) == 3
    for path, (_, load) in zip(written, capture_frames(capture, capture.sensor)):
        np.testing.assert_array_equal(np.load(path), load())


def test_the_projected_image_lies_on_the_measured_points(capture):
    """The measured decision: the projected image's pixels lie within 0.05 m of a measured point on average."""
    from scipy.spatial import cKDTree

    rot = next(iter(capture))
    truth = next(capture_frames(capture, capture.sensor, limit=1))[1]()
    distance = cKDTree(rot.points[:, :3]).query(unproject(truth, capture.sensor))[0]
    assert distance.mean() < 0.05
