"""The FLOP counter against hand counts, and the matrix-product peak against a product timed beside it."""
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


def _timed_product_gflops(dtype: torch.dtype, n: int, repeats: int) -> float:
    """GFLOP/s of the fastest of ``repeats`` products timed here, independently of flashsr.flops: ``a @ b``, or
    for int8 a dynamically quantised linear layer applied to ``a``."""
    import time

    from flashsr.flops import quantize_linear

    gen = torch.Generator().manual_seed(1)
    a = torch.randn(n, n, generator=gen)
    if dtype == torch.int8:
        layer = quantize_linear(nn.Linear(n, n, bias=False))
        product = lambda: layer(a)  # noqa: E731
    else:
        a, b = a.to(dtype), torch.randn(n, n, generator=gen).to(dtype)
        product = lambda: a @ b  # noqa: E731
    best = float("inf")
    with torch.inference_mode():
        product()
        for _ in range(repeats):
            t0 = time.perf_counter()
            product()
            best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.int8])
def test_peak_is_the_rate_of_a_product_timed_beside_it(dtype):
    """The peak agrees within 1.5x with the same product timed here (interleaved, fastest of each: on a shared
    machine the rate swings 50x between seconds, measured 1.5-115 GFLOP/s for float32 n=256, but two
    interleaved maxima agreed within 1.25x); a FLOP count or timing off by 2x fails. float32 also stays under
    64 FLOP per cycle (two AVX-512 FMA units) at 5 GHz on every thread torch uses."""
    n, peaks, timed = 256, [], []
    for _ in range(5):
        peaks.append(matmul_peak_gflops(dtype, n=n, repeats=3))
        timed.append(_timed_product_gflops(dtype, n, repeats=3))
    assert 1 / 1.5 < max(peaks) / max(timed) < 1.5, (peaks, timed)
    if dtype == torch.float32:
        assert max(peaks) < torch.get_num_threads() * 64 * 5.0
