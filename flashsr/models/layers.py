"""Shared transformer / conv building blocks for TULIP, FLASH and SwinIR (written once, used everywhere).

Layout conventions
------------------
* Token maps are channels-last ``(B, H, W, C)`` (H = rows/beams, W = columns/azimuth). A ``(B, H, W, C)``
  tensor permuted to ``(B, C, H, W)`` is a channels-last conv input with no copy, which the conv blocks use.
* Windows are ``(B * nW, N, C)`` with ``N = Wh * Ww`` tokens, windows in row-major order over the map.
* Attention masks are additive float tensors (0 = attend, -100 = blocked, as in Swin).

Public API (kept stable for other families)
-------------------------------------------
``WindowAttention(dim, window_size, num_heads, qkv_bias=True, attn_drop=0., proj_drop=0.)``
    ``forward(x (B*nW, N, C), mask (nW, N, N) | None) -> (B*nW, N, C)`` and
    ``forward_map(x (B, H, W, C), shift (sh, sw)) -> (B, H, W, C)`` (shift + partition + mask, cached).
``SwinBlock(dim, num_heads, window_size, shift_size=(0, 0), ..., attn_layer=WindowAttention)``
    ``forward(x (B, H, W, C)) -> (B, H, W, C)``; resolution is read from ``x`` at every call.
"""
from __future__ import annotations

import functools
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

try:  # private torch helpers (torch >= 2.0); without them the cache simply never skips a mode
    from torch.utils._python_dispatch import _get_current_dispatch_mode
except ImportError:  # pragma: no cover
    def _get_current_dispatch_mode():
        return None
_function_mode_enabled = getattr(torch._C, "_is_torch_function_mode_enabled", lambda: False)

Pair = tuple[int, int]
NormLayer = Callable[[int], nn.Module]

MASK_VALUE = -100.0  # Swin's additive value for blocked pairs (finite, so a fully blocked row cannot NaN)


def init_weights(module: nn.Module) -> None:
    """TULIP/Swin init, for ``model.apply``: Linear weight ~ trunc normal(0, 0.02) cut at +-2, bias 0; LayerNorm 1/0.

    Convolutions keep PyTorch's default init, as in the official code.
    """
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def _tensor_mode_active() -> bool:
    """True under a torch function mode (``with torch.device(...)``, ``set_default_device``) or a dispatch mode
    (fake / meta tensors): what a builder makes there must not be kept for later, ordinary calls."""
    return _function_mode_enabled() or _get_current_dispatch_mode() is not None


def compile_friendly_cache(fn: Callable) -> Callable:
    """Cache for pure tensor builders (masks, indices, DFT matrices), shared by every module that calls them.

    A cached tensor is handed to every later caller, whatever mode that caller runs in, so it must suit all of
    them: it is always built outside ``torch.inference_mode`` (an inference tensor cannot be saved for backward, so
    a first call under ``inference_mode`` used to break every later training of a model of the same size), the
    key holds the default dtype, and nothing is cached under a tensor mode (meta/fake tensors, a default-device
    context), where the builder simply runs. Under ``torch.compile`` the builder is traced directly
    (constant-folded into the graph). The cached tensors are shared: do not modify them in place.
    ``cache_clear()`` empties the cache.
    """
    cache: dict = {}

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if torch.compiler.is_compiling() or _tensor_mode_active():
            return fn(*args, **kwargs)
        key = (args, tuple(kwargs.items()) if kwargs else (), torch.get_default_dtype())
        value = cache.get(key)
        if value is None:
            with torch.inference_mode(False), torch.no_grad():
                value = fn(*args, **kwargs)
            cache[key] = value
        return value

    wrapper.cache_clear = cache.clear  # type: ignore[attr-defined]
    wrapper.cache_size = lambda: len(cache)  # type: ignore[attr-defined]
    return wrapper


def to_pair(value: int | tuple[int, int] | list[int]) -> Pair:
    """``4 -> (4, 4)``; ``[2, 8] -> (2, 8)``."""
    if isinstance(value, int):
        return (value, value)
    a, b = value
    return (int(a), int(b))


