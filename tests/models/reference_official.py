"""A deliberately slow, literal transcription of the official TULIP / FLASH forward passes, for parity tests.

HONEST NOTE: this is NOT the official code (we have no copy and no internet). It is written from
``shared/SPEC.md`` sections 3.1/3.2 and uses the official state-dict names and shapes listed in
``shared/reference/*_state_dict.tsv``. It shares no code with ``flashsr.models``: windows are visited by explicit
loops, the shift mask comes from per-token region labels, the relative bias is looked up pair by pair with the
spec's index formula, and pixel shuffles / rearranges are spelt out. Agreement with flashsr therefore shows that
flashsr implements the spec (and loads the official key set onto the right modules), not that it matches the
official numbers bit for bit.

Eval-mode only (dropout and drop path are identities there). Input ``(B, 1, H, W)``, output ``(B, 1, 4H, W)``.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import torch
import torch.nn.functional as F

REFERENCE = Path(__file__).resolve().parents[3] / "shared" / "reference"
WINDOW = (2, 8)
SHIFT = (1, 4)
HEADS = (3, 6, 12, 24)


def manifest(family: str) -> list[dict]:
    """Rows of ``{family}_kitti_state_dict.tsv``: name, shape (list), numel, status."""
    with open(REFERENCE / f"{family}_kitti_state_dict.tsv") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    for r in rows:
        r["shape"] = json.loads(r["shape"])
    return rows


def spec_relative_index() -> torch.Tensor:
    """SPEC 3.1: ``index = (dh+1)*15 + (dw+7)`` for the 2x8 window, tokens in row-major order."""
    pos = [(r, c) for r in range(2) for c in range(8)]
    return torch.tensor([[(pi[0] - pj[0] + 1) * 15 + (pi[1] - pj[1] + 7) for pj in pos] for pi in pos])


def synth_state_dict(family: str, seed: int = 0, include_unused: bool = True) -> dict[str, torch.Tensor]:
    """Random official-format state dict from the manifest (float32), with scales that keep activations O(1)."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for r in manifest(family):
        name, shape = r["name"], r["shape"]
        if r["status"] == "unused" and not include_unused:
            continue
        if r["status"] == "buffer":
            sd[name] = spec_relative_index()
            continue
        t = torch.randn(shape, generator=g)
        leaf = name.rsplit(".", 1)[-1]
        is_norm = len(shape) == 1 and any(s in name for s in ("norm", "project.1"))
        if name.endswith("relative_position_bias_table"):
            t = t * 0.5
        elif name.endswith("freq_weight"):
            t = 0.5 + 0.2 * t
        elif "freq_conv_orig" in name:
            pass  # 2 scalars of order 1
        elif is_norm and leaf == "weight":
            t = 1.0 + 0.1 * t
        elif leaf == "bias" or is_norm:
            t = 0.1 * t
        else:  # weight matrices / kernels: variance 1/fan_in
            t = t / (t[0].numel() ** 0.5)
        sd[name] = t
    return sd


# ------------------------------------------------------------------------------------------------ pieces

def layer_norm(x, sd, p, eps):
    return F.layer_norm(x, (x.shape[-1],), sd[p + "weight"], sd[p + "bias"], eps)


def linear(x, sd, p, bias=True):
    w = sd[p + "weight"]
    w = w.reshape(w.shape[0], -1)
    return x @ w.T + (sd[p + "bias"] if bias else 0)


def patch_embed(x, sd, eps):
    """Circular pad 2 columns each side, Conv2d(1, 96, (1, 8), stride (1, 4)), to (B, H, W, C), LayerNorm."""
    x = torch.cat([x[..., -2:], x, x[..., :2]], dim=-1)
    x = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=(1, 4))
    return layer_norm(x.permute(0, 2, 3, 1), sd, "patch_embed.norm.", eps)


def region_labels(H, W, shifted):
    """Swin regions of the rolled map: per axis [0, n-w) -> 0, [n-w, n-s) -> 1, [n-s, n) -> 2."""
    lab = torch.zeros(H, W, dtype=torch.long)
    if not shifted:
        return lab
    for i in range(H):
        for j in range(W):
            li = 0 if i < H - WINDOW[0] else (1 if i < H - SHIFT[0] else 2)
            lj = 0 if j < W - WINDOW[1] else (1 if j < W - SHIFT[1] else 2)
            lab[i, j] = 3 * li + lj
    return lab


