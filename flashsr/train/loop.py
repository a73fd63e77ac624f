"""The training loop (nanoGPT style): one function that runs alone or under ``torchrun`` (DDP).

Outputs in ``train.out_dir`` (rank 0 only): ``config.yaml`` (the resolved config), ``split/`` (the drive split,
when ``data.root`` was given), ``metrics.jsonl`` (one JSON object per log step and per validation),
``last.safetensors`` + ``last.state.pt`` (after every epoch), ``best.safetensors`` (lowest validation MAE),
``epoch_NNNN.safetensors`` (the newest ``train.keep_last_n``) and ``tb/`` (TensorBoard, when installed).

Exact resume: the data order is a seeded permutation per epoch (``DistributedSampler(seed, epoch)``), the
augmentation of frame ``i`` in epoch ``e`` is seeded by ``(seed, e, i)``, the schedule is a function of the step,
and the RNG states are saved with the optimiser after every epoch; ``--resume`` restarts from the last finished
epoch and, on the CPU, reproduces the uninterrupted run bit for bit.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Subset
from tqdm import tqdm

import flashsr
from flashsr.data import Augment, RangePairDataset, read_split, split_dataset
from flashsr.data.split import plan_split
from flashsr.errors import UsageError, WorkError
from flashsr.io import write_text_atomic
from flashsr.metrics import UndefinedMetricWarning, aggregate, evaluate_frame
from flashsr.models import create_model, factory
from flashsr.projection import from_network
from flashsr.sensors import Sensor, get_sensor
from flashsr.train import checkpoint as ckpt
from flashsr.train import distributed
from flashsr.train.config import Config, ConfigError, DataConfig, SimulateConfig, config_to_dict, dump_config, load_config
from flashsr.train.distributed import DistInfo
from flashsr.train.schedule import learning_rate

#: Keys that may differ between a run and its ``--resume`` (they do not change the numbers).
RESUME_FREE_KEYS = {"train.device", "train.log_every", "train.tensorboard", "data.workers", "data.cache",
                    "data.cache_dir"}


class TrainingError(WorkError, RuntimeError):
    """A run that cannot start, or had to stop; the message says why and what to do."""


class RunRefused(UsageError, ValueError):
    """A run refused before it started, nothing written (exit 2): ``--resume`` without a run, an ``out_dir`` that
    holds another run, a batch larger than the training frames; the message says why and what to do."""


# --- set-up checks -------------------------------------------------------------------------------------------------

def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}{k}.") if isinstance(v, dict) and k != "kwargs" else {prefix + k: v}
    return out


def check_run(cfg: Config, resume: bool) -> None:
    """Refuse (:class:`RunRefused`, before anything is written) to overwrite a run, to resume none, or to resume
    a different one."""
    out = Path(cfg.train.out_dir)
    has_run = (out / f"last{ckpt.WEIGHTS}").is_file()
    if resume and not has_run:
        raise RunRefused(f"--resume: {out} holds no last{ckpt.WEIGHTS} to resume from; leave out --resume to start "
                         "a run there")
    if has_run and not resume:
        raise RunRefused(f"{out} already holds a run; pass --resume to continue it or set train.out_dir")
    if resume:
        saved = _flat(config_to_dict(load_config(out / "config.yaml")))
        now = _flat(config_to_dict(cfg))
        diff = [k for k in sorted((saved.keys() | now.keys()) - RESUME_FREE_KEYS) if saved.get(k) != now.get(k)]
        if diff:
            raise RunRefused(f"--resume: the config differs from {out}/config.yaml in "
                             + ", ".join(f"{k} ({saved.get(k)!r} -> {now.get(k)!r})" for k in diff))


def check_batch(cfg: DataConfig, n_train: int, world: int) -> None:
    """Refuse (:class:`RunRefused`) ``n_train`` training frames that make no batch of ``cfg.batch_size`` on each
    of ``world`` processes (the sampler drops the incomplete last batch)."""
    if n_train // world < cfg.batch_size:
        raise RunRefused(f"{n_train} training frame(s) make no batch of data.batch_size={cfg.batch_size} on each "
                         f"of {world} process(es); lower data.batch_size or add frames")


def planned_train_frames(cfg: DataConfig) -> int | None:
    """How many training frames the run will have, known before anything is written (split lists given, or a
    ``data.root`` that exists: its split computed in memory); None when the data is still to be simulated or
    cannot be split (:func:`split_files` reports that)."""
    try:
        if cfg.train_list is not None:
            return len(read_split(cfg.train_list, cfg.root))
        if Path(cfg.root).is_dir():
            return len(plan_split(cfg.root, cfg.split_seed, cfg.split)[1]["train"])
    except (OSError, ValueError):
        return None
    return None


def check_out_dir(cfg: Config, resume: bool) -> Path:
    """Refuse a run that must not start (:func:`check_run`), then create ``train.out_dir`` and prove it
    writable."""
    check_run(cfg, resume)
    out = Path(cfg.train.out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_bytes(b"ok")
        probe.unlink()
    except OSError as e:
        raise TrainingError(f"output directory {out} is not writable ({e}); set train.out_dir") from None
    return out


def checkpoint_bytes(model: nn.Module, keep_last_n: int) -> int:
    """Bytes the run's checkpoints take: last weights + AdamW state (~3x weights), best, per-epoch copies."""
    weights = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    return weights * (3 + 1 + keep_last_n)


