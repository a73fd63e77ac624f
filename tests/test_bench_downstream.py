"""benchmarks/bench_downstream.py: tiny simulated drives end to end, the folder window, the policies' clouds,
the capture poses check."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_downstream
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return bench_downstream


def _run(tmp_path, *args: str) -> str:
    """The benchmark's stdout for ``args`` (one point order), run in ``tmp_path``; it must exit 0."""
    pytest.importorskip("kiss_icp", reason="kiss-icp (the downstream extra) is not installed")
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_downstream.py"), *args, "--orders", "1"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    return out.stdout


def _model_rows(text: str) -> dict[str, list[str]]:
    """The cells after the label of every model row of a benchmark table, by label."""
    return {r.split("|")[1].strip(): r.split("|")[2:5] for r in text.splitlines() if r.startswith("| `")}


def test_the_downstream_benchmark_scores_simulated_drives_and_says_what_passes(tmp_path):
    text = _run(tmp_path, "--drives", "sim:1:3", "sim:2:3", "--models", "bilinear_skip", "--keep", "all")
    assert "## sim:1:3: 3 frames, reference: poses file" in text and "## sim:2:3: 3 frames" in text
    first = text.split("## sim:2:3")[0]
    rows = [line for line in first.splitlines() if line.startswith("| ")]
    assert [r.split("|")[1].strip() for r in rows[1:]] == ["high-res scan", "low-res input (rows 0::4)",
                                                          "`bilinear_skip` keep=all"]
    verdict = first.strip().splitlines()[-1]
    assert verdict.startswith("- `bilinear_skip` keep=all ") and ("passes" in verdict or "fails" in verdict)
    pooled = text.split("## Mean over all 2 drives")[1].split("## Mean over")[0]
    cells = {r.split("|")[1].strip(): r.split("|")[2:5] for r in pooled.splitlines() if r.startswith("| ")}
    per_drive = [_model_rows(part) for part in text.split("## Mean over")[0].split("## sim:")[1:]]
    ates = [float(d["`bilinear_skip` keep=all"][1].split("±")[0]) for d in per_drive]
    assert float(cells["`bilinear_skip` keep=all"][1]) == pytest.approx(sum(ates) / 2, abs=1e-4)
    low_ates = [float(part.split("| low-res input (rows 0::4) |")[1].split("|")[1].split("±")[0])
                for part in text.split("## Mean over")[0].split("## sim:")[1:]]
    diff, se = pooled.split("| `bilinear_skip` keep=all |")[1].split("|")[3].split("±")
    assert float(diff) == pytest.approx((sum(ates) - sum(low_ates)) / 2, abs=2e-4) and float(se) >= 0
    assert "| low-res input (rows 0::4) |" in pooled and pooled.count("| - | - |") == 1


def test_a_folder_drive_takes_the_frames_window(tmp_path):
    load_drive = _bench().load_drive
    name, scans, poses = load_drive("sim:2:4", "vlp16-x4", tmp_path)
    assert name == "sim:2:4" and len(scans) == 4 and poses.shape == (4, 4, 4)
    _, window, part = load_drive(str(tmp_path / "sim2"), "vlp16-x4", tmp_path, (1, 3))
    assert len(window) == 2 and (window[0] == scans[1]).all() and (part == poses[1:3]).all()


def test_the_policies_clouds_are_what_upsample_gives(tmp_path):
    import numpy as np

    from flashsr.infer import Upsampler

    bench = _bench()
    _, scans, _ = bench.load_drive("sim:4:2", "hdl64e-kitti", tmp_path)
    up = Upsampler.load("tulip_tiny")
    keeps = ["all", "confident", "0.5"]
    for placement in (None, "grid", "measured"):
        up.placement = placement
        clouds = bench.policy_clouds(up, scans, keeps)
        for keep in keeps:
            for scan, cloud in zip(scans, clouds[keep]):
                assert np.array_equal(cloud, up.upsample(scan, drop_beams=4, keep=keep))
        assert len(clouds["confident"][0]) < len(clouds["all"][0])


