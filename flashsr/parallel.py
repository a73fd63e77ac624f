"""Overlap the CPU work around a model (reading and projecting scans, metrics, merging and writing outputs) with
the model itself, in worker processes; used by ``flashsr evaluate`` and ``flashsr upsample`` (``--workers N``).

``workers=0`` runs everything in the calling process, in order, as a plain loop would (the default where the
machine has few cores: see ``benchmarks/README.md``, "Offline throughput"). ``workers=N`` starts ``N`` processes
(``spawn``: forking a process whose OpenMP threads are running can hang the child), each limited to one thread
so that they do not fight the model's threads for the cores. Work is submitted a bounded number of items ahead
and its results come back in submission order, so outputs and scores are the same as without workers.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")

#: Environment of a worker: one thread for every library that starts its own pool (OpenMP, MKL, OpenBLAS).
WORKER_THREADS_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class InlineExecutor(Executor):
    """An executor that runs each call at once in the calling process (``workers=0``)."""

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> "Future[T]":
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # delivered by future.result(), as a process pool does
            future.set_exception(e)
        return future


def _init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle (exit 130)
    os.environ.update({k: "1" for k in WORKER_THREADS_ENV})  # before the libraries that read them are loaded
    import torch

    torch.set_num_threads(1)


@contextmanager
def worker_pool(workers: int) -> Iterator[Executor]:
    """An executor with ``workers`` one-thread processes, or an :class:`InlineExecutor` for ``workers=0``."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 0:
        yield InlineExecutor()
        return
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker)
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