def check_free_space(out: Path, need: int) -> None:
    """Fail before training unless ``out`` has at least ``2 * need`` bytes free."""
    free = shutil.disk_usage(out).free
    if free < 2 * need:
        raise TrainingError(f"{out}: {free / 1e6:.1f} MB free, need at least {2 * need / 1e6:.1f} MB "
                            "(twice this run's checkpoints); free space or set train.out_dir")


# --- data ----------------------------------------------------------------------------------------------------------

def simulate_data(sim: SimulateConfig, root: Path) -> None:
    """Write the simulated data set ``root`` with ``flashsr simulate`` (no labels), into a hidden sibling folder that
    is renamed into place when complete (an interrupted simulation resumes there on the next run)."""
    from flashsr.simulate import cli as simulate_cli

    parser = argparse.ArgumentParser()
    simulate_cli.add_arguments(parser)
    partial = root.with_name(f".{root.name}.partial")
    print(f"simulating {sim.sequences} sequences x {sim.frames} frames of {sim.sensor} into {root}", flush=True)
    try:
        simulate_cli.run(parser.parse_args([
            "--sensor", sim.sensor, "--sequences", str(sim.sequences), "--frames", str(sim.frames),
            "--seed", str(sim.seed), "--preset", sim.preset, "--out", str(partial), "--no-labels"]))
    except UsageError as e:
        raise TrainingError(f"the simulator refused to write {partial} ({e}): delete that folder") from None
    try:
        partial.rename(root)
    except OSError:
        if not root.is_dir():  # not another run that finished the same simulation first
            raise


def split_files(cfg: DataConfig, out: Path, info: DistInfo) -> tuple[list[Path], list[Path]]:
    """Training and validation files: from the split lists, or a seeded drive split of ``root`` (rank 0 writes it).
    With ``data.simulate``, rank 0 first simulates ``root`` if it is missing."""
    if info.is_main and cfg.simulate is not None and not Path(cfg.root).exists():
        simulate_data(cfg.simulate, Path(cfg.root))
    distributed.barrier(info)
    if cfg.train_list is not None:
        return read_split(cfg.train_list, cfg.root), read_split(cfg.val_list, cfg.root)
    if not Path(cfg.root).exists():
        raise TrainingError(f"data.root {cfg.root} does not exist: set data.root=... to your data set folder")
    if info.is_main:
        try:
            split_dataset(cfg.root, out / "split", seed=cfg.split_seed, fractions=cfg.split)
        except ValueError as e:  # no scans, or too few drives for the split
            raise TrainingError(f"data.root {cfg.root}: {e}") from None
    distributed.barrier(info)
    return read_split(out / "split" / "train.txt"), read_split(out / "split" / "val.txt")