def test_a_capture_whose_poses_file_is_short_is_refused(tmp_path, real_data):
    pytest.importorskip("ouster.sdk", reason="ouster-sdk (the sensors extra) is not installed")
    pcap = real_data / "pcap" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
    poses = tmp_path / "short_poses.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SystemExit, match="1 poses for the 3 complete rotations"):
        _bench().load_drive(f"capture:{pcap}:{poses}", "os1-128", tmp_path)


def test_the_ground_brackets_option_gives_one_confident_variant_each(tmp_path):
    rows = _model_rows(_run(tmp_path, "--drives", "sim:1:3", "--models", "tulip_tiny", "--keep", "all",
                            "confident", "--ground-brackets", "model", "off"))
    assert list(rows) == ["`tulip_tiny` keep=all", "`tulip_tiny` keep=confident (0.7)",
                          "`tulip_tiny` keep=confident (0.7, ground brackets off)"]
    points = {label: float(cells[0].replace(",", "")) for label, cells in rows.items()}
    on, off = "`tulip_tiny` keep=confident (0.7)", "`tulip_tiny` keep=confident (0.7, ground brackets off)"
    assert points[on] > points[off]


def test_the_screen_option_adds_an_unscreened_variant_for_a_model_with_a_screen(tmp_path):
    rows = _model_rows(_run(tmp_path, "--drives", "sim:1:3", "--models", "tulip_tiny_vlp16", "bilinear_skip",
                            "--keep", "confident", "--screen", "model", "off"))
    screened, unscreened = "`tulip_tiny_vlp16` keep=confident (0.7)", "`tulip_tiny_vlp16` keep=confident (0.7, no screen)"
    assert list(rows) == [screened, unscreened, "`bilinear_skip` keep=confident (0.7)"]  # bilinear_skip: no screen
    points = {label: float(cells[0].replace(",", "")) for label, cells in rows.items()}
    assert points[screened] < points[unscreened]


def test_the_placement_option_gives_one_variant_each(tmp_path):
    rows = _model_rows(_run(tmp_path, "--drives", "sim:1:3", "--models", "bilinear_skip", "--keep", "all",
                            "confident", "--placement", "grid", "measured"))
    assert list(rows) == ["`bilinear_skip` keep=all (grid placement)",
                          "`bilinear_skip` keep=confident (0.7, grid placement)",
                          "`bilinear_skip` keep=all (measured placement)",
                          "`bilinear_skip` keep=confident (0.7, measured placement)"]
    points = {label: cells[0] for label, cells in rows.items()}
    assert points["`bilinear_skip` keep=all (grid placement)"] == points["`bilinear_skip` keep=all (measured placement)"]


def test_the_pooled_tables_give_the_paired_difference_and_name_the_ties(capsys):
    bench = _bench()

    def drive(ate: float, rpe: float) -> dict:
        row = lambda a, r: {"points": 2.0, "ate": a, "rpe": r}  # noqa: E731
        return {bench.HIGH: row(0.01, 0.01), bench.LOW: row(0.1, 0.02), "model": {**row(ate, rpe), "points": 5.0}}

    # ATE 0.02 below the input on every drive (no spread: not a tie); RPE +0.002 and -0.001 (mean +0.0005,
    # standard error 0.0015: a tie that the point estimate reads as a failure)
    bench.print_pooled([drive(0.08, 0.022), drive(0.08, 0.019)])
    text = capsys.readouterr().out.split("## Mean over the")[0]
    assert "| model | 5 | 0.0800 | 0.0205 | -0.0200 ± 0.0000 | +0.0005 ± 0.0015 |" in text
    assert "| low-res input (rows 0::4) | 2 | 0.1000 | 0.0200 | - | - |" in text
    assert "- model fails RPE (RPE within one standard error of the input's: a tie)" in text
