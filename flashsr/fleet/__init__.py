"""Run ``flashsr upsample`` and ``flashsr evaluate`` on a Ray cluster (``--ray [ADDRESS|auto|local]``).

The work of one machine, spread over the actors of a Ray cluster: the inputs become a Ray dataset whose rows are
*chunks* (the frames of one forward pass, ``--batch`` consecutive scans or rotations, as the one-machine loop
groups them), and ``--actors N`` Ray Data actors, each holding the model (loaded once per actor, with
``--cpus-per-actor`` CPUs and ``--gpus-per-actor`` GPUs), run the same per-scan functions as one machine on each
chunk: :func:`flashsr.batch.upsample_files` (read, project, predict, merge, write),
:meth:`flashsr.infer.Upsampler.upsample_batch` for rotations, :func:`flashsr.evaluate.score`. The outputs are
therefore the one-machine ones, byte for byte (tested), and written the same way: atomically, with today's names,
finished ones kept on a rerun (resume) unless ``--overwrite``.

Decisions:

- Rows are chunks, not single scans: a float32 forward pass of one frame takes other kernels than one of several
  (measured: a batch of one differs from a batch of four in the last bits), so equal chunks are what make the
  outputs equal. A scan that cannot be read leaves its chunk one frame short, as the one-machine loop would fill
  the slot with the next scan: the outputs of such a chunk may differ in the last bits (parameter-free models:
  never).
- A worker that dies mid-chunk (killed, out of memory, its node lost) is restarted by Ray and its chunk retried
  (Ray Data's defaults for actors: ``max_restarts=-1``, ``max_task_retries=-1``); the atomic writes leave no half
  file, and the retry removes the temporary files of the killed attempt and skips what it finished. An error in
  a chunk (a bug, a model that fails) is reported naming the chunk's first input, and the job goes on (exit 1).
- ``--ray local`` (the default of a bare ``--ray``) starts a Ray instance on this machine, or uses the one this
  process already started (tests); ``auto`` joins the cluster this machine is part of (``ray start``);
  ``HOST:PORT`` or ``ray://HOST:PORT`` a given head. An address nothing answers on is refused in seconds (exit 2)
  instead of Ray's minute of retries.
- Ray's own output (worker logs, progress bars, execution plans) is kept off the user's terminal: the driver
  shows one progress bar (rows done, rows/s, failures) and one closing line with the peak memory of an actor.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import pickle
import resource
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from tqdm import tqdm

from flashsr.errors import UsageError, first_line

#: What a user without Ray is told (exit 2).
INSTALL_HINT = "pip install 'flashsr[ray]'"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``, ``--actors``, ``--cpus-per-actor``, ``--gpus-per-actor`` (upsample, evaluate)."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on a Ray cluster (docs/fleet.md; needs " + INSTALL_HINT + "): 'local' (a bare --ray) "
                        "starts one on this machine, 'auto' joins this machine's cluster, HOST:PORT or "
                        "ray://HOST:PORT a given head")
    p.add_argument("--actors", type=int, default=2, metavar="N",
                   help="--ray: actors that each load the model once and take chunks of --batch frames (default 2)")
    p.add_argument("--cpus-per-actor", type=float, default=1, metavar="C",
                   help="--ray: CPUs Ray reserves for each actor, also its torch threads (default 1)")
    p.add_argument("--gpus-per-actor", type=float, default=0, metavar="G",
                   help="--ray: GPUs for each actor (default 0; give --device cuda with it)")


def check_options(args: argparse.Namespace) -> None:
    """Refuse (:class:`UsageError`) fleet options out of range, and ``--actors`` and friends without ``--ray``."""
    if args.ray is None:
        given = [o for o, v, d in (("--actors", args.actors, 2), ("--cpus-per-actor", args.cpus_per_actor, 1),
                                   ("--gpus-per-actor", args.gpus_per_actor, 0)) if v != d]
        if given:
            raise UsageError(f"{given[0]} applies to --ray runs only")
        return
    if args.actors < 1:
        raise UsageError(f"--actors must be >= 1, got {args.actors}")
    if args.cpus_per_actor <= 0 or args.gpus_per_actor < 0:
        raise UsageError(f"--cpus-per-actor must be > 0 and --gpus-per-actor >= 0, got {args.cpus_per_actor:g} "
                         f"and {args.gpus_per_actor:g}")
    if args.gpus_per_actor and not args.device.startswith("cuda"):
        raise UsageError("--gpus-per-actor needs --device cuda (the actors' model runs there)")


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401 - the pipeline runs on Ray Data
    except ImportError as e:
        raise UsageError(f"--ray needs Ray: {INSTALL_HINT} ({e})") from None
    return ray


def _check_address(address: str) -> None:
    """Refuse a ``HOST:PORT`` (or ``ray://HOST:PORT``) that nothing answers on within 5 s."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--ray {address}: not an address (give local, auto, HOST:PORT or ray://HOST:PORT)")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as e:
        raise UsageError(f"--ray {address}: no Ray cluster answers there ({e.strerror or e}); start one with "
                         "`ray start --head` or give its head's address") from None


@contextlib.contextmanager
def cluster(args: argparse.Namespace) -> Iterator[Any]:
    """Connect to the cluster ``--ray`` names (the ``ray`` module inside; shut down after, where started here)."""
    check_options(args)
    ray = _ray()
    for name in ("ray", "ray.data"):
        logging.getLogger(name).setLevel(logging.ERROR)
    ray.data.DataContext.get_current().enable_progress_bars = False
    if ray.is_initialized():
        yield ray
        return
    address = None if args.ray == "local" else args.ray
    if address not in (None, "auto"):
        _check_address(address)
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")  # Ray's C++ warnings on the driver's stderr
    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR, include_dashboard=False)
    except ConnectionError as e:
        raise UsageError(f"--ray {args.ray}: {first_line(e)}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def worker_args(args: argparse.Namespace, **fixed: Any) -> argparse.Namespace:
    """``args`` for the actors: the ``fixed`` values (decisions the driver took once, e.g. ``amp``, so that no
    actor measures its own) and ``--threads`` defaulting to ``--cpus-per-actor``."""
    threads = args.threads or max(1, int(args.cpus_per_actor))
    return argparse.Namespace(**{**vars(args), "threads": threads, **fixed})


@dataclass
class Result:
    """What the actors returned for one chunk: ``value`` (the work's result) or ``error`` (its one-line cause);
    ``rss_mib``: the peak resident memory of the actor that ran it."""

    index: int
    value: Any
    error: str | None
    rss_mib: float


def _actor_class(make: Callable[[], Callable[[Any], Any]]) -> type:
    """A Ray Data callable class whose instances run ``make()``'s work function on each chunk (``make`` runs once
    per actor: the model is loaded there). Built here so that ``make`` travels inside the class, not as an
    argument in Ray's object store."""

    class FleetWorker:
        def __init__(self) -> None:
            self.work = make()

        def __call__(self, batch: dict) -> dict:
            values, errors = [], []
            for chunk in batch["chunk"]:
                try:
                    values.append(pickle.dumps(self.work(pickle.loads(chunk))))
                    errors.append("")
                except Exception as e:  # noqa: BLE001 - reported with the chunk's name, the job goes on
                    values.append(b"")
                    errors.append(first_line(e) or type(e).__name__)
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            return {"index": batch["index"], "value": values, "error": errors, "rss": [rss] * len(values)}

    return FleetWorker


def run_chunks(ray: Any, args: argparse.Namespace, chunks: Sequence[Any], make: Callable[[], Callable[[Any], Any]],
               *, sizes: Sequence[int], unit: str, failures: Callable[[Any], int] = lambda value: 0
               ) -> Iterator[Result]:
    """Run ``make()``'s work on every chunk on ``--actors`` actors, yielding each :class:`Result` as it comes
    (any order). ``sizes[i]``: the frames of chunk ``i`` (the progress bar counts frames, in ``unit``);
    ``failures(value)``: how many of a chunk's frames failed (shown beside the bar). Ends with one stderr line:
    frames, seconds, frames/s, actors, the largest actor's peak memory (MiB) and the failures."""
    rows = [{"index": i, "chunk": pickle.dumps(c)} for i, c in enumerate(chunks)]
    if not rows:
        return
    actors = min(args.actors, len(rows))
    dataset = ray.data.from_items(rows, override_num_blocks=min(len(rows), 4 * actors)).map_batches(
        _actor_class(make), batch_size=1, compute=ray.data.ActorPoolStrategy(size=actors),
        num_cpus=args.cpus_per_actor, num_gpus=args.gpus_per_actor or None)
    start, failed, rss = time.perf_counter(), 0, 0.0
    with tqdm(total=sum(sizes), unit=unit, desc=f"ray x{actors}", disable=None) as bar:
        for row in dataset.iter_rows():
            value = pickle.loads(row["value"]) if not row["error"] else None
            result = Result(int(row["index"]), value, row["error"] or None, float(row["rss"]))
            failed += sizes[result.index] if result.error else failures(value)
            rss = max(rss, result.rss_mib)
            bar.update(sizes[result.index])
            bar.set_postfix(failed=failed, refresh=False)
            yield result
    seconds = time.perf_counter() - start
    print(f"ray: {sum(sizes)} {unit}(s) in {seconds:.1f} s ({sum(sizes) / seconds:.2f} {unit}/s) on {actors} "
          f"actor(s), peak memory per actor {rss:.0f} MiB, {failed} failed", file=sys.stderr)


def chunked(items: Sequence[Any], size: int) -> list[list[Any]]:
    """``items`` in consecutive chunks of ``size`` (the last one shorter)."""
    return [list(items[i:i + size]) for i in range(0, len(items), size)]
