"""Pictures of range images: colour mapping and a dependency-free PNG writer."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from flashsr.io import atomic_write

# Anchor colours of a perceptual "turbo"-like map, near (dark blue) to far (dark red).
_ANCHORS = np.array([[48, 18, 59], [70, 131, 248], [27, 208, 213], [97, 252, 108], [210, 233, 53],
                     [254, 155, 45], [218, 57, 7], [122, 4, 3]], dtype=np.float64)


def colorize(range_m: np.ndarray, max_range: float = 80.0, row0_bottom: bool = True) -> np.ndarray:
    """``(H, W)`` metres -> ``(H, W, 3)`` uint8 picture; empty pixels black; bottom row drawn last if ``row0_bottom``."""
    r = np.asarray(range_m, dtype=np.float64)
    t = np.clip(np.sqrt(np.clip(r, 0, None) / max_range), 0, 1) * (len(_ANCHORS) - 1)
    lo = np.floor(t).astype(int).clip(0, len(_ANCHORS) - 2)
    frac = (t - lo)[..., None]
    rgb = (_ANCHORS[lo] * (1 - frac) + _ANCHORS[lo + 1] * frac).astype(np.uint8)
    rgb[r <= 0] = 0
    return rgb[::-1] if row0_bottom else rgb


def encode_png(rgb: np.ndarray) -> bytes:
    """``(H, W, 3)`` uint8 -> PNG bytes (8-bit RGB, no filtering)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def save_range_png(path: "str | Path", range_m: np.ndarray, *, max_range: float = 80.0, row_scale: int = 4,
                   overwrite: bool = False) -> Path:
    """Write a range image as a PNG, each row repeated ``row_scale`` times so 64 x 1024 stays legible."""
    rgb = np.repeat(colorize(range_m, max_range), row_scale, axis=0)
    with atomic_write(path, overwrite=overwrite) as f:
        f.write(encode_png(rgb))
    return Path(path)
