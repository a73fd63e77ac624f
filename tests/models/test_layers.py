"""Shared blocks: windows, masks, relative index, resampling layers, head, DFT-by-matmul and FA precision."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from flashsr.models.flash import FrequencyAwareAttention, irfft2_matmul, rfft2_matmul
from flashsr.models.layers import (CBAM, DropPath, Dropout, PatchEmbed, PatchExpanding, PatchMerging, PatchUnmerging,
                                   PixelShuffleHead, SwinBlock, WindowAttention, compile_friendly_cache,
                                   effective_window, relative_position_index, shifted_window_mask, window_partition,
                                   window_reverse)


@settings(max_examples=25, deadline=None)
@given(b=st.integers(1, 2), nh=st.integers(1, 3), nw=st.integers(1, 3), wh=st.integers(1, 3), ww=st.integers(1, 4),
       c=st.integers(1, 5))
def test_window_partition_round_trip(b, nh, nw, wh, ww, c):
    x = torch.randn(b, nh * wh, nw * ww, c)
    w = window_partition(x, (wh, ww))
    assert w.shape == (b * nh * nw, wh * ww, c)
    # window k of image 0 is the block at row (k // nw), column (k % nw), tokens row-major
    k = nw * (nh - 1)
    assert torch.equal(w[k], x[0, (nh - 1) * wh:nh * wh, :ww].reshape(-1, c))
    assert torch.equal(window_reverse(w, (wh, ww), nh * wh, nw * ww), x)


def slow_swin_mask(H, W, window, shift):
    """The Swin reference construction: label 9 regions by slices, partition, compare labels pairwise."""
    img = torch.zeros(H, W)
    cnt = 0
    for hs in (slice(0, -window[0]), slice(-window[0], -shift[0]), slice(-shift[0], None)):
        for ws in (slice(0, -window[1]), slice(-window[1], -shift[1]), slice(-shift[1], None)):
            img[hs, ws] = cnt
            cnt += 1
    masks = []
    for r in range(0, H, window[0]):
        for c in range(0, W, window[1]):
            lab = img[r:r + window[0], c:c + window[1]].reshape(-1)
            n = lab.numel()
            masks.append(torch.tensor([[0.0 if lab[i] == lab[j] else -100.0 for j in range(n)] for i in range(n)]))
    return torch.stack(masks)


@pytest.mark.parametrize("H,W,window,shift", [(16, 64, (2, 8), (1, 4)), (2, 32, (2, 8), (1, 4)),
                                              (8, 24, (4, 4), (2, 2)), (16, 16, (8, 8), (4, 4))])
def test_shift_mask_matches_slow_construction(H, W, window, shift):
    assert torch.equal(shifted_window_mask(H, W, window, shift), slow_swin_mask(H, W, window, shift))


def test_shift_mask_blocks_azimuth_wrap_around():
    m = shifted_window_mask(2, 32, (2, 8), (1, 4))
    last = m[-1]  # last window of the rolled map: columns 24..31 hold 4 wrapped-around columns
    cols = torch.arange(16) % 8
    wrapped = cols >= 4
    assert (last[~wrapped][:, wrapped] == -100).all()
    # with a 2-row map the two rows never see each other in shifted blocks (the README's 720 zero gradients)
    rows = torch.arange(16) // 8
    assert (m[:, rows == 0][:, :, rows == 1] == -100).all()


def test_relative_index_matches_spec_formula():
    idx = relative_position_index((2, 8))
    pos = [(r, c) for r in range(2) for c in range(8)]
    for i, (ri, ci) in enumerate(pos):
        for j, (rj, cj) in enumerate(pos):
            assert idx[i, j] == (ri - rj + 1) * 15 + (ci - cj + 7)
    assert idx.max() == 44 and idx.min() == 0
    # generic window: (dh + Wh - 1) * (2*Ww - 1) + (dw + Ww - 1); a sub-window uses the central sub-table
    assert relative_position_index((3, 5))[0, -1] == (0 - 2 + 2) * 9 + (0 - 4 + 4)
    sub = relative_position_index((1, 8), (2, 8))
    assert torch.equal(sub, idx[:8, :8])


def test_effective_window_rules():
    assert effective_window(2, 32, (2, 8), (1, 4)) == ((2, 8), (1, 4))  # equal: keep window and shift
    assert effective_window(1, 4, (2, 8), (1, 4)) == ((1, 4), (0, 0))   # smaller: clamp, no shift
    with pytest.raises(ValueError, match="multiple"):
        effective_window(4, 12, (2, 8), (1, 4))


def test_window_attention_matches_manual():
    torch.manual_seed(0)
    attn = WindowAttention(12, (2, 4), 3).eval()
    x = torch.randn(2, 4, 8, 12)
    mask = shifted_window_mask(4, 8, (2, 4), (1, 2))
    with torch.no_grad():
        win = window_partition(torch.roll(x, (-1, -2), (1, 2)), (2, 4))
        qkv = attn.qkv(win).view(win.shape[0], 8, 3, 3, 4).permute(2, 0, 3, 1, 4)
        a = (qkv[0] * 4 ** -0.5) @ qkv[1].transpose(-1, -2) + attn.relative_bias()[None]
        a = a + mask.repeat(2, 1, 1)[:, None]
        o = attn.proj((a.softmax(-1) @ qkv[2]).transpose(1, 2).reshape(-1, 8, 12))
        manual = torch.roll(window_reverse(o, (2, 4), 4, 8), (1, 2), (1, 2))
        assert torch.allclose(attn.forward_map(x, (1, 2)), manual, atol=1e-6)
        assert torch.allclose(attn.forward_map(x, (1, 2)), manual, atol=1e-6)  # second call: cached bias
        assert torch.allclose(attn(win, mask), o, atol=1e-6)


def test_bias_cache_follows_weight_updates():
    attn = WindowAttention(8, (2, 4), 2).eval()
    x = torch.randn(1, 4, 8, 8)
    with torch.no_grad():
        before = attn.forward_map(x, (1, 2))
        attn.relative_position_bias_table.add_(torch.randn_like(attn.relative_position_bias_table))
        after = attn.forward_map(x, (1, 2))
    with torch.enable_grad():
        fresh = attn.forward_map(x, (1, 2))
    assert not torch.allclose(before, after)
    assert torch.allclose(after, fresh, atol=1e-6)
    with torch.inference_mode():  # a model built in inference mode (inference tensors) works, uncached
        attn = WindowAttention(8, (2, 4), 2).eval()
        out = attn.forward_map(x, (1, 2))
        attn.relative_position_bias_table.add_(1.0 + torch.randn_like(attn.relative_position_bias_table))
        assert not torch.allclose(out, attn.forward_map(x, (1, 2)))



# ------------------------------------------------------------------------------ shared caches vs inference mode

def test_cache_built_under_inference_mode_is_usable_by_autograd():
    """A builder's first call under ``inference_mode`` must not hand inference tensors to later training."""
    @compile_friendly_cache
    def index(n: int) -> torch.Tensor:
        return torch.arange(n).flip(0)

    with torch.inference_mode():
        first = index(5)
    assert not first.is_inference()
    w = torch.randn(5, requires_grad=True)
    w.index_select(0, index(5)).square().sum().backward()  # index_select saves the index for backward
    assert torch.equal(w.grad, 2 * w.detach())
    assert index(5) is first  # still one shared, cached tensor


