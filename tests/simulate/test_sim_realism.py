"""The default scenes look like KITTI urban scans, and are hard for interpolation where real scans are."""
import numpy as np
import pytest

from flashsr.projection import project
from flashsr.sensors import get_sensor
from flashsr.simulate import LABELS, SceneConfig, Simulator, generate_scene, simulate_scan

TULIP = get_sensor("kitti-tulip")
STATS = ("empty fraction", "median range m", "fraction 0-30 m", "fraction 30-60 m")


def _stats(points: np.ndarray) -> np.ndarray:
    """Empty-pixel fraction of the 64x1024 TULIP image, median range and the 0-30 / 30-60 m fractions of pixels."""
    r = project(points, TULIP).range
    v = r[r > 0]
    return np.array([(r == 0).mean(), np.median(v), (v < 30).mean(), ((v >= 30) & (v < 60)).mean()])


@pytest.mark.real
def test_default_scenes_match_real_kitti_statistics(real_data):
    """Simulated HDL-64E scans (6 scenes x 2 frames) against the 7 real KITTI scans, all projected to the TULIP
    64x1024 image.

    Tolerance: the simulated mean of each statistic must lie inside the range spanned by the real scans, widened by
    25% of that range on each side. The real scans come from only three places (five are consecutive frames of one
    drive), so their range understates how much KITTI urban scenes vary; asking for more than "inside the real
    spread" would fit the simulator to three streets. Measured (real min-max, real mean / sim mean with the
    defaults; the first simulator, ``--preset legacy``, in brackets): empty 0.216-0.287, 0.236 / 0.226 (0.250);
    median 7.24-9.19 m, 7.80 / 7.47 m (7.79); 0-30 m 0.932-0.984, 0.968 / 0.968 (0.967); 30-60 m 0.015-0.061,
    0.029 / 0.025 (0.028). The statistics of the sim-to-real work (point count, collisions, empty runs, the ego
    shadow, range jumps) are in test_sim_sensor_model.py and benchmarks/bench_sim_realism.py.
    Each simulated scan must also be plausible on its own (empty 0.1-0.45, median 4-16 m).
    """
    files = sorted((real_data / "kitti-hdl64").glob("*.bin"))
    assert len(files) >= 5
    real = np.array([_stats(np.fromfile(f, dtype=np.float32).reshape(-1, 4)) for f in files])
    sims = []
    for seed in range(6):
        sim = Simulator("hdl64e-kitti", generate_scene(SceneConfig(), seed, frames=16), seed=seed)
        sims += [_stats(sim.scan(frame).points) for frame in (0, 15)]
    sims = np.array(sims)
    lo, hi = real.min(axis=0), real.max(axis=0)
    margin = 0.25 * (hi - lo)
    mean = sims.mean(axis=0)
    table = "\n".join(f"{name}: real {a:.3f}-{b:.3f}, sim {m:.3f}" for name, a, b, m in zip(STATS, lo, hi, mean))
    assert ((mean >= lo - margin) & (mean <= hi + margin)).all(), table
    assert ((sims[:, 0] > 0.1) & (sims[:, 0] < 0.45) & (sims[:, 1] > 4) & (sims[:, 1] < 16)).all(), sims


def _keys(x: np.ndarray, a: float = -0.5) -> np.ndarray:
    """Keys' cubic convolution kernel (bicubic, a = -0.5)."""
    x = np.abs(x)
    near = (a + 2) * x ** 3 - (a + 3) * x ** 2 + 1
    far = a * x ** 3 - 5 * a * x ** 2 + 8 * a * x - 4 * a
    return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


def _bicubic_rows(low: np.ndarray, factor: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Vertical bicubic up-sampling of ``low`` ``(h, W)`` whose rows sit at full-resolution rows ``0, factor, ...``;
    returns the ``(h * factor, W)`` image and the ``(4, h * factor)`` low-res rows each output row used."""
    h = low.shape[0]
    s = np.arange(h * factor) / factor
    k0 = np.floor(s).astype(int)
    taps = np.stack([np.clip(k0 + j, 0, h - 1) for j in range(-1, 3)])
    weights = np.stack([_keys(s - (k0 + j)) for j in range(-1, 3)])
    return np.einsum("th,thw->hw", weights, low[taps]), taps


def _jump(a: np.ndarray, b: np.ndarray, rel: float) -> np.ndarray:
    return (a > 0) & (b > 0) & (np.abs(a - b) > rel * np.minimum(a, b))


def test_bicubic_fails_at_object_edges_not_on_flat_ground():
    """16 -> 64 rows by bicubic interpolation of simulated KITTI images: the error at object edges (a >25% range
    jump to a vertical or horizontal neighbour) is far above the error on flat ground (road/sidewalk/terrain pixels
    whose neighbours are all within 10%). Pixels whose four source rows include an empty pixel are left out, so
    both groups measure geometry only. Measured: edges 2.85 m mean / 0.80 m median (3.5k pixels), flat ground
    0.10 m / 0.04 m (28k pixels)."""
    edge_err, flat_err = [], []
    ground = [LABELS["road"], LABELS["sidewalk"], LABELS["terrain"]]
    for seed in range(3):
        scan = simulate_scan("hdl64e-kitti", seed=seed)
        image = project(scan.points, TULIP)
        gt = image.range.astype(np.float64)
        label = np.where(image.index >= 0, scan.labels[np.maximum(image.index, 0)] & 0xFFFF, 0)
        low = gt[0::4]
        pred, taps = _bicubic_rows(low)
        valid = (gt > 0) & (np.arange(64)[:, None] % 4 != 0) & (low[taps] > 0).all(axis=0)
        neighbours = [np.vstack([gt[1:], np.zeros((1, 1024))]), np.vstack([np.zeros((1, 1024)), gt[:-1]]),
                      np.roll(gt, 1, axis=1), np.roll(gt, -1, axis=1)]
        edge = valid & np.any([_jump(gt, n, 0.25) for n in neighbours], axis=0)
        flat = valid & np.isin(label, ground) & ~np.any([_jump(gt, n, 0.10) for n in neighbours], axis=0)
        err = np.abs(pred - gt)
        edge_err.append(err[edge])
        flat_err.append(err[flat])
    edge_err, flat_err = np.concatenate(edge_err), np.concatenate(flat_err)
    assert len(edge_err) > 1000 and len(flat_err) > 10_000
    assert edge_err.mean() > 1.0 and edge_err.mean() > 10 * flat_err.mean()
    assert np.median(edge_err) > 5 * np.median(flat_err)