class Dropout(nn.Dropout):
    """``nn.Dropout`` with a cheaper mask on CPU, the dropout of every model here (MC sampling runs it a lot).

    ``bernoulli_`` draws one number from torch's CPU generator per element; here one 64-bit draw gives the 16-bit
    uniforms of four elements and an element is dropped when its uniform is below ``round(p * 2**16)``, so the
    rate is ``p`` rounded to a multiple of 2**-16 (the kept values are scaled by the exact ``1 / (1 - rate)``).
    About 3x faster on contiguous tensors (benchmarks/README.md); same seeding (``torch.manual_seed``), same
    behaviour in eval (identity). CUDA tensors, ``torch.compile`` graphs and ``inplace=True`` use
    ``F.dropout``'s own kernel. A subclass of ``nn.Dropout``: MC dropout finds it as it finds any dropout.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0 or self.inplace or x.device.type != "cpu" \
                or torch.compiler.is_compiling():
            return super().forward(x)
        threshold = round(self.p * 65536)
        n = x.numel()
        words = torch.randint(-2**63, 2**63 - 1, ((n + 3) // 4,), dtype=torch.int64, device=x.device)
        uniform = words.view(torch.int16)[:n]  # uniform on [-2**15, 2**15)
        dense = x.is_contiguous() or (x.ndim == 4 and x.is_contiguous(memory_format=torch.channels_last))
        uniform = uniform.as_strided(x.shape, x.stride()) if dense else uniform.view(x.shape)
        return torch.where(uniform >= threshold - 32768, x * (65536 / (65536 - threshold)), 0.0)


class DropPath(nn.Module):
    """Stochastic depth per sample: zero the whole residual branch with probability ``p`` in training, else scale by
    ``1/(1-p)``. Identity in eval (MC dropout does not touch it; it is not an ``nn.Dropout``)."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask.div_(keep)

    def extra_repr(self) -> str:
        return f"p={self.p:.4f}"


class Mlp(nn.Module):
    """``fc1 -> GELU -> Dropout(drop) -> fc2 -> Dropout(drop)`` on the last dim ``(..., C) -> (..., C)``."""

    def __init__(self, in_features: int, hidden_features: int, drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.drop1 = Dropout(drop)
        self.fc2 = nn.Linear(hidden_features, in_features)
        self.drop2 = Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))


# ----------------------------------------------------------------------------------------------- windows and masks

