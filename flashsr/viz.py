"""Pictures of range images: colour mapping, a dependency-free PNG writer, and comparison figures (matplotlib)."""
from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flashsr.io import atomic_write

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from flashsr.sensors import Sensor

# Anchor colours of a perceptual "turbo"-like map, near (dark blue) to far (dark red).
_ANCHORS = np.array([[48, 18, 59], [70, 131, 248], [27, 208, 213], [97, 252, 108], [210, 233, 53],
                     [254, 155, 45], [218, 57, 7], [122, 4, 3]], dtype=np.float64)


def colorize(range_m: np.ndarray, max_range: float = 80.0, row0_bottom: bool = True) -> np.ndarray:
    """``(H, W)`` metres -> ``(H, W, 3)`` uint8 picture; empty pixels black; row 0 drawn last if ``row0_bottom``."""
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
                   row0_bottom: bool = True, overwrite: bool = False) -> Path:
    """Write a range image as a PNG, each row repeated ``row_scale`` times so 64 x 1024 stays legible; the top
    beam is drawn at the top (``row0_bottom``: whether row 0 is the lowest beam, ``sensor.row0 == "bottom"``)."""
    rgb = np.repeat(colorize(range_m, max_range, row0_bottom), row_scale, axis=0)
    with atomic_write(path, overwrite=overwrite) as f:
        f.write(encode_png(rgb))
    return Path(path)


@dataclass
class Panel:
    """One model's row pair in :func:`comparison_figure`: its prediction ``(H, W)`` metres (measured rows copied
    back), a title (e.g. name and metrics) and optionally its MC-dropout std ``(H, W)`` metres."""

    title: str
    range_m: np.ndarray
    std_m: np.ndarray | None = None


def comparison_figure(path: "str | Path", gt_m: np.ndarray, panels: list[Panel], *, factor: int, offset: int = 0,
                      sensor: "Sensor | None" = None, bev_m: float = 30.0, max_range: float = 80.0,
                      error_max_m: float = 2.0, row0_bottom: bool = True, title: str = "",
                      overwrite: bool = False) -> Path:
    """A qualitative comparison figure (matplotlib, ``pip install flashsr[viz]``), format from the suffix of
    ``path`` (``.png``, ``.pdf``, ``.svg``), written atomically.

    Rows, top to bottom: the input (rows ``offset::factor`` of ``gt_m``, the other rows empty), the ground truth
    ``(H, W)`` metres, then per panel its prediction, its absolute error ``|pred - gt|`` on pixels where both have
    a return (0 to ``error_max_m``; black where either is empty) and its MC std when given. Range images use
    :func:`colorize`'s map, the top beam at the top (``row0_bottom`` as in :func:`save_range_png`), each beam
    drawn two pixels tall. A panel title's text before its first ``:`` names the model in the other titles. With
    ``sensor``, a last row shows top-down views (x forward, within ``bev_m`` metres) of the ground-truth and
    predicted clouds, coloured by height.
    """
    from matplotlib.figure import Figure

    gt = np.asarray(gt_m, dtype=np.float32)
    rows, clouds = _figure_rows(gt, panels, factor, offset, error_max_m)
    h, w = gt.shape
    image_h = 2 * h / w * 12  # inches per range image at 12 inches wide, each beam row drawn twice as tall
    bev = sensor is not None
    fig = Figure(figsize=(12, len(rows) * (image_h + 0.35) + (12 / len(clouds) + 0.4 if bev else 0)),
                 layout="constrained")
    grid = fig.add_gridspec(len(rows) + bev, len(clouds),
                            height_ratios=[image_h + 0.35] * len(rows) + ([12 / len(clouds)] if bev else []))
    for i, (label, image, kind) in enumerate(rows):
        _draw_image(fig.add_subplot(grid[i, :]), label, image, kind, max_range, error_max_m, row0_bottom)
    if bev:
        for j, (label, image) in enumerate(clouds):
            _draw_bev(fig.add_subplot(grid[len(rows), j]), label, image, sensor, bev_m)
    if title:
        fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".").lower() or "png", dpi=150)
    with atomic_write(path, overwrite=overwrite) as f:
        f.write(buf.getvalue())
    return Path(path)


def _figure_rows(gt: np.ndarray, panels: list[Panel], factor: int, offset: int, error_max_m: float
                 ) -> tuple[list[tuple[str, np.ndarray, str]], list[tuple[str, np.ndarray]]]:
    """The rows of :func:`comparison_figure`, ``(title, (H, W) image, kind)`` with kind ``"range"`` (metres),
    ``"error"`` or ``"std"`` (metres, NaN where not defined), and its clouds, ``(name, (H, W) metres)``: the
    ground truth ``gt``, then each panel's prediction."""
    low = np.zeros_like(gt)
    low[offset::factor] = gt[offset::factor]
    rows: list[tuple[str, np.ndarray, str]] = [
        (f"input: {gt.shape[0] // factor} of {gt.shape[0]} beams", low, "range"), ("ground truth", gt, "range")]
    names = [panel.title.split(":")[0] for panel in panels]
    for name, panel in zip(names, panels):
        pred = np.asarray(panel.range_m, dtype=np.float32)
        both = (pred > 0) & (gt > 0)
        error = np.where(both, np.abs(pred - gt), np.nan)
        rows += [(panel.title, pred, "range"), (f"{name}: |error|, 0-{error_max_m:g} m", error, "error")]
        if panel.std_m is not None:
            rows.append((f"{name}: MC-dropout std, 0-1 m", np.where(pred > 0, panel.std_m, np.nan), "std"))
    return rows, [("ground truth", gt)] + [(name, np.asarray(p.range_m)) for name, p in zip(names, panels)]


def _draw_image(ax: "Axes", label: str, image: np.ndarray, kind: str, max_range: float, error_max_m: float,
                row0_bottom: bool) -> None:
    """One row of :func:`_figure_rows` on ``ax``: a range image in :func:`colorize`'s map, an error (0 to
    ``error_max_m`` m) or a std (0 to 1 m) in its own map, NaN black; the top beam at the top."""
    import matplotlib

    if kind == "range":
        ax.imshow(colorize(image, max_range, row0_bottom), aspect=2, interpolation="nearest")
    else:  # NaN (no return on either side) drawn black
        cmap = matplotlib.colormaps["magma" if kind == "error" else "viridis"].with_extremes(bad="black")
        ax.imshow(image[::-1] if row0_bottom else image, cmap=cmap, vmin=0,
                  vmax=error_max_m if kind == "error" else 1.0, aspect=2, interpolation="nearest")
    ax.set_title(label, fontsize=9, loc="left")
    ax.set_axis_off()


def _draw_bev(ax: "Axes", label: str, image: np.ndarray, sensor: "Sensor", bev_m: float) -> None:
    """The top-down view on ``ax`` of the cloud of the ``(H, W)`` metres ``image`` on ``sensor``: x forward, within
    ``bev_m`` metres, coloured by height, titled with its number of points."""
    from flashsr.projection import unproject

    xyz = unproject(image, sensor)
    near = (np.abs(xyz[:, 0]) < bev_m) & (np.abs(xyz[:, 1]) < bev_m)
    ax.scatter(-xyz[near, 1], xyz[near, 0], c=xyz[near, 2], s=0.4, cmap="turbo", vmin=-2.5, vmax=1.5,
               linewidths=0, rasterized=True)
    ax.set_xlim(-bev_m, bev_m)
    ax.set_ylim(-bev_m, bev_m)
    ax.set_aspect("equal")
    ax.set_title(f"{label}: {int(near.sum()):,} points", fontsize=9)
    ax.tick_params(labelsize=7)
