"""The FLOP counter against hand counts, and the matrix-product peak."""
import pytest
import torch
from torch import nn

from flashsr.flops import count_flops, matmul_peak_gflops, model_flops
from flashsr.models import create_model


class Small(nn.Module):
    """conv 1->4 (3x3, same), a linear 16->8 over the last axis, an attention-like batched product."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(1, 4, 3, padding=1)
        self.fc = nn.Linear(16, 8)

    def forward(self, x):
        y = self.fc(self.conv(x))                 # (1, 4, 8, 8)
        return y @ y.transpose(-1, -2)            # (1, 4, 8, 8) x (1, 4, 8, 8)


def test_counts_match_a_hand_count():
    x = torch.rand(1, 1, 8, 16)
    conv = 2 * 4 * 1 * 3 * 3 * 8 * 16            # 2 * C_out * C_in * k * k * H * W
    fc = 2 * 16 * 8 * (1 * 4 * 8)                 # 2 * in * out * rows
    bmm = 2 * 4 * 8 * 8 * 8                       # 2 * batch * n * m * k
    assert model_flops(Small(), x) == conv + fc + bmm


def test_element_wise_work_is_not_counted():
    x = torch.rand(64, 64)
    assert count_flops(lambda: torch.softmax(x, -1) + x.exp()) == 0
    assert count_flops(lambda: x @ x) == 2 * 64**3


@pytest.mark.parametrize("name", ["flash_tiny", "tulip_tiny"])
def test_model_flops_scale_with_the_input_width(name):
    model = create_model(name).eval()
    narrow, wide = (model_flops(model, torch.rand(1, 1, 16, w)) for w in (128, 256))
    assert narrow > 0
    # window attention and convolutions are linear in the width; FLASH's DFT over the width is not
    assert wide == pytest.approx(2 * narrow, rel=0.15)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.int8])
def test_peak_is_a_positive_rate(dtype):
    assert matmul_peak_gflops(dtype, n=128, repeats=2) > 0
