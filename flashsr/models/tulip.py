"""TULIP (Yang et al. 2024): Swin U-Net with window attention, patch unmerging and concat+Linear skips.

``tulip`` is the official KITTI config (16x1024 -> 64x1024, 27,149,076 parameters, LayerNorm eps 1e-6);
official checkpoints load with :func:`flashsr.models.official.load_official`. ``tulip_tiny`` is a small config
with the same architecture for tests and CPU experiments.
"""
from __future__ import annotations

from flashsr.models.layers import PatchUnmerging, WindowAttention
from flashsr.models.registry import register_model
from flashsr.models.swin_unet import ConcatSkip, SwinUNet, SwinUNetConfig, UNetParts

TULIP_PARTS = UNetParts(attn_layer=WindowAttention, upsample_layer=PatchUnmerging, skip_layer=ConcatSkip)

TULIP_KITTI = dict(img_size=(16, 1024), upscale=4, patch_size=(1, 4), embed_dim=96, depths=(2, 2, 2, 2),
                   num_heads=(3, 6, 12, 24), window_size=(2, 8), mlp_ratio=4.0, drop_path_rate=0.1, norm_eps=1e-6)
TULIP_TINY = {**TULIP_KITTI, "embed_dim": 16, "depths": (2, 2, 2), "num_heads": (1, 2, 4)}
TULIP_SMALL = {**TULIP_KITTI, "embed_dim": 32, "num_heads": (1, 2, 4, 8)}


def build_tulip(defaults: dict, overrides: dict) -> SwinUNet:
    """TULIP skeleton with ``defaults`` updated by ``overrides`` (any :class:`SwinUNetConfig` field)."""
    return SwinUNet(SwinUNetConfig.from_overrides(defaults, overrides), TULIP_PARTS)


@register_model
def tulip(**overrides) -> SwinUNet:
    """Official TULIP-base, KITTI config (16x1024 -> 64x1024)."""
    return build_tulip(TULIP_KITTI, overrides)


@register_model
def tulip_tiny(**overrides) -> SwinUNet:
    """TULIP with embed 16, three stages (2, 2, 2) and heads (1, 2, 4): ~0.2 M parameters."""
    return build_tulip(TULIP_TINY, overrides)


@register_model
def tulip_small(**overrides) -> SwinUNet:
    """TULIP with embed 32 and heads (1, 2, 4, 8), official depths: ~3.0 M parameters (CPU scale)."""
    return build_tulip(TULIP_SMALL, overrides)