def build_data(cfg: Config, out: Path, info: DistInfo) -> tuple[DataLoader, DataLoader, DistributedSampler]:
    """``(train_loader, val_loader, train_sampler)``; validation frames are sharded over ranks, not augmented."""
    d, sensor = cfg.data, get_sensor(cfg.data.sensor)
    train_files, val_files = split_files(d, out, info)
    val_files = val_files[: d.val_frames]
    if len(val_files) < info.world:
        raise TrainingError(f"{len(val_files)} validation frame(s) for {info.world} processes; need one each")
    common = dict(sensor=sensor, factor=d.factor, range_window=d.range_window, seed=cfg.train.seed, cache=d.cache,
                  encoding=d.encoding, cache_dir=d.cache_dir)
    train_ds = RangePairDataset(train_files, augment=Augment(**dataclasses.asdict(d.augment)), **common)
    # validation scores what `flashsr evaluate` scores: windowed input, the ground truth as measured
    val_ds = Subset(RangePairDataset(val_files, window_target=False, **common),
                    range(info.rank, len(val_files), info.world))
    sampler = DistributedSampler(train_ds, num_replicas=info.world, rank=info.rank, shuffle=True,
                                 seed=cfg.train.seed, drop_last=True)
    # Workers are not persistent: each epoch's workers get the dataset with the current epoch (set_epoch).
    loader = dict(num_workers=d.workers, pin_memory=info.device.type == "cuda")
    check_batch(d, len(train_files), info.world)  # data simulated by this run: only known now
    train = DataLoader(train_ds, batch_size=d.batch_size, sampler=sampler, drop_last=True, **loader)
    return train, DataLoader(val_ds, batch_size=d.batch_size, **loader), sampler


# --- model, optimiser, loss ----------------------------------------------------------------------------------------

