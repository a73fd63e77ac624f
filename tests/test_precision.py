"""Precision chosen at load time (``flashsr.precision``, ``--amp auto``): never bf16 where the CPU emulates it,
only where it measured faster and predicted the same; the CPU flags read from ``/proc/cpuinfo``."""
from __future__ import annotations

import pytest
import torch

from flashsr import precision
from flashsr.hardware import cpu_features, native_bf16
from flashsr.infer import Upsampler


@pytest.fixture
def upsampler() -> Upsampler:
    return Upsampler.load("tulip_tiny")


def test_cpu_flags_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16\nbugs\t: none\n")
    assert cpu_features(info) == ["avx512_bf16", "avx512f", "avx2"]
    assert native_bf16(["amx_bf16"]) and native_bf16(["avx512_bf16"]) and not native_bf16(["avx512f", "avx2"])
    assert cpu_features(tmp_path / "missing") == []


def test_emulated_bf16_is_never_chosen_or_timed(upsampler, monkeypatch):
    monkeypatch.setattr(precision, "_timed", lambda *a: pytest.fail("timed although bf16 is emulated"))
    upsampler.amp = True
    choice = precision.choose_amp(upsampler, features=["avx512f", "avx2"])
    assert not choice.amp and not upsampler.amp and "emulated" in choice.reason and not choice.measured




@pytest.mark.parametrize("fp32_s, amp_s, shift_m, chosen", [
    (1.0, 0.5, 0.0, True),     # native, 2x faster, same prediction
    (1.0, 0.95, 0.0, False),   # native but only 1.05x faster
    (1.0, 0.5, 0.05, False),   # faster, but predictions 5 cm apart
])
def test_native_bf16_only_where_faster_and_the_same(upsampler, monkeypatch, fp32_s, amp_s, shift_m, chosen):
    def timed(run, device, repeats):
        out = run()  # sets upsampler.amp for the mode being timed
        return (amp_s, out + shift_m) if upsampler.amp else (fp32_s, out)

    monkeypatch.setattr(precision, "_timed", timed)
    choice = precision.choose_amp(upsampler, features=["amx_bf16"])
    assert choice.amp is chosen and upsampler.amp is chosen
    assert f"{fp32_s / amp_s:.2f}x float32's speed" in choice.reason


def test_real_timing_on_this_cpu_with_the_flags_forced(upsampler):
    """The measurement itself runs (both modes timed, their difference small); the verdict depends on the CPU."""
    choice = precision.choose_amp(upsampler, features=["avx512_bf16"], repeats=1)
    speedup, diff = choice.reason.split(": ", 1)[1].split(", mean |difference| ")
    assert float(speedup.split("x")[0].split()[-1]) > 0 and float(diff.split(" m")[0]) < precision.TOLERANCE_M


def test_probe_is_the_models_input_size(upsampler):
    probe = precision.probe_image(upsampler)
    assert probe.shape == (1, 16, 1024) and bool((probe >= 1.7).all() and (probe <= 80).all())


def test_cli_amp_modes(monkeypatch, tmp_path, kitti_scan, capsys):
    from flashsr.cli import main

    monkeypatch.delenv("FLASHSR_AMP")  # conftest pins float32; here the default must be auto
    seen = []
    monkeypatch.setattr(precision, "choose_amp", lambda up, **kw: seen.append("auto") or precision.Precision(
        False, "float32: measured", measured=True))
    kitti_scan.tofile(tmp_path / "scan.bin")
    base = ["upsample", str(tmp_path / "scan.bin"), "--model", "bilinear_skip", "--drop-beams", "4", "--overwrite"]
    for flags in ([], ["--amp", "off"], ["--amp"]):
        assert main(base + ["-o", str(tmp_path / f"out{len(flags)}")] + flags) == 0
    assert seen == ["auto"] and "precision: float32: measured" in capsys.readouterr().err
    assert main(base + ["-o", str(tmp_path / "o"), "--amp", "maybe"]) == 2
    monkeypatch.setenv("FLASHSR_AMP", "auto")
    assert main(base + ["-o", str(tmp_path / "env")]) == 0 and seen == ["auto", "auto"]
    monkeypatch.setenv("FLASHSR_AMP", "maybe")
    capsys.readouterr()
    assert main(base + ["-o", str(tmp_path / "bad")]) == 2
    assert capsys.readouterr().err.startswith("error: FLASHSR_AMP=maybe: expected one of auto, on, off")
