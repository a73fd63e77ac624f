"""Evaluation: run models over a dataset and score every frame with :mod:`flashsr.metrics` (the verb ``flashsr
evaluate``: :mod:`flashsr.commands.evaluate`).

``flashsr evaluate --model NAME|CKPT [--compare M2 M3 ...] --data DIR --out DIR [--protocol tulip|valid|both]``

Each scan under ``--data`` (:func:`flashsr.data.find_scans`), or each complete rotation of a capture (``.pcap``,
on the capture's own sensor, on the rows of its rings: Ouster too, not the destaggered image), is projected with
the sensor (ground truth, metres), rows ``0::factor`` are the model's input (network space ``log1p(r/80)``), and the raw prediction (metres, before
any clipping or copy-back, which the protocol does) is scored by :func:`flashsr.metrics.evaluate_frame`.
``--protocol both`` (the default) scores every prediction under both protocols, so the model runs once.

Written atomically into ``--out``: ``metrics.csv`` (one row per frame, model and protocol), ``summary.json``
(protocols, dataset, models, git commit, sensor, settings, frame count, means and undefined counts) and
``table.md`` (the paper's layout: Table I overall MAE/CD/IoU/F1, Table II near/far, Table III precision/recall;
then Table IV, the error by surface class of :mod:`flashsr.surface`, pooled over all frames, once for both
protocols since it only uses valid ground-truth pixels: ``summary.json`` ``"surface"``). An earlier evaluation in
``--out`` is replaced only with ``--overwrite``.

Every argument is checked before any model runs (exit 2). A scan that cannot be read, or whose points do not fit
the sensor's field of view (a scan of another sensor, :func:`flashsr.projection.check_sensor_fit`), is listed on
stdout and in ``summary.json`` ``"failed"``, the others are scored and written, and the command exits 1. Points
dropped from a scan (NaN, beyond 10 km) are one ``note:`` line on stderr; a metric with nothing to average (an
empty range bin) is counted in ``summary.json`` ``n_undefined`` and ``table.md``, not warned about. Folders are
walked with :func:`flashsr.data.find_scans`, which follows linked folders and files.
``--ray`` scores the frames on a Ray cluster's actors, into the same files (:mod:`flashsr.fleet.scoring`).
"""
from __future__ import annotations

import csv
import io
import json
import math
import itertools
import subprocess
import sys
from collections import deque
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import torch
from tqdm import tqdm

from flashsr.data import load_range_image
from flashsr.errors import WorkError, first_line
from flashsr.infer import Upsampler
from flashsr.io import ScanFileError, write_text_atomic
from flashsr.models import is_learned
from flashsr.parallel import lookahead, prefetch, worker_pool
from flashsr.metrics import evaluate_frame, metric_name, undefined_counted
from flashsr.projection import downsample
from flashsr.sensors import Sensor
from flashsr.sources import Capture, rotation_image, rotation_name
from flashsr.surface import CLASSES, EDGE_MIN, SMOOTH_MAX, WITHIN_FRACTION, SurfaceStats, surface_classes

#: What :func:`write_results` writes (``flashsr evaluate`` replaces earlier ones only with ``--overwrite``).
RESULT_FILES = ("metrics.csv", "summary.json", "table.md")


