"""Overlap the CPU work around a model (reading and projecting scans, metrics, merging and writing outputs) with
the model itself, in worker threads; used by ``flashsr evaluate`` and ``flashsr upsample`` (``--workers N``).

``workers=0`` runs everything in the calling thread, in order, as a plain loop would. ``workers=N`` runs the
submitted work in ``N`` threads: numpy, pykdtree, torch and file I/O release the GIL for the bulk of it, so the
work runs beside the model. Threads, not processes: on the 2-core VM worker processes were slower in every
setting measured (each pays ~2 s to start and import torch, and every array is pickled both ways; numbers in
``benchmarks/README.md``, "Offline throughput"). Work is submitted a bounded number of items ahead and its
results come back in submission order, so outputs and scores are the same as without workers (tested).
"""
from __future__ import annotations

from collections import deque
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")


class InlineExecutor(Executor):
    """An executor that runs each call at once in the calling thread (``workers=0``)."""

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> "Future[T]":
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # delivered by future.result(), as a pool does
            future.set_exception(e)
        return future


@contextmanager
def worker_pool(workers: int) -> Iterator[Executor]:
    """An executor with ``workers`` threads, or an :class:`InlineExecutor` for ``workers=0``."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 0:
        yield InlineExecutor()
        return
    pool = ThreadPoolExecutor(workers, thread_name_prefix="flashsr-worker")
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def lookahead(pool: Executor, workers: int) -> int:
    """How many items to keep in flight beyond the one being consumed: none inline, else two per worker."""
    return 0 if isinstance(pool, InlineExecutor) else 2 * workers


def prefetch(pool: Executor, fn: Callable[[T], Any], items: Iterable[T], ahead: int) -> Iterator[tuple[T, Future]]:
    """``(item, future of fn(item))`` in the order of ``items``, with up to ``ahead`` later items already
    submitted; ``future.result()`` raises what ``fn`` raised, so one bad item does not stop the others."""
    window: deque[tuple[T, Future]] = deque()
    for item in items:
        window.append((item, pool.submit(fn, item)))
        if len(window) > ahead:
            yield window.popleft()
    while window:
        yield window.popleft()