def window_partition(x: torch.Tensor, window: Pair) -> torch.Tensor:
    """``(B, H, W, C) -> (B * nW, Wh * Ww, C)``, windows in row-major order; H, W must be multiples of the window."""
    B, H, W, C = x.shape
    wh, ww = window
    x = x.view(B, H // wh, wh, W // ww, ww, C).transpose(2, 3)
    return x.reshape(-1, wh * ww, C)


def window_reverse(windows: torch.Tensor, window: Pair, H: int, W: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`: ``(B * nW, Wh * Ww, C) -> (B, H, W, C)``."""
    wh, ww = window
    C = windows.shape[-1]
    x = windows.view(-1, H // wh, W // ww, wh, ww, C).transpose(2, 3)
    return x.reshape(-1, H, W, C)


@compile_friendly_cache
def relative_position_index(window: Pair, table_window: Pair | None = None) -> torch.Tensor:
    """``(N, N)`` int64 index into a ``(2*Th-1)*(2*Tw-1)`` bias table for the tokens of ``window``.

    ``index[i, j] = (dh + Th - 1) * (2*Tw - 1) + (dw + Tw - 1)`` with ``(dh, dw) = pos(i) - pos(j)`` (query minus
    key) and ``(Th, Tw) = table_window`` (default ``window``); for TULIP's 2x8 window that is
    ``(dh + 1) * 15 + (dw + 7)``. A window smaller than the table's uses the matching sub-table.
    """
    th, tw = table_window or window
    ys, xs = torch.meshgrid(torch.arange(window[0]), torch.arange(window[1]), indexing="ij")
    ys, xs = ys.flatten(), xs.flatten()
    dh = ys[:, None] - ys[None, :]
    dw = xs[:, None] - xs[None, :]
    return (dh + th - 1) * (2 * tw - 1) + (dw + tw - 1)


@compile_friendly_cache
def shifted_window_mask(H: int, W: int, window: Pair, shift: Pair, device: torch.device | None = None) -> torch.Tensor:
    """Standard Swin mask for a map cyclically shifted by ``-shift``: ``(nW, N, N)`` float, 0 or ``MASK_VALUE``.

    Tokens that wrapped around (in rows or in columns) belong to other regions than their window neighbours and
    may not attend to them, so there is no wrap-around attention in azimuth either. Cached; do not modify.
    """
    def labels(n: int, w: int, s: int) -> torch.Tensor:  # region 0 | 1 | 2 = [0, n-w) | [n-w, n-s) | [n-s, n)
        idx = torch.arange(n)
        return (idx >= n - w).long() + (idx >= n - s).long() if s > 0 else torch.zeros(n, dtype=torch.long)

    region = labels(H, window[0], shift[0])[:, None] * 3 + labels(W, window[1], shift[1])[None, :]
    region = window_partition(region[None, :, :, None], window).squeeze(-1)  # (nW, N)
    blocked = region[:, :, None] != region[:, None, :]
    return torch.zeros(blocked.shape).masked_fill_(blocked, MASK_VALUE).to(device)


@compile_friendly_cache
def window_gather_index(H: int, W: int, window: Pair, shift: Pair,
                        device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat token indices ``(partition, reverse)`` so that ``x.view(B, H*W, C)[:, partition]`` equals
    ``window_partition(roll(x, -shift), window)`` and ``windows.view(B, H*W, C)[:, reverse]`` undoes it (one copy
    each way instead of a roll plus a partition). Cached; do not modify."""
    pos = torch.roll(torch.arange(H * W).view(1, H, W, 1), shifts=(-shift[0], -shift[1]), dims=(1, 2))
    partition = window_partition(pos, window).reshape(-1)
    return partition.to(device), torch.argsort(partition).to(device)


def effective_window(H: int, W: int, window: Pair, shift: Pair) -> tuple[Pair, Pair]:
    """Window and shift actually used on an ``H x W`` map.

    A map dimension smaller than the window uses a window as large as the map and no shift in that dimension (the
    Swin rule, applied only when strictly smaller, so TULIP's 2-row bottleneck keeps its 2x8 window and (1, 4)
    shift exactly as the official code). Raises ``ValueError`` when a dimension is not a multiple of its window.
    """
    win, sh = [], []
    for n, w, s, name in ((H, window[0], shift[0], "height"), (W, window[1], shift[1], "width")):
        if n < w:
            w, s = n, 0
        if n % w:
            raise ValueError(f"token-map {name} {n} is not a multiple of the window {w} (map {H}x{W}, window {window})")
        win.append(w)
        sh.append(s)
    return (win[0], win[1]), (sh[0], sh[1])


# ------------------------------------------------------------------------------------------------------ attention

class WindowAttention(nn.Module):
    """Swin v1 multi-head self-attention inside windows, with a learned relative position bias and qkv bias.

    Parameters: ``qkv`` Linear(C, 3C), ``proj`` Linear(C, C), ``relative_position_bias_table``
    ``((2*Wh-1)*(2*Ww-1), heads)`` and the saved buffer ``relative_position_index`` ``(N, N)`` (official names).
    Attention runs through ``F.scaled_dot_product_attention`` with bias + mask as its additive ``attn_mask``.
    """

    def __init__(self, dim: int, window_size: Pair, num_heads: int, qkv_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.dim, self.num_heads = dim, num_heads
        self.window_size = to_pair(window_size)
        wh, ww = self.window_size
        self.relative_position_bias_table = nn.Parameter(torch.empty((2 * wh - 1) * (2 * ww - 1), num_heads))
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)
        self.register_buffer("relative_position_index", relative_position_index(self.window_size).clone())
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.attn_drop = float(attn_drop)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = Dropout(proj_drop)
        self._bias_cache: dict[tuple, torch.Tensor] = {}

    def relative_bias(self, window: Pair | None = None) -> torch.Tensor:
        """``(heads, N, N)`` relative position bias for ``window`` (default: the configured window)."""
        if window is None or window == self.window_size:
            index = self.relative_position_index
        else:
            index = relative_position_index(window, self.window_size).to(self.relative_position_bias_table.device)
        n = index.shape[0]
        return self.relative_position_bias_table[index.reshape(-1)].view(n, n, -1).permute(2, 0, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``x (B*nW, N, C)`` with ``N = Wh*Ww`` of the configured window; ``mask (nW, N, N)`` additive or None."""
        bias = self.relative_bias()[None]
        if mask is not None:
            bias = bias + mask[:, None]
        return self.attend(x, bias)

    def attend(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """Attention of windows ``x (B*nW, N, C)`` with additive ``bias (1 or nW, heads, N, N)`` -> ``(B*nW, N, C)``."""
        bnw, n, c = x.shape
        q, k, v = self.qkv(x).view(bnw, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4).unbind(0)
        if bias.shape[0] not in (1, bnw):  # per-window mask, repeated over the batch
            bias = bias.repeat(bnw // bias.shape[0], 1, 1, 1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype),
                                             dropout_p=self.attn_drop if self.training else 0.0)
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(bnw, n, c)))

    def forward_map(self, x: torch.Tensor, shift: Pair = (0, 0)) -> torch.Tensor:
        """Shifted-window attention over a whole map ``(B, H, W, C) -> (B, H, W, C)``.

        Rolls the map by ``-shift``, attends within windows under the Swin mask and rolls back (each one gather of
        tokens, :func:`window_gather_index`). Window and shift follow :func:`effective_window`. In inference (grad
        disabled, not compiling) the combined bias + mask is cached per resolution and recomputed whenever the bias
        table changes (load, optimizer step, ``.to()``).
        """
        B, H, W, C = x.shape
        window, shift = effective_window(H, W, self.window_size, to_pair(shift))
        partition, reverse = window_gather_index(H, W, window, shift, x.device)
        windows = x.reshape(B, H * W, C).index_select(1, partition).view(-1, window[0] * window[1], C)
        out = self.attend(windows, self._bias(H, W, window, shift))
        return out.view(B, H * W, C).index_select(1, reverse).view(B, H, W, C)

    def _bias(self, H: int, W: int, window: Pair, shift: Pair) -> torch.Tensor:
        """``(1 or nW, heads, N, N)`` relative bias plus shift mask for an ``H x W`` map."""
        table = self.relative_position_bias_table
        # inference tensors (a model built under inference_mode) have no version counter: not cached
        cacheable = not (torch.is_grad_enabled() or torch.compiler.is_compiling() or table.is_inference())
        if cacheable:
            key = (H, W, window, shift, table.device, table.dtype, table.data_ptr(), table._version)
            if key in self._bias_cache:
                return self._bias_cache[key]
        bias = self.relative_bias(window)[None]
        if shift != (0, 0):
            bias = bias + shifted_window_mask(H, W, window, shift, table.device)[:, None]
        if cacheable:
            self._bias_cache = {k: v for k, v in self._bias_cache.items() if k[:4] != key[:4]}
            self._bias_cache[key] = bias
        return bias

    def extra_repr(self) -> str:
        return f"dim={self.dim}, window_size={self.window_size}, num_heads={self.num_heads}"


class SwinBlock(nn.Module):
    """Pre-norm Swin v1 block on a map ``(B, H, W, C) -> (B, H, W, C)``::

        x = x + DropPath(attn.forward_map(norm1(x), shift_size))
        x = x + DropPath(mlp(norm2(x)))

    ``attn_layer`` builds a :class:`WindowAttention` (sub)class with its constructor signature, e.g. FLASH's
    frequency-aware attention (or a ``functools.partial`` of one).
    """

    def __init__(self, dim: int, num_heads: int, window_size: Pair, shift_size: Pair = (0, 0),
                 mlp_ratio: float = 4.0, qkv_bias: bool = True, drop: float = 0.0, attn_drop: float = 0.0,
                 drop_path: float = 0.0, norm_layer: NormLayer = nn.LayerNorm,
                 attn_layer: Callable[..., WindowAttention] = WindowAttention):
        super().__init__()
        self.shift_size = to_pair(shift_size)
        self.norm1 = norm_layer(dim)
        self.attn = attn_layer(dim, to_pair(window_size), num_heads, qkv_bias=qkv_bias, attn_drop=attn_drop,
                               proj_drop=drop)
        self.drop_path = DropPath(drop_path)
        self.norm2 = norm_layer(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), drop=drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn.forward_map(self.norm1(x), self.shift_size))
        return x + self.drop_path(self.mlp(self.norm2(x)))


# ------------------------------------------------------------------------------------------- resampling and heads

class PatchEmbed(nn.Module):
    """Image ``(B, Cin, H, W) -> (B, H/ph, W/pw, C)`` tokens: Conv2d + LayerNorm.

    With ``circular_padding`` (TULIP/FLASH) the width is padded circularly by ``pw/2`` columns each side and the conv
    kernel is ``(ph, 2*pw)`` with stride ``(ph, pw)``: for 1x4 patches, pad 2 and kernel (1, 8). Otherwise the conv
    is a plain ``patch x patch`` stride-``patch`` conv.
    """

    def __init__(self, patch_size: Pair = (1, 4), in_chans: int = 1, embed_dim: int = 96,
                 norm_layer: NormLayer | None = nn.LayerNorm, circular_padding: bool = True):
        super().__init__()
        ph, pw = self.patch_size = to_pair(patch_size)
        if circular_padding and pw % 2:
            raise ValueError(f"circular padding needs an even patch width, got {pw}")
        self.pad = pw // 2 if circular_padding else 0
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=(ph, 2 * pw if circular_padding else pw), stride=(ph, pw))
        self.norm = norm_layer(embed_dim) if norm_layer else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] % self.patch_size[0] or x.shape[-1] % self.patch_size[1]:
            raise ValueError(f"input {tuple(x.shape[-2:])} is not a multiple of the patch size {self.patch_size}")
        if self.pad:
            x = F.pad(x, (self.pad, self.pad, 0, 0), mode="circular")
        return self.norm(self.proj(x).permute(0, 2, 3, 1))


class PatchMerging(nn.Module):
    """Swin patch merging ``(B, H, W, C) -> (B, H/2, W/2, 2C)``: concat the 2x2 neighbours in the order
    (0,0), (1,0), (0,1), (1,1) (row, col offsets) -> LayerNorm(4C) -> Linear(4C, 2C, no bias)."""

    def __init__(self, dim: int, norm_layer: NormLayer = nn.LayerNorm):
        super().__init__()
        self.norm = norm_layer(4 * dim)
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, H, W, C = x.shape
        if H % 2 or W % 2:
            raise ValueError(f"patch merging needs an even token map, got {H}x{W}")
        # (B, H/2, dh, W/2, dw, C) -> (B, H/2, W/2, dw, dh, C): channel block index = 2*dw + dh
        x = x.view(B, H // 2, 2, W // 2, 2, C).permute(0, 1, 3, 4, 2, 5).reshape(B, H // 2, W // 2, 4 * C)
        return self.reduction(self.norm(x))


def _depth_to_space(x: torch.Tensor, r: Pair, channels_first: bool) -> torch.Tensor:
    """Channels-last pixel shuffle ``(B, H, W, C*rh*rw) -> (B, H*rh, W*rw, C)``.

    ``channels_first``: channel index ``c*rh*rw + i*rw + j`` (``nn.PixelShuffle``); else ``(i*rw + j)*C + c``
    (Swin-Unet's ``rearrange('b h w (p1 p2 c) -> b (h p1) (w p2) c')``).
    """
    B, H, W, D = x.shape
    rh, rw = r
    C = D // (rh * rw)
    if channels_first:
        x = x.view(B, H, W, C, rh, rw).permute(0, 1, 4, 2, 5, 3)
    else:
        x = x.view(B, H, W, rh, rw, C).transpose(2, 3)
    return x.reshape(B, H * rh, W * rw, C)


class PatchUnmerging(nn.Module):
    """TULIP's up-sampler ``(B, H, W, C) -> (B, 2H, 2W, C/2)``: Conv2d(C, 2C, 1x1, bias) -> PixelShuffle(2).

    Run as a Linear on channels-last tokens (same weights ``expand.weight (2C, C, 1, 1)`` as the official conv).
    ``norm_layer`` is accepted for the up-sampler interface of the U-Net and unused (no norm here).
    """

    def __init__(self, dim: int, norm_layer: NormLayer | None = None):
        super().__init__()
        self.expand = nn.Conv2d(dim, 2 * dim, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _depth_to_space(F.linear(x, self.expand.weight.flatten(1), self.expand.bias), (2, 2), True)


class PatchExpanding(nn.Module):
    """FLASH's (Swin-Unet's) up-sampler ``(B, H, W, C) -> (B, 2H, 2W, C/2)``: Linear(C, 2C, no bias) ->
    rearrange ``(p1 p2 c)`` into 2x2 -> LayerNorm(C/2)."""

    def __init__(self, dim: int, norm_layer: NormLayer = nn.LayerNorm):
        super().__init__()
        self.expand = nn.Linear(dim, 2 * dim, bias=False)
        self.norm = norm_layer(dim // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(_depth_to_space(self.expand(x), (2, 2), False))


class PixelShuffleHead(nn.Module):
    """Output head ``(B, H, W, C) -> (B, out_chans, H*rh, W*rw)``::

        Conv2d(C, C*rh*rw, 1x1) -> LeakyReLU(0.01) -> PixelShuffle(rh, rw) -> Conv2d(C, out_chans, 1x1, no bias)

    (official ``ps_head.conv_expand.0`` and ``decoder_pred``). ``(rh, rw) = (upscale, patch width)``; for rh == rw
    this is exactly ``nn.PixelShuffle``. The last 1x1 conv commutes with the shuffle, so it is applied first, on
    ``chunk`` tokens at a time: the ``C*rh*rw``-channel activation (25 MB for a KITTI frame) is never materialised
    or shuffled. Same result up to float summation order.
    """

    def __init__(self, dim: int, scale: Pair, out_chans: int = 1, chunk: int = 512):
        super().__init__()
        self.scale = to_pair(scale)
        self.chunk = chunk
        self.conv_expand = nn.Conv2d(dim, dim * self.scale[0] * self.scale[1], kernel_size=1)
        self.decoder_pred = nn.Conv2d(dim, out_chans, kernel_size=1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, H, W, C = x.shape
        (rh, rw), S, O = self.scale, self.scale[0] * self.scale[1], self.decoder_pred.out_channels
        # conv_expand output channel c*S + s, reordered to s*C + c so that decoder_pred contracts a contiguous dim
        w1 = self.conv_expand.weight.view(C, S, C).transpose(0, 1).reshape(S * C, C)
        b1 = self.conv_expand.bias.view(C, S).t().reshape(S * C)
        w2 = self.decoder_pred.weight.view(O, C).t()
        flat = x.reshape(-1, C)
        # a traced graph (ONNX/TorchScript export) must not bake in a batch-dependent number of chunks
        chunks = [flat] if torch.jit.is_tracing() or torch.compiler.is_compiling() else flat.split(self.chunk)
        out = torch.cat([torch.matmul(F.leaky_relu_(F.linear(t, w1, b1), 0.01).view(-1, S, C), w2)
                         for t in chunks])  # (B*H*W, S, O)
        return out.view(B, H, W, rh, rw, O).permute(0, 5, 1, 3, 2, 4).reshape(B, O, H * rh, W * rw)


class CBAM(nn.Module):
    """Convolutional block attention on ``(B, C, H, W)``: channel then spatial attention (official names).

    channel: ``x * sigmoid(fc(avgpool x) + fc(maxpool x))``, ``fc`` = Conv1x1(C, C/r, no bias) -> ReLU ->
    Conv1x1(C/r, C, no bias); spatial: ``x * sigmoid(Conv7x7([mean_c x, max_c x]))`` (2 -> 1, no bias, pad 3).
    """

    def __init__(self, dim: int, reduction: int = 8, kernel_size: int = 7):
        super().__init__()
        self.channel_attn = _ChannelAttention(dim, reduction)
        self.spatial_attn = _SpatialAttention(kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.spatial_attn(self.channel_attn(x))


class _ChannelAttention(nn.Module):
    def __init__(self, dim: int, reduction: int):
        super().__init__()
        hidden = max(dim // reduction, 1)
        self.fc = nn.Sequential(nn.Conv2d(dim, hidden, 1, bias=False), nn.ReLU(inplace=True),
                                nn.Conv2d(hidden, dim, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([x.mean((2, 3), keepdim=True), x.amax((2, 3), keepdim=True)], 0)  # (2B, C, 1, 1)
        avg, mx = self.fc(pooled).chunk(2, 0)
        return x * torch.sigmoid(avg + mx)


class _SpatialAttention(nn.Module):
    def __init__(self, kernel_size: int):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        stats = torch.cat([x.mean(1, keepdim=True), x.amax(1, keepdim=True)], 1)
        return x * torch.sigmoid(self.conv(stats))
