"""ONNX / TorchScript export: parity with PyTorch at batch 1-3 (dynamic batch), matmul FFT for FLASH, CLI."""
import pytest

from flashsr.cli import main
from flashsr.export import export, parity
from flashsr.models import create_model

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")


@pytest.mark.parametrize("name", ["flash_tiny", "tulip_tiny", "bicubic"])
def test_onnx_parity_dynamic_batch(name):
    model = create_model(name).eval()
    data = export(model, "onnx", 16, 256)
    diffs = parity(model, data, "onnx", 16, 256, batches=(1, 2, 3))
    assert max(diffs.values()) < 1e-4, diffs
    # FLASH's FFT is exported as matmuls (no DFT op), on a copy: the caller's model keeps torch.fft
    assert not {node.op_type for node in onnx.load_from_string(data).graph.node} & {"DFT", "STFT"}
    assert {m.fft_backend for m in model.modules() if hasattr(m, "fft_backend")} <= {"torch"}


@pytest.mark.slow
def test_torchscript_parity():
    model = create_model("flash_tiny").eval()
    diffs = parity(model, export(model, "torchscript", 16, 256), "torchscript", 16, 256)
    assert max(diffs.values()) < 1e-4, diffs


def test_cli_writes_checked_file_and_refuses_existing(tmp_path, capsys):
    out = tmp_path / "m.onnx"
    args = ["export", "--model", "bicubic", "--format", "onnx", "--out", str(out), "--width", "256"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "batch 1: max abs diff" in text and "batch 2: max abs diff" in text
    data = out.read_bytes()
    assert main(args) == 2 and out.read_bytes() == data
    assert [p.name for p in tmp_path.iterdir()] == ["m.onnx"]  # no temporary files left
