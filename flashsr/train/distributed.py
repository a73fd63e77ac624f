"""Single-process or ``torchrun`` DDP: process group, device choice and the few collectives the loop needs.

Run alone, ``WORLD_SIZE`` is unset and nothing is initialised. Under ``torchrun --nproc_per_node=N`` each
process joins a group (``nccl`` on CUDA, ``gloo`` on CPU), uses GPU ``LOCAL_RANK``, and only rank 0 writes files.

Test mode: with ``FLASHSR_RANK_HASH_DIR`` set, every rank writes ``rank<R>.sha256`` there, the SHA-256 of its final
weights (:func:`state_hash`), so a test can check that all ranks ended identical.
"""
from __future__ import annotations

import gc
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the run."""

    rank: int
    world: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup(device: str = "auto") -> DistInfo:
    """Pick the device (``auto``: CUDA if present) and join the process group when launched by ``torchrun``."""
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       "cpu" if device == "auto" else device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"train.device={device!r} but CUDA is not available")
        dev = torch.device("cuda", local_rank if world > 1 else (dev.index or 0))
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank, world, local_rank, dev)


def cleanup(ok: bool = True) -> None:
    """Leave the process group. After a run that ended well (``ok``) every rank first waits for the others; then
    the collectives' leftovers are freed before the group goes (DDP's reducer holds gloo work objects, and freed
    during interpreter exit they abort the process: "terminate called without an active exception"). After an
    error no rank waits: a barrier would wait for ranks that never come."""
    if dist.is_initialized():
        if ok:
            dist.barrier()
        gc.collect()
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.world > 1:
        dist.barrier()


def all_sum(t: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Sum of ``t`` over all ranks (``t`` itself when alone)."""
    if info.world > 1:
        t = t.clone()
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def all_gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """``[obj of rank 0, obj of rank 1, ...]`` (picklable objects) on every rank."""
    if info.world == 1:
        return [obj]
    out: list[Any] = [None] * info.world
    dist.all_gather_object(out, obj)
    return out


def sync_buffers(model: nn.Module, info: DistInfo) -> None:
    """Copy rank 0's buffers (e.g. BatchNorm running statistics, which each rank updates on its own batches) to
    every rank, so that evaluation and the final state agree with rank 0's checkpoint."""
    if info.world > 1:
        for buf in model.buffers():
            dist.broadcast(buf, 0)


def state_hash(model: nn.Module) -> str:
    """SHA-256 of the model's state dict (keys in order, tensor bytes on the CPU)."""
    h = hashlib.sha256()
    for key, value in model.state_dict().items():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def write_rank_hash(model: nn.Module, info: DistInfo) -> None:
    """Test mode only (``FLASHSR_RANK_HASH_DIR`` set): write this rank's :func:`state_hash`."""
    folder = os.environ.get("FLASHSR_RANK_HASH_DIR")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / f"rank{info.rank}.sha256").write_text(state_hash(model))