def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay on weights with ndim >= 2, none on biases, norm weights, scalars and the names the
    model lists in ``no_weight_decay()`` (timm convention, e.g. relative-position tables)."""
    skip = set(model.no_weight_decay()) if hasattr(model, "no_weight_decay") else set()
    decay, plain = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (plain if p.ndim < 2 or name in skip else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": plain, "weight_decay": 0.0}]


def loss_fn(pred: torch.Tensor, target: torch.Tensor, kind: str, mask_empty: bool,
            encoding: str = "log") -> torch.Tensor:
    """L1 between network-space images ``(B, 1, H, W)``: on ``log1p(r/80)`` (``l1_log``) or in metres (``l1_m``,
    decoded with ``encoding``); with ``mask_empty`` only over pixels where the target has a return."""
    if kind == "l1_m":
        pred, target = from_network(pred, encoding), from_network(target, encoding)
    err = (pred - target).abs()
    if not mask_empty:
        return err.mean()
    mask = target > 0
    return (err * mask).sum() / mask.sum().clamp(min=1)


@torch.no_grad()
def validate(model: nn.Module, loader: DataLoader, sensor: Sensor, factor: int, info: DistInfo,
             autocast: contextlib.AbstractContextManager, encoding: str = "log") -> dict[str, float]:
    """Mean per-frame metrics (:func:`flashsr.metrics.evaluate_frame`, TULIP protocol) over all ranks' frames:
    the protocol of ``flashsr evaluate`` when ``loader`` holds the measured ground truth (``window_target=False``,
    as :func:`build_data` makes it), so ``val_mae`` is the number ``flashsr evaluate`` gives on those frames."""
    model.eval()
    frames = []
    for low, high in loader:
        with autocast:
            pred = model(low.to(info.device, non_blocking=True))
        with warnings.catch_warnings():  # NaN (e.g. an empty range bin) is expected; aggregate() skips it
            warnings.simplefilter("ignore", UndefinedMetricWarning)
            for p, g in zip(from_network(pred.float(), encoding).cpu(), from_network(high, encoding)):
                frames.append(evaluate_frame(p[0], g[0], sensor, "tulip", factor))
    model.train()
    return aggregate(f for rank_frames in distributed.all_gather_objects(frames, info) for f in rank_frames)["mean"]


# --- logging -------------------------------------------------------------------------------------------------------

class MetricsLog:
    """``metrics.jsonl`` (one JSON object per line) plus TensorBoard scalars when the package is installed."""

    def __init__(self, out: Path, tensorboard: bool, keep_until_step: int | None):
        self.path = out / "metrics.jsonl"
        if keep_until_step is not None and self.path.exists():  # resume: drop what the killed run logged later
            lines = [ln for ln in self.path.read_text().splitlines() if json.loads(ln)["step"] <= keep_until_step]
            write_text_atomic(self.path, "".join(ln + "\n" for ln in lines))
        self.file = self.path.open("w" if keep_until_step is None else "a")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:
                pass

    def write(self, record: dict[str, Any]) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in record.items():
                if k not in ("step", "epoch") and isinstance(v, float):
                    self.tb.add_scalar(k, v, record["step"])

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def save_epoch(out: Path, model: nn.Module, meta: dict[str, Any], state: dict[str, Any], improved: bool,
               keep_last_n: int) -> None:
    """Write ``last`` (weights + training state), ``best`` when ``improved``, and the pruned per-epoch weights."""
    factory.save_weights(out / f"last{ckpt.WEIGHTS}", model, meta)
    ckpt.save_state(out / f"last{ckpt.STATE}", state)
    if improved:
        factory.save_weights(out / f"best{ckpt.WEIGHTS}", model, meta)
    if keep_last_n:
        factory.save_weights(out / f"epoch_{meta['epoch']:04d}{ckpt.WEIGHTS}", model, meta)
        ckpt.prune_epochs(out, keep_last_n)


# --- the loop ------------------------------------------------------------------------------------------------------

def train(cfg: Config, resume: bool = False) -> dict[str, Any]:
    """Train ``cfg``'s model; returns ``{"out_dir", "epoch", "step", "best_mae", "last_val"}``.

    On CPU, glibc is told to keep freed heap memory (:func:`flashsr.bench.keep_freed_memory`): on this project's
    2-core VM that made steps several times faster (``benchmarks/README.md``, training throughput).

    Raises :class:`TrainingError` for a run that cannot start (unwritable or full output directory, existing run,
    no batches) or that diverged (non-finite loss; the last good checkpoint is kept), :class:`ConfigError` for a
    ``train.device`` this machine does not have.
    """
    from flashsr.bench import keep_freed_memory
    from flashsr.hardware import parse_device

    if cfg.train.device != "auto":
        try:
            parse_device(cfg.train.device)
        except ValueError as e:  # e.g. cuda on a machine without CUDA
            raise ConfigError(f"train.device: {e}") from None
    info = distributed.setup(cfg.train.device)
    if info.device.type == "cpu":

        keep_freed_memory()  # page faults for re-allocated activations cost more than the steps here (README)
    try:
        result = _train(cfg, resume, info)
    except BaseException:
        distributed.cleanup(ok=False)
        raise
    distributed.cleanup()
    return result


@dataclasses.dataclass
class _Run:
    """One training run as its steps share it: what :func:`_setup` built, and its progress (``step``, ``best``
    validation MAE in metres, ``last_val`` metrics, ``epochs_done``; ``elapsed`` s of a resumed run, ``t0`` the
    ``perf_counter`` time the run's clock counts from)."""

    cfg: Config
    info: DistInfo
    out: Path
    raw: nn.Module  # the model itself: its weights are validated and saved
    model: nn.Module  # raw, compiled and/or DDP-wrapped: what the training steps call
    opt: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    autocast: contextlib.AbstractContextManager
    train_loader: DataLoader
    val_loader: DataLoader
    sampler: DistributedSampler
    sensor: Sensor
    meta: dict[str, Any]  # the checkpoints' metadata, less the epoch's own
    max_steps: float = math.inf
    log: MetricsLog | None = None  # rank 0 only
    start_epoch: int = 0
    epochs_done: int = 0
    step: int = 0
    best: float = math.inf
    elapsed: float = 0.0
    t0: float = 0.0
    last_val: dict[str, float] = dataclasses.field(default_factory=dict)


def _train(cfg: Config, resume: bool, info: DistInfo) -> dict[str, Any]:
    """:func:`train` on the process group ``info``: set up, the baseline, the epochs, the final checks."""
    run = _setup(cfg, resume, info)
    if cfg.train.val_baseline and not resume:
        _validate_baseline(run)
    run.t0 = time.perf_counter() - run.elapsed
    run.epochs_done = run.start_epoch
    for epoch in range(run.start_epoch, cfg.train.epochs):
        if run.step >= run.max_steps:
            break
        _train_epoch(run, epoch)
        _end_epoch(run, epoch + 1)
    distributed.sync_buffers(run.raw, info)
    distributed.write_rank_hash(run.raw, info)
    if run.log is not None:
        run.log.close()
    return {"out_dir": str(run.out), "epoch": run.epochs_done, "step": run.step, "best_mae": run.best,
            "last_val": run.last_val}


def _new_model(cfg: Config) -> nn.Module:
    """``cfg.model`` built (:func:`create_model`); :class:`TrainingError` for a model that cannot be built or has
    nothing to train."""
    try:
        model = create_model(cfg.model.name, **cfg.model.kwargs)
    except (KeyError, TypeError, ValueError) as e:
        reason = e.args[0] if isinstance(e, KeyError) else e
        raise TrainingError(f"model {cfg.model.name!r} with kwargs {cfg.model.kwargs}: {reason}") from None
    if not getattr(model, "learned", True) or not any(p.requires_grad for p in model.parameters()):
        raise TrainingError(f"model {cfg.model.name!r} has no parameters to train")
    return model


def _precision(amp: str, dev: torch.device, main: bool
               ) -> tuple[contextlib.AbstractContextManager, torch.amp.GradScaler]:
    """The autocast context and gradient scaler of ``train.amp`` on ``dev`` (``fp16`` needs CUDA: float32
    elsewhere, with a warning on rank 0)."""
    used = amp if dev.type == "cuda" or amp == "bf16" else "none"  # bf16 autocast uses AMX/AVX-512 on CPUs
    if used != amp and main:
        warnings.warn(f"train.amp={amp!r} needs CUDA; training in float32 on {dev}")
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16 if used == "bf16" else torch.float16,
                              enabled=used != "none")
    return autocast, torch.amp.GradScaler(dev.type, enabled=used == "fp16")