def test_cache_keys_default_dtype_and_skips_tensor_modes():
    @compile_friendly_cache
    def zeros(n: int) -> torch.Tensor:
        return torch.zeros(n)

    with torch.device("meta"):
        assert zeros(3).is_meta  # built there, not kept
    assert zeros(3).device.type == "cpu" and zeros(3).dtype == torch.float32
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        assert zeros(3).dtype == torch.float64
    finally:
        torch.set_default_dtype(old)
    assert zeros(3).dtype == torch.float32


@pytest.mark.parametrize("backend", ["torch", "matmul"])
def test_training_after_inference_of_same_size(backend):
    """The reliability issue's reproduction: predict under ``inference_mode``, then train a fresh model of the same
    size in the same process (window indices, masks and DFT matrices come from the shared caches). The map size is
    used by no other test, so the caches are first filled here, under ``inference_mode``."""
    from flashsr.models import create_model
    size = (4, 640) if backend == "torch" else (4, 896)
    x = torch.rand(1, 1, *size)
    with torch.inference_mode():
        create_model("flash_tiny", img_size=size, fft_backend=backend).eval()(x)
    model = create_model("flash_tiny", img_size=size, fft_backend=backend).train()
    model(x).mean().backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    with torch.inference_mode():  # and back: inference after training still works
        assert model.eval()(x).shape == (1, 1, 16, size[1])


