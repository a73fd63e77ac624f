"""``flashsr evaluate ... --ray``: frames scored by Ray actors, aggregated on the driver into the same table (see
:mod:`flashsr.fleet`).

The frames (:data:`flashsr.evaluate.Frame`: a name and the loader of its ground truth) are made on the driver as
for one machine; a capture's rotations are decoded there and travel in the frames. Each chunk of ``--batch``
frames is scored in an actor by the one-machine :func:`flashsr.evaluate.score` (passed in: this module sits
below the verb), with the models loaded once per actor; the driver puts the scores back in frame order and
pools the surface statistics chunk by chunk in that order (:meth:`flashsr.surface.SurfaceStats.merge`), so
``metrics.csv``, ``summary.json`` and ``table.md`` are the one-machine ones. With ``--batch`` > 1 a class's
error sum is added chunk by chunk instead of frame by frame: ``summary.json``'s surface means may then differ in
the last bit, the table (4 decimals) does not. With ``--mc-samples`` the draws are random, as on one machine.
"""
from __future__ import annotations

import argparse
from functools import partial
from typing import Any, Callable, Iterable

from tqdm import tqdm

from flashsr import fleet
from flashsr.surface import SurfaceStats


def _score_work(score: Callable, load: Callable, args: argparse.Namespace, protocols: tuple[str, ...],
                options: dict[str, Any]) -> Callable:
    """An actor's work on a chunk of frames: ``(scores, failed, surface)`` of :func:`flashsr.evaluate.score`."""
    import torch

    torch.set_num_threads(args.threads)
    upsamplers, sensor = load()

    def work(frames: list) -> tuple[list, dict[str, str], dict[str, SurfaceStats]]:
        surface: dict[str, SurfaceStats] = {}
        failed: dict[str, str] = {}
        scores = score(upsamplers, frames, sensor, protocols, surface=surface, failed=failed, **options)
        return scores, failed, surface

    return work


def score(args: argparse.Namespace, load: Callable, frames: Iterable, sensor: Any, protocols: tuple[str, ...], *,
          score: Callable, surface: dict[str, SurfaceStats], failed: dict[str, str],
          **options: Any) -> list:
    """:func:`flashsr.evaluate.score`'s result (``score``) for ``frames``, computed on the cluster ``--ray``
    names; ``load()``: the verb's ``(upsamplers, sensor)``, run in each actor. ``surface`` and ``failed`` are
    filled in as ``score`` fills them; a failed frame is announced (``skipped ...``) as it is there."""
    chunks = fleet.chunked(list(frames), options.get("batch") or 1)
    results: dict[int, Any] = {}
    with fleet.cluster(args) as ray:
        make = partial(_score_work, score, load, fleet.worker_args(args), protocols, options)
        for result in fleet.run_chunks(ray, args, chunks, make, sizes=[len(c) for c in chunks], unit="frame",
                                       failures=lambda value: len(value[1])):
            results[result.index] = result
    scores: list = []
    for i, chunk in enumerate(chunks):
        result = results[i]
        if result.error:
            result.value = ([], {name: f"{name}: {result.error}" for name, _ in chunk}, {})
        chunk_scores, chunk_failed, chunk_surface = result.value
        scores += chunk_scores
        for name, reason in chunk_failed.items():
            failed[name] = reason
            tqdm.write(f"skipped {reason}")
        for model, stats in chunk_surface.items():
            surface.setdefault(model, SurfaceStats()).merge(stats)
    return scores