def _setup(cfg: Config, resume: bool, info: DistInfo) -> _Run:
    """Refuse a run that must not start (every rank together, before any write), then build the model, data,
    optimiser and precision, restore a resumed run, open the metrics log and announce the run (rank 0)."""
    t, main, dev = cfg.train, info.is_main, info.device
    if (n_train := planned_train_frames(cfg.data)) is not None:  # every rank: refused together, before any write
        check_batch(cfg.data, n_train, info.world)
    out = check_out_dir(cfg, resume) if main else Path(t.out_dir)
    torch.manual_seed(t.seed)
    raw = _new_model(cfg)
    if main:
        check_free_space(out, checkpoint_bytes(raw, t.keep_last_n))
        write_text_atomic(out / "config.yaml", dump_config(cfg))
    train_loader, val_loader, sampler = build_data(cfg, out, info)
    raw = raw.to(dev)
    opt = torch.optim.AdamW(param_groups(raw, cfg.optim.weight_decay), lr=cfg.optim.lr, betas=cfg.optim.betas,
                            eps=cfg.optim.eps)
    autocast, scaler = _precision(t.amp, dev, main)
    model = torch.compile(raw) if t.compile else raw
    if info.world > 1:
        model = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    sensor = get_sensor(cfg.data.sensor)
    meta = {"model": cfg.model.name, "model_kwargs": cfg.model.kwargs, "sensor": sensor.to_dict(),
            "factor": cfg.data.factor, "range_window": cfg.data.range_window, "encoding": cfg.data.encoding,
            "flashsr_version": flashsr.__version__}
    run = _Run(cfg, info, out, raw, model, opt, scaler, autocast, train_loader, val_loader, sampler, sensor, meta)
    torch.manual_seed(t.seed + info.rank)
    if resume:
        _restore(run)
    run.max_steps = min(t.max_steps or math.inf, t.epochs * len(train_loader))
    if main:
        run.log = MetricsLog(out, t.tensorboard, run.step if resume else None)
        n_params = sum(p.numel() for p in raw.parameters())
        print(f"train {cfg.model.name} ({n_params:,} parameters) on {dev} x{info.world}: "
              f"{len(train_loader.dataset)} train / {len(val_loader.dataset.dataset)} val frames, "
              f"{len(train_loader)} steps per epoch, epochs {run.start_epoch + 1}-{t.epochs}, out {out}", flush=True)
    return run