def test_patch_embed_circular_padding():
    pe = PatchEmbed((1, 4), 1, 6, norm_layer=None)
    x = torch.randn(1, 1, 2, 16)
    y = pe(x)
    xp = torch.cat([x[..., -2:], x, x[..., :2]], -1)
    ref = F.conv2d(xp, pe.proj.weight, pe.proj.bias, stride=(1, 4)).permute(0, 2, 3, 1)
    assert y.shape == (1, 2, 4, 6) and torch.allclose(y, ref, atol=1e-6)


def test_patch_merging_order():
    pm = PatchMerging(3)
    x = torch.randn(1, 4, 6, 3)
    cat = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
    assert torch.allclose(pm(x), pm.reduction(pm.norm(cat)), atol=1e-6)


def test_patch_unmerging_is_conv_then_pixel_shuffle():
    pu = PatchUnmerging(8)
    x = torch.randn(2, 3, 5, 8)
    ref = F.pixel_shuffle(pu.expand(x.permute(0, 3, 1, 2)), 2).permute(0, 2, 3, 1)
    assert pu(x).shape == (2, 6, 10, 4) and torch.allclose(pu(x), ref, atol=1e-6)


def test_patch_expanding_rearrange():
    pe = PatchExpanding(8)
    x = torch.randn(1, 2, 3, 8)
    y = pe.expand(x)
    ref = torch.empty(1, 4, 6, 4)
    for p1 in range(2):
        for p2 in range(2):
            ref[:, p1::2, p2::2] = y[..., (2 * p1 + p2) * 4:(2 * p1 + p2 + 1) * 4]
    assert torch.allclose(pe(x), pe.norm(ref), atol=1e-6)


@pytest.mark.parametrize("scale", [(4, 4), (2, 4), (8, 4)])
def test_pixel_shuffle_head(scale):
    torch.manual_seed(0)
    head = PixelShuffleHead(6, scale)
    x = torch.randn(2, 3, 5, 6)
    y = F.leaky_relu(head.conv_expand(x.permute(0, 3, 1, 2)), 0.01)
    rh, rw = scale
    B, _, H, W = y.shape
    # anisotropic PixelShuffle, channel c*rh*rw + i*rw + j -> (c, h*rh + i, w*rw + j)
    shuffled = y.view(B, 6, rh, rw, H, W).permute(0, 1, 4, 2, 5, 3).reshape(B, 6, H * rh, W * rw)
    if rh == rw:
        assert torch.equal(shuffled, F.pixel_shuffle(y, rh))
    ref = head.decoder_pred(shuffled)
    assert head(x).shape == (2, 1, 3 * rh, 5 * rw)
    assert torch.allclose(head(x), ref, atol=1e-5)


def test_cbam_and_drop_path():
    x = torch.randn(2, 16, 3, 5)
    assert CBAM(16).eval()(x).shape == x.shape
    dp = DropPath(0.5)
    assert torch.equal(dp.eval()(x), x)
    y = dp.train()(torch.ones(1000, 1))
    assert set(y.unique().tolist()) <= {0.0, 2.0} and 0.3 < y.mean() / 2 < 0.7


def test_swin_block_runs_on_any_fitting_map():
    blk = SwinBlock(16, 2, (2, 8), (1, 4)).eval()
    for H, W in [(16, 64), (2, 32), (1, 4)]:
        assert blk(torch.randn(1, H, W, 16)).shape == (1, H, W, 16)
    with pytest.raises(ValueError):
        blk(torch.randn(1, 4, 12, 16))


# ---------------------------------------------------------------------------------------- FFT as matmuls