def window_attention_map(xn, sd, p, heads, shifted):
    """Shifted-window MHSA over the whole normed map ``xn (B, H, W, C)``, one window at a time."""
    B, H, W, C = xn.shape
    wh, ww = WINDOW
    d = C // heads
    table = sd[p + "relative_position_bias_table"]
    n = wh * ww
    pos = [(r, c) for r in range(wh) for c in range(ww)]
    bias = torch.empty(heads, n, n, dtype=xn.dtype)
    for i, pi in enumerate(pos):
        for j, pj in enumerate(pos):
            bias[:, i, j] = table[(pi[0] - pj[0] + wh - 1) * (2 * ww - 1) + (pi[1] - pj[1] + ww - 1)]
    xs = torch.roll(xn, shifts=(-SHIFT[0], -SHIFT[1]), dims=(1, 2)) if shifted else xn
    labels = region_labels(H, W, shifted)
    out = torch.empty_like(xs)
    for r0 in range(0, H, wh):
        for c0 in range(0, W, ww):
            tok = xs[:, r0:r0 + wh, c0:c0 + ww, :].reshape(B, n, C)
            qkv = linear(tok, sd, p + "qkv.")
            q, k, v = (qkv[..., i * C:(i + 1) * C].reshape(B, n, heads, d).transpose(1, 2) for i in range(3))
            attn = (q * d ** -0.5) @ k.transpose(-1, -2) + bias
            lab = labels[r0:r0 + wh, c0:c0 + ww].reshape(n)
            mask = torch.where(lab[:, None] == lab[None, :], 0.0, -100.0).to(xn.dtype)
            attn = torch.softmax(attn + mask, dim=-1)
            o = (attn @ v).transpose(1, 2).reshape(B, n, C)
            out[:, r0:r0 + wh, c0:c0 + ww, :] = linear(o, sd, p + "proj.").reshape(B, wh, ww, C)
    return torch.roll(out, shifts=SHIFT, dims=(1, 2)) if shifted else out


def frequency_branch(xn, sd, p):
    """FA: mean over C, rfft2, gate = sigmoid(conv1x1(|F|)), irfft2, broadcast over C; float32 or wider."""
    m = xn.mean(-1)
    spec = torch.fft.rfft2(m)
    w = sd[p + "freq_conv_orig.0.weight"].reshape(())
    b = sd[p + "freq_conv_orig.0.bias"].reshape(())
    f = torch.fft.irfft2(spec * torch.sigmoid(w * spec.abs() + b), s=m.shape[-2:])
    return f[..., None]


def swin_block(x, sd, p, heads, shifted, eps, fa):
    xn = layer_norm(x, sd, p + "norm1.", eps)
    y = window_attention_map(xn, sd, p + "attn.", heads, shifted)
    if fa:
        y = y + sd[p + "attn.freq_weight"] * frequency_branch(xn, sd, p + "attn.")
    x = x + y
    h = linear(layer_norm(x, sd, p + "norm2.", eps), sd, p + "mlp.fc1.")
    return x + linear(F.gelu(h), sd, p + "mlp.fc2.")


def patch_merging(x, sd, p, eps):
    x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
    return linear(layer_norm(x, sd, p + "norm.", eps), sd, p + "reduction.", bias=False)


def patch_unmerging(x, sd, p):
    """TULIP: Conv2d(C, 2C, 1x1) then nn.PixelShuffle(2), in NCHW."""
    y = F.conv2d(x.permute(0, 3, 1, 2), sd[p + "expand.weight"], sd[p + "expand.bias"])
    return F.pixel_shuffle(y, 2).permute(0, 2, 3, 1)


def patch_expanding(x, sd, p, eps):
    """FLASH: Linear(C, 2C, no bias), 'b h w (p1 p2 c) -> b (h p1) (w p2) c', LayerNorm(C/2)."""
    y = linear(x, sd, p + "expand.", bias=False)
    B, H, W, D = y.shape
    c = D // 4
    out = torch.empty(B, 2 * H, 2 * W, c, dtype=y.dtype)
    for p1 in range(2):
        for p2 in range(2):
            out[:, p1::2, p2::2, :] = y[..., (2 * p1 + p2) * c:(2 * p1 + p2 + 1) * c]
    return layer_norm(out, sd, p + "norm.", eps)


def conv(x, sd, p, bias=True, padding=0):
    return F.conv2d(x, sd[p + "weight"], sd[p + "bias"] if bias else None, padding=padding)