def _restore(run: _Run) -> None:
    """Load the last finished epoch of ``run.out``: weights, optimiser, scaler, this rank's RNG streams and the
    progress (epoch, step, best MAE, elapsed time)."""
    run.raw.load_state_dict(factory.strip_prefixes(load_file(str(run.out / f"last{ckpt.WEIGHTS}"))))
    state = ckpt.load_state(run.out / f"last{ckpt.STATE}")
    run.opt.load_state_dict(state["optimizer"])
    run.scaler.load_state_dict(state["scaler"])
    ckpt.set_rng_state(state["rng"][run.info.rank % len(state["rng"])])
    run.start_epoch, run.step, run.best, run.elapsed = state["epoch"], state["step"], state["best_mae"], \
        state["elapsed"]


def _validate_baseline(run: _Run) -> None:
    """Score the parameter-free ``train.val_baseline`` on the validation frames; logged at step 0 (rank 0)."""
    cfg = run.cfg
    name, d = cfg.train.val_baseline, cfg.data
    baseline = validate(create_model(name, upscale=d.factor, encoding=d.encoding), run.val_loader, run.sensor,
                        d.factor, run.info, run.autocast, d.encoding)
    if run.info.is_main:
        run.log.write({"step": 0, "epoch": 0, "baseline": name, **{f"baseline_{k}": v for k, v in baseline.items()}})
        print(f"baseline {name}: val MAE {baseline['mae']:.4f} m", flush=True)


def _train_epoch(run: _Run, epoch: int) -> None:
    """The steps of epoch ``epoch`` (0-based), up to ``max_steps``; the loss, averaged over the steps since the last
    record and over the ranks, is logged every ``train.log_every`` steps, at the last step and at the epoch's
    end."""
    cfg, t, dev = run.cfg, run.cfg.train, run.info.device
    steps_per_epoch = len(run.train_loader)
    run.sampler.set_epoch(epoch)
    run.train_loader.dataset.set_epoch(epoch)
    running, count = torch.zeros((), device=dev), 0
    bar = tqdm(run.train_loader, desc=f"epoch {epoch + 1}/{t.epochs}", disable=not run.info.is_main, leave=False,
               dynamic_ncols=True, mininterval=1.0)
    for i, (low, high) in enumerate(bar):
        lr = learning_rate(cfg.schedule, cfg.optim.lr, epoch + i / steps_per_epoch, t.epochs)
        loss = _step(run, epoch, lr, low, high)
        run.step += 1
        running, count = running + loss.detach(), count + 1
        if run.step % t.log_every == 0 or run.step >= run.max_steps or i + 1 == steps_per_epoch:
            mean_loss = distributed.all_sum(running, run.info).item() / (count * run.info.world)
            running, count = torch.zeros((), device=dev), 0
            bar.set_postfix(loss=f"{mean_loss:.4f}", lr=f"{lr:.2e}", refresh=False)
            if run.log is not None:
                run.log.write({"step": run.step, "epoch": epoch + (i + 1) / steps_per_epoch, "loss": mean_loss,
                               "lr": lr, "time": time.perf_counter() - run.t0})
        if run.step >= run.max_steps:
            break
    bar.close()