@pytest.mark.parametrize("H,W", [(16, 256), (4, 64), (2, 32), (3, 7), (5, 9), (1, 1), (8, 33)])
def test_matmul_fft_matches_torch(H, W):
    torch.manual_seed(0)
    x = torch.randn(2, H, W)
    re, im = rfft2_matmul(x)
    ref = torch.fft.rfft2(x)
    scale = ref.abs().max()
    assert torch.allclose(re, ref.real, atol=1e-5 * scale) and torch.allclose(im, ref.imag, atol=1e-5 * scale)
    gate = torch.rand(2, H, W // 2 + 1)
    y = irfft2_matmul(ref.real * gate, ref.imag * gate, W)
    assert torch.allclose(y, torch.fft.irfft2(ref * gate, s=(H, W)), atol=1e-5)
    assert torch.allclose(irfft2_matmul(re, im, W), x, atol=1e-5)


def _fa(backend: str) -> FrequencyAwareAttention:
    torch.manual_seed(0)
    fa = FrequencyAwareAttention(16, (2, 8), 2, fft_backend=backend).eval()
    with torch.no_grad():
        fa.gate.weight.fill_(0.7)
        fa.gate.bias.fill_(-0.3)
    return fa


@pytest.mark.parametrize("H,W", [(16, 64), (2, 40), (4, 24)])
def test_frequency_branch_backends_agree(H, W):
    x = torch.randn(2, H, W, 16) + torch.linspace(0, 1, 16)
    with torch.no_grad():
        assert torch.allclose(_fa("matmul").frequency_branch(x), _fa("torch").frequency_branch(x), atol=1e-5)


def test_matmul_branch_gradient_is_finite_at_zero_spectrum():
    fa = _fa("matmul")
    x = torch.zeros(1, 2, 16, 16, requires_grad=True)  # mean over C is 0: the whole spectrum is 0
    fa.frequency_branch(x).sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(fa.gate.weight.grad).all()


@pytest.mark.parametrize("backend", ["torch", "matmul"])
def test_frequency_branch_float32_under_bf16_autocast(backend):
    fa = _fa(backend)
    x = torch.randn(1, 4, 32, 16) + 0.5 * torch.arange(16.0)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        f = fa.frequency_branch(x.bfloat16())
        out = fa.forward_map(x)
    assert f.dtype == torch.float32
    with torch.no_grad():
        ref = fa.frequency_branch(x.bfloat16().float())
    assert torch.allclose(f, ref, atol=1e-6)  # same as float32 math on the same (bf16) input
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "transposed"])
@pytest.mark.parametrize("p", [0.1, 0.25, 0.5])
def test_dropout_rate_scale_and_lanes(layout, p):
    """Drop fraction, exact scale, no bias in any of the four 16-bit lanes of a 64-bit draw, no lane correlation."""
    x = torch.ones(4, 16, 32, 64)
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    elif layout == "transposed":
        x = x.transpose(1, 3)  # neither contiguous nor channels-last: the mask is laid out in logical order
    drop = Dropout(p).train()
    torch.manual_seed(0)
    y = drop(x)
    rate = round(p * 65536) / 65536
    n = y.numel()
    assert y.shape == x.shape
    if layout != "transposed":
        assert y.stride() == x.stride()  # layout kept (the next conv stays on its fast path)
    dropped = (y == 0).flatten().double()
    assert y.unique().tolist() == [0.0, pytest.approx(1 / (1 - rate), rel=1e-6)]
    sigma = (rate * (1 - rate) / n) ** 0.5
    assert abs(dropped.mean().item() - rate) < 5 * sigma
    for lane in range(4):  # element 4k + lane comes from the same 64-bit word as its three neighbours
        assert abs(dropped[lane::4].mean().item() - rate) < 5 * 2 * sigma
    a, b = dropped[0::2] - rate, dropped[1::2] - rate
    assert abs((a * b).mean().item()) < 5 * rate * (1 - rate) / (n / 2) ** 0.5
    assert abs(y.mean().item() - 1.0) < 5 * (rate / (1 - rate) / n) ** 0.5  # unbiased


def test_dropout_seeding_eval_gradient_and_fallbacks():
    drop = Dropout(0.3).train()
    x = torch.randn(2, 8, 16, requires_grad=True)
    torch.manual_seed(1)
    a = drop(x)
    torch.manual_seed(1)
    b = drop(x)
    assert torch.equal(a, b) and not torch.equal(a, drop(x))
    a.sum().backward()
    assert torch.equal(x.grad, (a != 0).float() / (1 - round(0.3 * 65536) / 65536))
    assert torch.equal(drop.eval()(x), x) and torch.equal(Dropout(0.0).train()(x), x)
    assert isinstance(drop, torch.nn.Dropout)
    inplace = Dropout(0.3, inplace=True).train()
    z = torch.ones(1000)
    inplace(z)
    assert (z == 0).any()  # nn.Dropout's in-place path