def msf(enc, dec, sd, p):
    """FLASH's MSF skip with CBAM, NCHW inside, (B, H, W, C) outside."""
    s = (enc + dec).permute(0, 3, 1, 2)
    f1, f3, f5 = conv(s, sd, p + "conv1x1."), conv(s, sd, p + "conv3x3.", padding=1), conv(s, sd, p + "conv5x5.", padding=2)
    w = conv(F.relu(conv(torch.cat([f1, f3, f5], 1), sd, p + "fusion_weights.0.")), sd, p + "fusion_weights.2.")
    w = torch.softmax(w, dim=1)
    x = w[:, 0:1] * f1 + w[:, 1:2] * f3 + w[:, 2:3] * f5

    def fc(t):
        return conv(F.relu(conv(t, sd, p + "channel_attn.fc.0.", bias=False)), sd, p + "channel_attn.fc.2.", bias=False)

    x = x * torch.sigmoid(fc(F.adaptive_avg_pool2d(x, 1)) + fc(F.adaptive_max_pool2d(x, 1)))
    stats = torch.cat([x.mean(1, keepdim=True), x.max(1, keepdim=True).values], 1)
    x = x * torch.sigmoid(conv(stats, sd, p + "spatial_attn.conv.", bias=False, padding=3))
    x = F.group_norm(conv(x, sd, p + "project.0."), 8, sd[p + "project.1.weight"], sd[p + "project.1.bias"])
    return F.relu(x).permute(0, 2, 3, 1)


def head(x, sd):
    """Conv2d(96, 96*16, 1x1) -> LeakyReLU(0.01) -> PixelShuffle(4) -> Conv2d(96, 1, 1x1, no bias)."""
    y = F.leaky_relu(conv(x.permute(0, 3, 1, 2), sd, "ps_head.conv_expand.0."), 0.01)
    return F.conv2d(F.pixel_shuffle(y, 4), sd["decoder_pred.weight"])


# ------------------------------------------------------------------------------------------------ models

def tulip_forward(x: torch.Tensor, sd: dict[str, torch.Tensor]) -> torch.Tensor:
    """Official TULIP-base KITTI forward (eval), eps 1e-6."""
    eps = 1e-6
    x = patch_embed(x, sd, eps)
    x_save = []
    for i in range(4):
        x_save.append(x)
        for j in range(2):
            x = swin_block(x, sd, f"layers.{i}.blocks.{j}.", HEADS[i], j == 1, eps, fa=False)
        if i < 3:
            x = patch_merging(x, sd, f"layers.{i}.downsample.", eps)
    x = patch_unmerging(x, sd, "first_patch_expanding.")
    for i in range(3):
        x = linear(torch.cat([x, x_save[2 - i]], dim=-1), sd, f"skip_connection_layers.{i}.")
        for j in range(2):
            x = swin_block(x, sd, f"layers_up.{i}.blocks.{j}.", HEADS[2 - i], j == 1, eps, fa=False)
        if i < 2:
            x = patch_unmerging(x, sd, f"layers_up.{i}.upsample.")
    return head(layer_norm(x, sd, "norm_up.", eps), sd)


def flash_forward(x: torch.Tensor, sd: dict[str, torch.Tensor]) -> torch.Tensor:
    """Official FLASH KITTI forward (eval; unused experimental tensors ignored), eps 1e-5."""
    eps = 1e-5
    x = patch_embed(x, sd, eps)
    x_save = []
    for i in range(4):
        x_save.append(x)
        for j in range(2):
            x = swin_block(x, sd, f"encoder_layers.{i}.blocks.{j}.", HEADS[i], j == 1, eps, fa=True)
        if i < 3:
            x = patch_merging(x, sd, f"encoder_layers.{i}.downsample.", eps)
    x = patch_expanding(x, sd, "bottleneck.", eps)
    for i in range(3):
        x = msf(x_save[2 - i], x, sd, f"skip_connections.{i}.")
        for j in range(2):
            x = swin_block(x, sd, f"decoder_layers.{i}.blocks.{j}.", HEADS[2 - i], j == 1, eps, fa=True)
        if i < 2:
            x = patch_expanding(x, sd, f"decoder_layers.{i}.upsample.", eps)
    return head(layer_norm(x, sd, "norm_up.", eps), sd)


FORWARD = {"tulip": tulip_forward, "flash": flash_forward}
