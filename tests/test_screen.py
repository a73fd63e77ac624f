"""The point screen (flashsr.screen): its features against a slow reference, its file, its place in the policy."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from flashsr.cli import main
from flashsr.confidence import ground_level
from flashsr.infer import Upsampler, low_res_input
from flashsr.screen import FEATURES, PointScreen, screen_features
from flashsr.sensors import get_sensor
from flashsr.simulate import simulate_scan

VLP = get_sensor("vlp16-x4")


def _rel(a: float, b: float) -> float:
    return abs(a - b) / min(a, b) if a > 0 and b > 0 else 1.0


def _slow_features(low, out, interp, sensor, factor, offset, level):
    """:func:`screen_features` pixel by pixel, the obvious way, for one frame ``(h, W)``/``(H, W)``."""
    h, w = low.shape
    elev = np.radians(sensor.row_elevations_deg())
    heights = sensor.row_heights_m()
    rows = []
    for r in range(out.shape[0]):
        for c in range(w):
            if out[r, c] <= 0 or (r - offset) % factor == 0 and 0 <= (r - offset) // factor < h:
                continue
            p = out[r, c]
            f = [np.log1p(p), min(max((p - interp[r, c]) / max(interp[r, c], 1e-3), -0.1), 0.1) * 10]
            for s in (1, 2, 3):
                for side in (-s, s):
                    f.append(min(_rel(p, out[r, (c + side) % w]), 0.2) * 5)
            k, j = divmod(r - offset, factor)
            if r > offset and k < h - 1:
                def jump(row, col):
                    return min(_rel(low[row, col % w], low[row + 1, col % w]), 1.0)

                def rough(row):
                    return min(max(_rel(low[row, c], low[row, (c - 1) % w]),
                                   _rel(low[row, c], low[row, (c + 1) % w])), 0.2) * 5
                f += [jump(k, c), rough(k), rough(k + 1), jump(k, c - 1), jump(k, c + 1),
                      jump(k + 1, c) if k + 1 < h - 1 else 1.0, jump(k - 1, c) if k > 0 else 1.0, j / factor]
            else:
                f += [0.0] * 8
            z = p * np.sin(elev[r]) + heights[r]
            f += [min(max(z - level, -1), 5), min(max(p * np.cos(elev[r]) / 50, 0), 2)]
            rows.append(f)
    return np.array(rows, np.float32)


@pytest.mark.parametrize("factor,offset", [(4, 0), (4, 2), (2, 1)])
def test_features_match_a_slow_reference(factor, offset):
    rng = np.random.default_rng(factor + offset)
    sensor = VLP
    h = (sensor.beams - offset + factor - 1) // factor
    w = 12
    low = rng.uniform(3, 40, (h, w)).astype(np.float32)
    low[rng.random((h, w)) < 0.15] = 0
    out = rng.uniform(3, 40, (sensor.beams, w)).astype(np.float32)
    out[rng.random(out.shape) < 0.3] = 0
    out[offset::factor] = low
    interp = rng.uniform(3, 40, out.shape).astype(np.float32)
    measured = out.copy()
    measured[np.arange(sensor.beams) % factor != offset % factor] = 0
    measured[:offset] = 0
    elev = np.radians(sensor.row_elevations_deg())[:, None]
    xyz = np.stack([measured * np.cos(elev), np.zeros_like(measured),
                    measured * np.sin(elev) + sensor.row_heights_m()[:, None]], -1)[measured > 0]
    level = ground_level(xyz)
    level = -sensor.mount_height_m if level is None else level
    got = screen_features(low[None], out[None], interp[None], sensor, factor, offset)
    want = _slow_features(low, out, interp, sensor, factor, offset, level)
    assert got.shape == (len(want), len(FEATURES)) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _screen(bias: float, threshold: float = 0.5, hidden: int = 4) -> PointScreen:
    """A screen that rates every point off with probability sigmoid(bias)."""
    z = np.zeros
    return PointScreen((z((hidden, len(FEATURES)), np.float32), z(hidden, np.float32), z((hidden, hidden), np.float32),
                        z(hidden, np.float32), z((1, hidden), np.float32), np.array([bias], np.float32)), threshold)


def test_p_off_is_the_perceptron_torch_computes():
    rng = np.random.default_rng(0)
    net = torch.nn.Sequential(torch.nn.Linear(len(FEATURES), 8), torch.nn.ReLU(), torch.nn.Linear(8, 8),
                              torch.nn.ReLU(), torch.nn.Linear(8, 1))
    screen = PointScreen(tuple(t.detach().numpy() for t in net.state_dict().values()), 0.5)
    x = rng.normal(size=(50, len(FEATURES))).astype(np.float32)
    want = torch.sigmoid(net(torch.from_numpy(x))[:, 0]).detach().numpy()
    np.testing.assert_allclose(screen.p_off(x), want, rtol=1e-5, atol=1e-6)


def test_a_screen_file_round_trips_and_bad_files_are_named(tmp_path):
    screen = _screen(1.5, threshold=0.4)
    path = tmp_path / "s.safetensors"
    screen.save(path)
    back = PointScreen.load(path, 0.4)
    assert all(np.array_equal(a, b) for a, b in zip(screen.weights, back.weights)) and back.threshold == 0.4
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="junk.safetensors: not a point screen file"):
        PointScreen.load(junk, 0.5)
    with pytest.raises(ValueError, match="finite"):
        _screen(float("nan"))
    tensors = {k: v for k, v in zip(("w1", "b1", "w2", "b2", "w3", "b3"), screen.weights)}
    tensors["b3"] = np.array([np.inf], np.float32)
    save_file(tensors, str(tmp_path / "inf.safetensors"), {"features": json.dumps(list(FEATURES))})
    with pytest.raises(ValueError, match="inf.safetensors: a point screen's weights must be finite"):
        PointScreen.load(tmp_path / "inf.safetensors", 0.5)
    del tensors["w2"]
    save_file(tensors, str(tmp_path / "part.safetensors"), {"features": json.dumps(list(FEATURES))})
    with pytest.raises(ValueError, match="part.safetensors: no w2"):
        PointScreen.load(tmp_path / "part.safetensors", 0.5)
    save_file(dict(zip(("w1", "b1", "w2", "b2", "w3", "b3"), screen.weights)), str(tmp_path / "old.safetensors"),
              {"features": json.dumps(["range"])})
    with pytest.raises(ValueError, match="old.safetensors: the screen was trained on features"):
        PointScreen.load(tmp_path / "old.safetensors", 0.5)
    with pytest.raises(ValueError, match="threshold"):
        PointScreen.load(path, 0.0)


def test_the_screen_refuses_weights_of_the_wrong_shape():
    w = _screen(0.0).weights
    with pytest.raises(ValueError, match="6 arrays"):
        PointScreen(w[:5], 0.5)
    with pytest.raises(ValueError, match="6 arrays"):
        PointScreen((np.zeros((4, 3), np.float32),) + w[1:], 0.5)


@pytest.fixture(scope="module")
def vlp_scan() -> np.ndarray:
    return simulate_scan("vlp16-x4", seed=9100).points


def test_the_shipped_vlp16_model_screens_only_its_confident_output(vlp_scan):
    up = Upsampler.load("tulip_tiny_vlp16")
    assert up.screen is not None
    with_screen = up.upsample(vlp_scan, drop_beams=4)
    every = up.upsample(vlp_scan, drop_beams=4, keep="all")
    screen, up.screen = up.screen, None
    without = up.upsample(vlp_scan, drop_beams=4)
    assert np.array_equal(up.upsample(vlp_scan, drop_beams=4, keep="all"), every)  # keep=all: never screened
    n = len(low_res_input(vlp_scan, VLP, 4, drop_beams=4)[0])
    assert np.array_equal(with_screen[:n], without[:n])  # measured points bit-exact
    # the screened points are a subset of the unscreened ones, fewer but still more than the input's
    kept = {tuple(p) for p in without[n:, :3]}
    assert all(tuple(p) in kept for p in with_screen[n:, :3])
    assert n < len(with_screen) - n < len(without) - n
    up.screen = _screen(10.0)  # rates every point off: only the measured points stay
    assert len(up.upsample(vlp_scan, drop_beams=4)) == n
    up.screen = _screen(-10.0)  # rates none off
    assert np.array_equal(up.upsample(vlp_scan, drop_beams=4), without)
    up.screen = screen


def test_the_cli_no_screen_flag_gives_the_unscreened_output(vlp_scan, tmp_path):
    scan = tmp_path / "scan.npy"
    np.save(scan, vlp_scan)
    outs = {}
    for flag, name in (([], "a"), (["--no-screen"], "b")):
        assert main(["upsample", str(scan), "--model", "tulip_tiny_vlp16", "--drop-beams", "4", "--format", "npy",
                     "-o", str(tmp_path / name), *flag]) == 0
        outs[name] = np.load(next((tmp_path / name).rglob("*.npy")))
    up = Upsampler.load("tulip_tiny_vlp16")
    assert np.array_equal(outs["a"], up.upsample(vlp_scan, drop_beams=4))
    up.screen = None
    assert np.array_equal(outs["b"], up.upsample(vlp_scan, drop_beams=4))


def test_the_training_script_trains_a_screen_and_reports_the_held_out_drive():
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "train_screen.py"
    out = subprocess.run([sys.executable, str(script), "tulip_tiny_vlp16", "--threshold", "0.5", "--seeds", "9100",
                          "9101", "--frames", "1", "--epochs", "1"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "held-out drive 9101" in out.stdout and "the screen keeps" in out.stdout
