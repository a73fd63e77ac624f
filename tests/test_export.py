"""ONNX / TorchScript export: parity with PyTorch at batch 1-3 (dynamic batch), matmul FFT for FLASH, CLI."""
import copy

import pytest
import torch

from flashsr.cli import main
from flashsr.export import example_input, export, parity
from flashsr.models import create_model
from flashsr.models.flash import FrequencyAwareAttention
from flashsr.models.layers import SwinBlock

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")


def with_live_frequency_branch(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give FLASH's frequency branch weight in the output. In a fresh model it is ~1e-8: the branch reads the
    channel mean of the block's LayerNorm output, which is 0 for the initial weight 1 / bias 0, so an export with
    a wrong DFT would still match. Non-uniform LayerNorm weights and biases in front of every FA block, alpha 1
    and a non-trivial gate make it count (checked: the output moves by > 0.05 when alpha is set back to 0)."""
    gen = torch.Generator().manual_seed(seed)
    blocks = [b for b in model.modules() if isinstance(b, SwinBlock) and isinstance(b.attn, FrequencyAwareAttention)]
    assert blocks, "no frequency-aware attention in this model"
    with torch.no_grad():
        for block in blocks:
            c = block.norm1.weight.numel()
            block.norm1.weight.copy_(0.5 + torch.rand(c, generator=gen))
            block.norm1.bias.copy_(0.2 * torch.randn(c, generator=gen))
            block.attn.alpha.fill_(1.0)
            block.attn.gate.weight.fill_(0.7)
            block.attn.gate.bias.fill_(-0.3)
        off = copy.deepcopy(model)
        for module in off.modules():
            if isinstance(module, FrequencyAwareAttention):
                module.alpha.fill_(0.0)
        x = example_input(1, 16, 256)
        assert (model(x) - off(x)).abs().max() > 0.05  # the branch matters, so a DFT error shows in the parity
    return model


@pytest.mark.parametrize("name", ["flash_tiny", "tulip_tiny", "bicubic"])
def test_onnx_parity_dynamic_batch(name):
    model = create_model(name).eval()
    if name.startswith("flash"):
        with_live_frequency_branch(model)
    data = export(model, "onnx", 16, 256)
    diffs = parity(model, data, "onnx", 16, 256, batches=(1, 2, 3))
    assert max(diffs.values()) < 1e-4, diffs
    # FLASH's FFT is exported as matmuls (no DFT op), on a copy: the caller's model keeps torch.fft
    assert not {node.op_type for node in onnx.load_from_string(data).graph.node} & {"DFT", "STFT"}
    assert {m.fft_backend for m in model.modules() if hasattr(m, "fft_backend")} <= {"torch"}


@pytest.mark.slow
def test_torchscript_parity():
    model = with_live_frequency_branch(create_model("flash_tiny").eval())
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


def test_overwrite_replaces_an_earlier_export_never_the_checkpoint(tmp_path, capsys):
    """``--overwrite`` replaces an earlier export; the checkpoint itself, named directly, through a symlink or a
    hard link, is refused (exit 2) whatever the flag (tests/test_cli_errors.py has the refusals)."""
    from pathlib import Path

    ckpt = tmp_path / "v.safetensors"
    ckpt.write_bytes((Path(__file__).resolve().parents[1] / "flashsr" / "weights" /
                      "flash_tiny_sim.safetensors").read_bytes())
    original = ckpt.read_bytes()
    out = tmp_path / "v.pt"
    out.write_bytes(b"an earlier export")
    args = ["export", "--model", str(ckpt), "--format", "torchscript", "--width", "256", "--out", str(out)]
    assert main(args) == 2 and out.read_bytes() == b"an earlier export"
    assert main(args + ["--overwrite"]) == 0
    assert out.read_bytes()[:2] == b"PK"  # a TorchScript zip
    assert main(["export", "--model", str(ckpt), "--format", "torchscript", "--width", "256", "--out", str(ckpt),
                 "--overwrite"]) == 2
    assert ckpt.read_bytes() == original
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.pt", "v.safetensors"]


def test_onnx_parity_of_a_gated_clamped_residual_model():
    torch.manual_seed(0)
    model = create_model("tulip_tiny", residual="bilinear_skip", residual_init="default", residual_gate=0.1,
                         residual_clamp=True).eval()
    data = export(model, "onnx", 16, 256)
    diffs = parity(model, data, "onnx", 16, 256, batches=(1, 2))
    assert max(diffs.values()) < 1e-4, diffs
