"""Official TULIP / FLASH checkpoints: key maps, a safe strict loader and the inverse export.

Key names follow the official code (TULIP ethz-asl/TULIP@8dfe981 ``tulip/model/tulip.py``, FLASH
junegoo94/FLASH@771e145 ``model/flash_improved_abl.py``), listed in ``shared/reference/*_state_dict.tsv``. Our
modules share one skeleton, so official names are renamed by a few prefix/infix rules; shapes are identical, so
loading is renaming only. Loading is strict: anything missing, unexpected or mis-shaped raises ``ValueError``
naming the keys. The only tolerated extras are FLASH's unused experimental tensors (``freq_conv``, ``alpha_gate``,
``gate_conv``: 90 in the KITTI model), which are dropped with a warning saying how many.
"""
from __future__ import annotations

import argparse
import os
import re
import warnings
from typing import Any, Mapping

import torch
from torch import nn

from flashsr.models.factory import create_model

# (official, ours) name templates; "{}" stands for a layer index. A template starting with "." matches anywhere
# (after a dot), otherwise at the start of the key. Rules are applied in order, each at most once.
_HEAD_RULES = [
    ("ps_head.conv_expand.0.", "head.conv_expand."),
    ("decoder_pred.", "head.decoder_pred."),
]
RULES: dict[str, list[tuple[str, str]]] = {
    "tulip": [
        ("layers.{}.", "encoder_layers.{}."),
        ("layers_up.{}.", "decoder_layers.{}."),
        ("first_patch_expanding.", "bottleneck."),
        ("skip_connection_layers.{}.", "skip_connections.{}.proj."),
        *_HEAD_RULES,
    ],
    "flash": [
        (".attn.freq_weight", ".attn.alpha"),
        (".attn.freq_conv_orig.0.", ".attn.gate."),
        (".channel_attn.", ".cbam.channel_attn."),
        (".spatial_attn.", ".cbam.spatial_attn."),
        *_HEAD_RULES,
    ],
}
# TULIP's own load_model renames these legacy keys before loading.
TULIP_LEGACY = [("head.weight", "decoder_pred.weight"), ("pixel_shuffle_layer.conv_expand.0.", "ps_head.conv_expand.0.")]
# FLASH's experimental sub-modules, built whatever the flags say, that cannot affect the output.
FLASH_UNUSED = re.compile(r"\.attn\.(freq_conv\.\d+|alpha_gate\.\d+)\.|^skip_connections\.\d+\.gate_conv\.")


def family_of(name: str) -> str:
    """``"tulip"`` or ``"flash"`` for a registered model name such as ``flash_msf_only``."""
    for family in RULES:
        if name == family or name.startswith(family + "_"):
            return family
    raise ValueError(f"no official checkpoint format for model {name!r}; known families: {sorted(RULES)}")


def _compile(template: str) -> re.Pattern:
    anchor = "" if template.startswith(".") else "^"
    return re.compile(anchor + re.escape(template).replace(r"\{\}", r"(\d+)"))


def _rename(key: str, rules: list[tuple[str, str]]) -> str:
    for src, dst in rules:
        key = _compile(src).sub(dst.replace("{}", r"\1"), key, count=1)
    return key


def official_to_ours(key: str, family: str) -> str:
    """Our state-dict name for official key ``key`` (no legacy handling, no unused filtering)."""
    return _rename(key, RULES[family])


def ours_to_official(key: str, family: str) -> str:
    """Official state-dict name for our key ``key``."""
    return _rename(key, [(dst, src) for src, dst in RULES[family]])


def export_official(model: nn.Module, family: str) -> dict[str, torch.Tensor]:
    """Our model's state dict under official names (FLASH's unused tensors are not produced)."""
    return {ours_to_official(k, family_of(family)): v for k, v in model.state_dict().items()}


def read_checkpoint(path: str | os.PathLike) -> Mapping[str, Any]:
    """``torch.load(path, weights_only=True)`` that also accepts TULIP's ``argparse.Namespace`` in ``"args"``."""
    with torch.serialization.safe_globals([argparse.Namespace]):
        return torch.load(path, map_location="cpu", weights_only=True)


def official_state_dict(checkpoint: Mapping[str, Any], family: str) -> dict[str, torch.Tensor]:
    """Extract and rename an official state dict to our names.

    Accepts ``{"model": state_dict, ...}`` or a bare state dict; strips ``module.`` (DataParallel/DDP) prefixes,
    applies TULIP's legacy renames, drops FLASH's unused tensors (with a warning giving their number).
    """
    family = family_of(family)
    sd = checkpoint.get("model", checkpoint) if isinstance(checkpoint, Mapping) else checkpoint
    if not isinstance(sd, Mapping) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError("checkpoint is neither a state dict nor a dict with a 'model' state dict")
    sd = {k[len("module."):] if k.startswith("module.") else k: v for k, v in sd.items()}
    if family == "tulip":
        sd = {_rename(k, TULIP_LEGACY): v for k, v in sd.items()}
    unused = {k for k in sd if family == "flash" and FLASH_UNUSED.search(k)}
    if unused:
        warnings.warn(f"dropping {len(unused)} unused official FLASH tensors (freq_conv / alpha_gate / gate_conv "
                      "experimental modules, which cannot affect the output)", stacklevel=3)
    return {official_to_ours(k, family): v for k, v in sd.items() if k not in unused}


def check_state_dict(model: nn.Module, sd: Mapping[str, torch.Tensor], family: str) -> None:
    """Raise ``ValueError`` naming every missing, unexpected or mis-shaped key (official and our names)."""
    ours = model.state_dict()
    problems = []
    for k in sorted(set(ours) - set(sd)):
        problems.append(f"missing: {ours_to_official(k, family)} (ours: {k})")
    for k in sorted(set(sd) - set(ours)):
        problems.append(f"unexpected: {ours_to_official(k, family)} (ours: {k})")
    for k in sorted(set(sd) & set(ours)):
        if sd[k].shape != ours[k].shape:
            problems.append(f"shape mismatch: {ours_to_official(k, family)} checkpoint {tuple(sd[k].shape)} "
                            f"vs model {tuple(ours[k].shape)}")
        elif k.endswith("relative_position_index") and not torch.equal(sd[k].to(ours[k]), ours[k]):
            problems.append(f"relative_position_index differs from this model's window: {ours_to_official(k, family)}")
    if problems:
        shown = problems[:40] + ([f"... and {len(problems) - 40} more"] if len(problems) > 40 else [])
        raise ValueError(f"official {family} checkpoint does not match the model ({len(problems)} problems; is the "
                         "model built with the checkpoint's config?):\n  " + "\n  ".join(shown))


def load_official(path_or_state_dict: str | os.PathLike | Mapping[str, Any], family: str = "flash",
                  **overrides) -> nn.Module:
    """Build ``create_model(family, **overrides)`` and load an official TULIP/FLASH checkpoint into it, strictly.

    ``path_or_state_dict``: a ``.pth`` path (read with ``weights_only=True``), a checkpoint dict with a ``"model"``
    entry, or a bare state dict. ``family``: ``"tulip"``, ``"flash"`` or a registered variant (``flash_msf_only``).
    Returns the model in eval mode. Raises ``ValueError`` on any key or shape mismatch.
    """
    checkpoint = path_or_state_dict
    if isinstance(checkpoint, (str, os.PathLike)):
        checkpoint = read_checkpoint(checkpoint)
    model = create_model(family, **overrides)
    fam = family_of(family)
    sd = official_state_dict(checkpoint, fam)
    check_state_dict(model, sd, fam)
    model.load_state_dict(sd, strict=True)
    return model.eval()
