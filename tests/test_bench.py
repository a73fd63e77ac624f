"""``flashsr benchmark`` on CPU with tiny configs: Table III layout, ratios, onnxruntime next to PyTorch, JSON."""
import json

import pytest

from flashsr.bench import ratios
from flashsr.cli import main

pytest.importorskip("onnxruntime")


def test_benchmark_tiny_models(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main(["benchmark", "--models", "flash_tiny,tulip_tiny", "--repeats", "3", "--modes", "eager,onnx",
               "--mc-samples", "2", "--mc-batch", "2", "--width", "256", "--warmup", "1", "--threads", "1",
               "--peak-size", "256", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    header = next(line for line in text.splitlines() if line.startswith("Method"))
    assert [cell.strip() for cell in header.split("|")] == ["Method", "eager", "onnx"]  # ORT next to PyTorch
    assert "flash_tiny/tulip_tiny [eager] = " in text and "flash_tiny/tulip_tiny [onnx] = " in text
    assert "tulip_tiny+MC(2)/flash_tiny [eager] = " in text and "flash_tiny+MC(2)/flash_tiny [eager] = " in text
    data = json.loads(out.read_text())
    assert {"cpu", "torch", "threads", "device_name"} <= set(data["machine"]) and data["machine"]["threads"] == 1
    rows = {(r["label"], r["mode"]): r for r in data["results"]}
    assert set(rows) == {("flash_tiny", "eager"), ("flash_tiny", "onnx"), ("flash_tiny+MC(2)", "eager"),
                         ("tulip_tiny", "eager"), ("tulip_tiny", "onnx"), ("tulip_tiny+MC(2)", "eager")}
    for r in rows.values():
        assert r["repeats"] == 3 and 0 < r["latency_median_s"] <= r["latency_p90_s"]
        assert r["throughput_fps"] == pytest.approx(1 / r["latency_median_s"]) and r["peak_mb"] is not None
    assert rows[("flash_tiny", "eager")]["params"] > 0
    # efficiency against this machine: FLOPs per call, the rate achieved and its share of the measured peak
    assert data["machine"]["peak_gflops"]["float32"] > 0 and "matrix-product peak here, GFLOP/s: float32" in text
    for r in rows.values():
        assert r["gflop"] > 0 and r["gflops"] == pytest.approx(r["gflop"] / r["latency_median_s"])
        assert r["peak_fraction"] == pytest.approx(r["gflops"] / data["machine"]["peak_gflops"]["float32"])
    assert rows[("flash_tiny", "onnx")]["gflop"] == rows[("flash_tiny", "eager")]["gflop"]  # same products
    mc = rows[("flash_tiny+MC(2)", "eager")]["gflop"]
    assert rows[("flash_tiny", "eager")]["gflop"] < mc < 2 * rows[("flash_tiny", "eager")]["gflop"]  # encoder once


def test_unknown_model_refused(capsys):
    assert main(["benchmark", "--models", "nope", "--repeats", "1"]) == 2
    assert "nope" in capsys.readouterr().err


def test_ratios():
    stats = [{"label": "flash", "mode": "eager", "time_per_frame_s": 0.18},
             {"label": "tulip", "mode": "eager", "time_per_frame_s": 0.14},
             {"label": "tulip+MC(20)", "mode": "eager", "time_per_frame_s": 1.4}]
    r = ratios(stats)
    assert r["flash/tulip [eager]"] == pytest.approx(0.18 / 0.14)
    assert r["tulip+MC(20)/flash [eager]"] == pytest.approx(1.4 / 0.18)
    assert r["tulip+MC(20)/tulip [eager]"] == pytest.approx(10.0)  # the cost of MC(20) in plain passes
    assert len(r) == 3


@pytest.mark.slow
def test_compile_and_bf16_modes(capsys):
    # a small peak product: on a CPU without native bf16 (AMD Zen 3) the default 4096-square bf16 product is
    # emulated and takes minutes
    assert main(["benchmark", "--models", "bicubic", "--modes", "eager,compile,bf16", "--repeats", "2",
                 "--mc-samples", "0", "--width", "256", "--warmup", "1", "--peak-size", "256"]) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if line.startswith("Method"))
    assert [cell.strip() for cell in header.split("|")] == ["Method", "eager", "compile", "bf16"]
    compiled = next(line for line in text.splitlines() if line.startswith("bicubic") and "| compile |" in line)
    assert compiled.endswith(" | 1 graph(s) compiled")  # the compiled path really ran


def test_int8_mode_quantises_the_linear_layers(tmp_path, capsys):
    from torch import nn

    from flashsr.flops import quantize_linear
    from flashsr.models import create_model

    model = create_model("flash_tiny").eval()
    quantised = quantize_linear(model)
    assert not any(type(m) is nn.Linear for m in quantised.modules())
    assert any(type(m) is nn.Linear for m in model.modules())  # the original is left alone
    out = tmp_path / "b.json"
    assert main(["benchmark", "--models", "flash_tiny", "--modes", "eager,bf16,int8", "--repeats", "2",
                 "--mc-samples", "0", "--width", "128", "--warmup", "1", "--peak-size", "256",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data["machine"]["peak_gflops"]) == {"float32", "bfloat16", "int8"}
    from flashsr.hardware import FAST_PRECISION_FLAGS

    assert set(data["machine"]["cpu_features"]) <= set(FAST_PRECISION_FLAGS)  # whether AMX / VNNI are there
    fractions = {r["mode"]: r["peak_fraction"] for r in data["results"]}
    assert set(fractions) == {"eager", "bf16", "int8"} and all(f > 0 for f in fractions.values())



def test_compile_that_falls_back_to_eager_is_a_failed_row(monkeypatch, tmp_path, capsys):
    """torch.compile with suppressed errors runs the model eagerly without a word; the benchmark counts the
    graphs dynamo compiled for the row and reports a compile row with none as failed, not as compiled timings."""
    import torch

    def failing(gm, example_inputs):
        raise RuntimeError("no compiler here")

    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda model, **kw: real(model, backend=failing))
    out = tmp_path / "b.json"
    with torch._dynamo.config.patch(suppress_errors=True):  # dynamo's own patcher restores its config intact
        assert main(["benchmark", "--models", "bilinear", "--modes", "eager,compile", "--repeats", "1",
                     "--mc-samples", "0", "--width", "64", "--warmup", "0", "--peak-size", "64", "--json",
                     str(out)]) == 1
    assert "failed: bilinear [compile]: torch.compile ran the model eagerly (no graph compiled)" in \
        capsys.readouterr().out
    rows = {r["mode"]: r for r in json.loads(out.read_text())["results"]}
    assert rows["compile"]["compiled_graphs"] == 0 and rows["eager"]["compiled_graphs"] is None
    torch._dynamo.reset()