def _step(run: _Run, epoch: int, lr: float, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """One optimiser step at learning rate ``lr`` on a batch, input ``low`` ``(B, 1, h, W)`` and target ``high``
    ``(B, 1, H, W)`` (network space); returns its loss. :class:`TrainingError`, nothing stepped, for a model whose
    output is not the target's shape or a non-finite loss."""
    t, dev, out = run.cfg.train, run.info.device, run.out
    for group in run.opt.param_groups:
        group["lr"] = lr
    low, high = low.to(dev, non_blocking=True), high.to(dev, non_blocking=True)
    with run.autocast:
        pred = run.model(low)
    if pred.shape != high.shape:
        raise TrainingError(f"model {run.cfg.model.name!r} maps {tuple(low.shape)} to {tuple(pred.shape)}, "
                            f"targets are {tuple(high.shape)}: check data.factor against its upscale")
    loss = loss_fn(pred.float(), high, t.loss, t.mask_empty, run.cfg.data.encoding)
    if not torch.isfinite(loss):
        kept = f"last good checkpoint: {out}/last{ckpt.WEIGHTS} (epoch {epoch})" if epoch else \
            "no checkpoint was written yet"
        raise TrainingError(f"loss is {loss.item()} at step {run.step + 1} (epoch {epoch + 1}): training "
                            f"diverged and stopped; {kept}. Try a lower optim.lr or set train.grad_clip")
    run.opt.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    if t.grad_clip is not None:
        run.scaler.unscale_(run.opt)
        nn.utils.clip_grad_norm_(run.raw.parameters(), t.grad_clip)
    run.scaler.step(run.opt)
    run.scaler.update()
    return loss


def _end_epoch(run: _Run, epochs_done: int) -> None:
    """After ``epochs_done`` epochs: validate (every ``train.val_every`` epochs and at ``max_steps``), keep the best
    MAE and save the checkpoints with every rank's RNG streams (rank 0 writes)."""
    t, info, d = run.cfg.train, run.info, run.cfg.data
    run.epochs_done, val = epochs_done, {}
    if t.val_every and (epochs_done % t.val_every == 0 or run.step >= run.max_steps):
        distributed.sync_buffers(run.raw, info)
        val = run.last_val = validate(run.raw, run.val_loader, run.sensor, d.factor, info, run.autocast, d.encoding)
        if run.log is not None:
            run.log.write({"step": run.step, "epoch": epochs_done, **{f"val_{k}": v for k, v in val.items()},
                           "time": time.perf_counter() - run.t0})
            tqdm.write(f"epoch {epochs_done}: step {run.step}, val MAE {val['mae']:.4f} m")
    improved = bool(val) and val["mae"] < run.best
    run.best = val["mae"] if improved else run.best
    rng = distributed.all_gather_objects(ckpt.rng_state(), info)  # each rank resumes its own streams
    if info.is_main:
        save_epoch(run.out, run.raw, run.meta | {"epoch": epochs_done, "step": run.step, "val_mae": val.get("mae")}, {
            "optimizer": run.opt.state_dict(), "scaler": run.scaler.state_dict(), "rng": rng, "epoch": epochs_done,
            "step": run.step, "best_mae": run.best, "elapsed": time.perf_counter() - run.t0}, improved, t.keep_last_n)