def predict(upsampler: Upsampler, gt: torch.Tensor, mc_samples: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Raw prediction ``(H, W)`` metres from the measured rows of ``gt`` ``(H, W)`` metres (or ``(B, H, W)`` ->
    ``(B, H, W)``, one forward pass for the batch; on the model's device): no 2-80 m window and no copy-back of
    measured rows, since the protocol applies both after MAE; plus the MC-dropout std in metres (None without
    MC)."""
    low = downsample(gt, upsampler.factor, upsampler.offset)
    pred, std = upsampler.predict_raw(low if low.ndim == 3 else low[None], mc_samples=mc_samples)
    if gt.ndim == 3:
        return pred, std
    return pred[0], None if std is None else std[0]


def git_commit() -> str:
    """``git describe --always --dirty`` of the flashsr source tree, or ``"unknown"`` outside a checkout."""
    repo = Path(__file__).resolve().parents[1]
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=repo, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        if not top or Path(top).resolve() != repo:  # an installed copy inside some other repository
            return "unknown"
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=repo,
                              capture_output=True, text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _json_safe(obj):
    """NaN -> None recursively (JSON has no NaN)."""
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def _number(value: float | None) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.4f}"


def _markdown(header: list[str], body: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in body]


def table_markdown(summary: dict) -> str:
    """The paper's tables for every protocol of ``summary`` (``summary.json``, see the module docstring), with a
    provenance header.

    Rows name a checkpoint by its file name; the header lists every model as given (full paths).
    """
    bins = list(summary["bins"])
    factors = set(summary["factor"].values())
    factors = factors.pop() if len(factors) == 1 else ", ".join(f"{f} (`{m}`)" for m, f in summary["factor"].items())
    lines = ["# flashsr evaluation", "",
             f"- dataset: `{summary['dataset']}` ({summary['n_frames']} frames)",
             f"- models: {', '.join(f'`{m}`' for m in summary['models'])}",
             f"- sensor: `{summary['sensor']['name']}`; measured rows 0::factor, factor {factors}; "
             "prediction window {:g}-{:g} m".format(*summary["range_window"]),
             f"- voxels {summary['voxel_size']:g} m (grid anchored at the sensor); bins "
             + ", ".join(f"{b} [{lo:g}, {hi:g}) m" for b, (lo, hi) in summary["bins"].items())
             + "; MAE (m), CD (m²)",
             f"- MC dropout: {summary['mc_samples'] or 'off'}",
             f"- flashsr {summary['flashsr_version']}, commit `{summary['commit']}`"]
    for protocol in summary["protocols"]:
        results = {m: summary["results"][m][protocol] for m in summary["models"]}
        mean = {m: r["mean"] for m, r in results.items()}

        def rows(metrics: list[str]) -> list[list[str]]:
            return [[f"`{Path(m).name}`"] + [_number(mean[m].get(k)) for k in metrics] for m in summary["models"]]

        overall = ["mae", "cd", "iou", "f1"]
        binned = [metric_name(k, b) for b in bins for k in overall]
        pr = [metric_name(k, b) for b in ["all", *bins] for k in ("precision", "recall")]
        lines += ["", f"## Protocol `{protocol}`", "", "Table I: overall", ""]
        lines += _markdown(["Method", "MAE", "CD", "IoU", "F1"], rows(overall))
        lines += ["", "Table II: by range bin", ""]
        lines += _markdown(["Method"] + [f"{b} {k}" for b in bins for k in ("MAE", "CD", "IoU", "F1")], rows(binned))
        lines += ["", "Table III: voxel precision / recall", ""]
        lines += _markdown(["Method", "P", "R"] + [f"{b} {k}" for b in bins for k in "PR"], rows(pr))
        undefined = [f"`{m}` {k}: {n}" for m, r in results.items() for k, n in r["n_undefined"].items() if n]
        if undefined:
            lines += ["", "Frames with an undefined value, excluded from that mean: " + ", ".join(undefined)]
    lines += surface_markdown(summary)
    return "\n".join(lines) + "\n"


#: ``summary.json`` ``"surface_thresholds"``: the class definition of :mod:`flashsr.surface`.
SURFACE_THRESHOLDS = {"jump": "|r_a - r_b| / min(r_a, r_b) of the bracketing measured rows",
                      "smooth": f"jump < {SMOOTH_MAX:g}", "mid": f"{SMOOTH_MAX:g} <= jump <= {EDGE_MIN:g}",
                      "edge": f"jump > {EDGE_MIN:g}", "within": f"|error| <= {WITHIN_FRACTION:g} x gt"}


def surface_markdown(summary: dict) -> list[str]:
    """Table IV of ``summary`` (its ``"surface"``): median, mean |error| and the fraction within 1 %, one table
    each, a row per surface class and a column per model; ``[]`` without surface results."""
    surface = summary.get("surface")
    if not surface:
        return []
    models = [m for m in summary["models"] if m in surface]
    labels = {"smooth": f"smooth (< {SMOOTH_MAX:.0%})", "mid": f"mid ({SMOOTH_MAX:.0%}-{EDGE_MIN:.0%})",
              "edge": f"edge (> {EDGE_MIN:.0%})"}

    def pixels(cls: str) -> str:
        counts = list(dict.fromkeys((surface[m][cls]["n"], surface[m][cls]["fraction"]) for m in models))
        return " / ".join(f"{n:,} ({f:.1%})" if f is not None and not math.isnan(f) else f"{n:,}" for n, f in counts)

    header = ["Class", "pixels"] + [f"`{Path(m).name}`" for m in models]
    lines = ["", "## Error by surface class (both protocols)", "",
             f"Predicted pixels (rows not measured) with a valid GT and both bracketing measured rows valid, by the "
             f"relative range jump between those rows, |r_a - r_b| / min(r_a, r_b); |error| in metres on the "
             f"prediction the MAE uses (outside {summary['range_window'][0]:g}-{summary['range_window'][1]:g} m "
             f"set to 0); pixels pooled over all {summary['n_frames']} frames (median of the pooled pixels)."]
    for title, key in (("Table IV a: median |error| (m)", "median_abs_m"),
                       ("Table IV b: mean |error| (m)", "mean_abs_m"),
                       (f"Table IV c: fraction with |error| <= {WITHIN_FRACTION:.0%} of the GT range", "within_1pct")):
        body = [[labels[c], pixels(c)] + [_number(surface[m][c][key]) for m in models] for c in CLASSES]
        lines += ["", title, ""] + _markdown(header, body)
    approx = [f"`{m}` {c}" for m in models for c in CLASSES if not surface[m][c].get("median_exact", True)]
    if approx:
        lines += ["", "Median from a 0.1 %-bin histogram (too many pixels to keep): " + ", ".join(approx)]
    return lines


#: A frame to score: its name (the scan's path relative to the data root, or ``<capture>_r<index>``) and a
#: loader of its ``(H, W)`` float32 ground truth in metres.
Frame = tuple[str, Callable[[], np.ndarray]]


def scan_image(path: Path, sensor: Sensor, columns: int | None = None) -> np.ndarray:
    """The ``(H, W)`` metres range image of a scan file on ``sensor``, refused when its points do not fit the
    sensor's field of view; points dropped when reading it (NaN, beyond 10 km) are one ``note:`` line on stderr
    each, not a warning."""
    notes: list[str] = []
    image = load_range_image(path, sensor, columns=columns, check_fov=True, notes=notes)
    for note in notes:
        tqdm.write(f"note: {note}", file=sys.stderr)
    return image


def scan_frames(files: list[Path], root: Path, sensor: Sensor, columns: int | None = None) -> list[Frame]:
    """The frames of scan files (:func:`scan_image`, when loaded)."""
    return [(str(f.relative_to(root)), partial(scan_image, f, sensor, columns)) for f in files]


def capture_frames(capture: Capture, sensor: Sensor, limit: int | None = None) -> Iterator[Frame]:
    """The complete rotations of a capture (decoded as they are scored), the first ``limit`` of them, each its
    points projected on the rows of their rings (:func:`flashsr.sources.rotation_image`): the image ``flashsr
    upsample`` and ``stream`` project from the same rotation."""
    for rot in itertools.islice(capture, limit):
        yield rotation_name(capture.path, rot), partial(rotation_image, rot, sensor)


def _load(frame: Frame) -> np.ndarray:
    return frame[1]()


def _frame_metrics(*args, **kwargs) -> dict[str, float]:
    """:func:`evaluate_frame` whose undefined values are NaN without a warning: the aggregate counts them
    (``n_undefined``), reported in ``summary.json`` and ``table.md``."""
    with undefined_counted():
        return evaluate_frame(*args, **kwargs)


def score(upsamplers: dict[str, Upsampler], frames: Iterable[Frame], sensor: Sensor, protocols: tuple[str, ...],
          *, device: str, mc_samples: int, voxel_size: float, bins: dict[str, tuple[float, float]],
          surface: dict[str, SurfaceStats] | None = None, failed: dict[str, str] | None = None,
          total: int | None = None, batch: int = 1, workers: int = 0) -> list[tuple[str, str, str, dict[str, float]]]:
    """``(model, protocol, frame name, metrics)`` for every frame (:data:`Frame`), model and protocol.

    Frames go through each model ``batch`` at a time (one forward pass; frames of another shape than the batch's
    first start a new batch); the scores are those of one frame at a time, in the same order (with MC dropout,
    of other random draws). With ``workers > 0`` (:mod:`flashsr.parallel`) loading the frames and their metrics
    run in that many worker threads while the models run; the scores are the same.

    ``mc_samples`` applies to the first model and every learned one (baselines are deterministic). With
    ``surface`` (``{model: SurfaceStats}``, filled in here), each model's raw prediction is also pooled by
    surface class (:mod:`flashsr.surface`; once per frame, whatever the protocols). A scan that cannot be read,
    or that is another sensor's (:func:`flashsr.projection.check_sensor_fit`), raises; with ``failed`` it is
    recorded there (``{name: reason}``), announced on stdout, and the evaluation goes on."""
    with worker_pool(workers) as pool:
        ahead = lookahead(pool, workers)
        scoring = _Scoring(upsamplers, sensor, protocols, mc_samples, dict(voxel_size=voxel_size, bins=bins),
                           surface, pool, batch, ahead * len(upsamplers) * len(protocols))
        loaded = prefetch(pool, _load, frames, ahead)
        for (frame, _), image in tqdm(loaded, desc="evaluate", unit="frame", total=total, disable=None):
            gt = _ground_truth(frame, image, device, failed)
            if gt is not None:
                scoring.add(frame, gt)
        scoring.finish()
    return scoring.scores


def _ground_truth(frame: str, image: Future, device: str, failed: dict[str, str] | None) -> torch.Tensor | None:
    """The loaded ``(H, W)`` metres ground truth of ``frame`` on ``device``; None for a scan that could not be read
    or does not fit the sensor when ``failed`` records it (announced on stdout), which it raises otherwise."""
    try:
        return torch.from_numpy(image.result()).to(device)
    except (ScanFileError, OSError) as e:
        if failed is None:
            raise
        failed[frame] = first_line(e)
        tqdm.write(f"skipped {failed[frame]}")
        return None


@dataclass
class _Scoring:
    """The scores of :func:`score` as they are made: the frames waiting for their batch of ``batch`` (``pending``,
    name and ground truth), the metrics in flight in ``pool`` (``queued``, in the order of the scores; up to
    ``keep`` left there after a batch) and the scores collected (``scores``)."""

    upsamplers: dict[str, Upsampler]
    sensor: Sensor
    protocols: tuple[str, ...]
    mc_samples: int
    metric_kwargs: dict[str, Any]  # voxel_size, bins of evaluate_frame
    surface: dict[str, SurfaceStats] | None
    pool: Executor
    batch: int
    keep: int
    scores: list[tuple[str, str, str, dict[str, float]]] = field(default_factory=list)
    pending: list[tuple[str, torch.Tensor]] = field(default_factory=list)
    queued: deque[tuple[str, str, str, Future]] = field(default_factory=deque)

    def add(self, frame: str, gt: torch.Tensor) -> None:
        """Queue a frame's ground truth; a batch runs when full, and before a frame of another shape."""
        if self.pending and gt.shape != self.pending[0][1].shape:
            self.flush()
        self.pending.append((frame, gt))
        if len(self.pending) == self.batch:
            self.flush()

    def finish(self) -> None:
        """Run the last, incomplete batch and collect every score."""
        if self.pending:
            self.flush()
        self.collect(0)

    def flush(self) -> None:
        """Run every model on the pending frames (one batch), queue their metrics per protocol, pool their
        surface classes, then collect the metrics beyond ``keep``."""
        gts = torch.stack([gt for _, gt in self.pending])
        # MC dropout for the first model and every learned one; parameter-free baselines are deterministic
        preds = {name: predict(up, gts, self.mc_samples if i == 0 or is_learned(up.model) else 0)[0]
                 for i, (name, up) in enumerate(self.upsamplers.items())}
        for k, (frame, gt) in enumerate(self.pending):
            classes = {}  # (factor, offset) -> surface classes of this frame, shared by models that keep the same rows
            for name, up in self.upsamplers.items():
                pred = preds[name][k]
                for protocol in self.protocols:
                    self.queued.append((name, protocol, frame, self.pool.submit(
                        _frame_metrics, pred, gt, self.sensor, protocol, up.factor, **self.metric_kwargs)))
                if self.surface is not None:
                    rows = (up.factor, up.offset)
                    if rows not in classes:
                        classes[rows] = surface_classes(gt, *rows)
                    self.surface.setdefault(name, SurfaceStats()).add(pred, gt, *rows, classes=classes[rows])
        self.pending.clear()
        self.collect(self.keep)

    def collect(self, keep: int) -> None:
        """Move the queued metrics into ``scores`` until ``keep`` are left in flight; :class:`WorkError` for a NaN
        prediction (the model is broken, not the scan)."""
        while len(self.queued) > keep:
            name, protocol, frame, future = self.queued.popleft()
            try:
                self.scores.append((name, protocol, frame, future.result()))
            except ValueError as e:  # a NaN prediction: the model is broken, not the scan
                raise WorkError(f"{frame}, model {name}: {first_line(e)}") from e


def write_results(out: Path, scores: list[tuple[str, str, str, dict[str, float]]], summary: dict) -> str:
    """Write :data:`RESULT_FILES` into ``out`` (created), each atomically: ``metrics.csv`` (a row per score of
    :func:`score`), ``summary.json`` (``summary``, NaN as null) and ``table.md`` (:func:`table_markdown`, returned)."""
    table = table_markdown(summary)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "metrics.csv", _csv([{"model": m, "protocol": p, "frame": f} | s for m, p, f, s in scores]))
    write_text_atomic(out / "summary.json", json.dumps(_json_safe(summary), indent=1) + "\n")
    write_text_atomic(out / "table.md", table)
    return table
