"""Training configuration: typed dataclasses, read from YAML with dotted ``key=value`` overrides.

A config file has up to five sections, ``model``, ``data``, ``optim``, ``schedule`` and ``train``, each mapping to
a dataclass below; missing keys take the defaults shown there. Relative paths are relative to the current
directory. ``load_config("configs/flash_kitti.yaml", ["train.epochs=3", "data.root=/data/kitti"])`` parses each
override value as YAML (``3`` is an int, ``null`` is None, ``[2, 80]`` a list) and checks every key and type;
mistakes raise :class:`ConfigError` naming the key.
"""
from __future__ import annotations

import contextlib
import dataclasses
import difflib
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from flashsr.errors import UsageError
from flashsr.sensors import get_sensor


class ConfigError(UsageError, ValueError):
    """An unknown key or a bad value in a training config; the message names the dotted key."""


def _check(ok: bool, key: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {msg}")


@dataclass
class ModelConfig:
    """``name``: a registered model (``flashsr models``); ``kwargs``: overrides of its constructor arguments."""

    name: str = "flash"
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class AugmentConfig:
    """Augmentations of :class:`flashsr.data.Augment`: random roll and flip in azimuth, random crop (columns),
    Gaussian noise of ``input_noise_m`` metres on the measured pixels of the low-res input (LiDAR-SR: 0.03)."""

    roll: bool = True
    flip: bool = True
    crop_width: int | None = None
    input_noise_m: float = 0.0

    def __post_init__(self) -> None:
        _check(self.crop_width is None or self.crop_width >= 1, "data.augment.crop_width", "must be >= 1 or null")
        _check(self.input_noise_m >= 0, "data.augment.input_noise_m", "must be >= 0")


@dataclass
class SimulateConfig:
    """Simulated data set written to ``data.root`` when that folder is missing (``flashsr simulate``): ``sequences``
    street scenes (one drive each, so the split is by scene) of ``frames`` scans each, from the ``sensor``;
    ``preset: legacy`` is the flashsr 0.1 simulator (``flashsr simulate --preset legacy``, which made the data of
    the shipped weights), ``default`` the current one (denser scans and scenes, the KITTI ego body)."""

    sensor: str = "hdl64e-kitti"
    sequences: int = 10
    frames: int = 12
    seed: int = 0
    preset: Literal["default", "legacy"] = "default"

    def __post_init__(self) -> None:
        _check(self.sequences >= 1, "data.simulate.sequences", "must be >= 1")
        _check(self.frames >= 1, "data.simulate.frames", "must be >= 1")


@dataclass
class DataConfig:
    """Where the frames come from and how they become training pairs.

    Give ``root`` (split by drive/sequence with ``split`` fractions and ``split_seed``; the lists are written to
    ``<out_dir>/split/``) or both ``train_list`` and ``val_list`` (``flashsr split`` output; ``root`` then
    overrides the lists' root). ``sensor`` is a built-in name, a sensor YAML path or a mapping. ``range_window``
    (metres) empties pixels outside it in inputs and targets (FLASH: 2-80 m); null keeps everything.
    ``val_frames`` caps the validation set (its first frames). ``batch_size`` is per process. ``cache``: ``memory``
    (or ``true``) keeps every frame in memory after its first read (small data sets; needs ``workers: 0``, whose
    process lives on); ``disk`` projects every frame once into a memory-mapped stack in ``cache_dir`` (default
    ``$FLASHSR_CACHE`` or ``~/.cache/flashsr``) that workers and later runs share (thousands of frames).
    ``encoding``: the network space of the ranges, ``log`` = ``log1p(r/80)`` (TULIP/FLASH) or ``linear`` = ``r/100``
    (LiDAR-SR); stored in the checkpoint, so inference encodes the same way.
    """

    root: str | None = None
    train_list: str | None = None
    val_list: str | None = None
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    split_seed: int = 0
    sensor: str | dict[str, Any] = "kitti-tulip"
    factor: int = 4
    range_window: tuple[float, float] | None = (2.0, 80.0)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    batch_size: int = 8
    workers: int = 2
    val_frames: int | None = None
    cache: bool | Literal["none", "memory", "disk"] = False
    cache_dir: str | None = None
    simulate: SimulateConfig | None = None
    encoding: Literal["log", "linear"] = "log"

    def __post_init__(self) -> None:
        lists = self.train_list is not None, self.val_list is not None
        _check(lists[0] == lists[1], "data.train_list", "give both train_list and val_list, or neither")
        _check(self.root is not None or all(lists), "data.root", "give data.root or data.train_list + data.val_list")
        _check(self.simulate is None or self.root is not None, "data.simulate", "needs data.root (where to write)")
        try:
            sensor = get_sensor(self.sensor)
        except (KeyError, ValueError, TypeError) as e:
            raise ConfigError(f"data.sensor: {e.args[0] if isinstance(e, KeyError) else e}") from None
        _check(self.factor >= 1 and sensor.beams % self.factor == 0, "data.factor",
               f"must be >= 1 and divide the {sensor.beams} beams of sensor {sensor.name!r}")
        _check(self.range_window is None or 0 <= self.range_window[0] < self.range_window[1],
               "data.range_window", f"need 0 <= min < max, got {self.range_window}")
        _check(self.batch_size >= 1, "data.batch_size", "must be >= 1")
        _check(self.workers >= 0, "data.workers", "must be >= 0")
        _check(not (self.cache in (True, "memory") and self.workers), "data.cache",
               "memory needs data.workers=0 (worker processes are restarted every epoch and would lose their "
               "cache); use data.cache=disk with workers")
        _check(self.val_frames is None or self.val_frames >= 1, "data.val_frames", "must be >= 1 or null")


@dataclass
class OptimConfig:
    """AdamW; ``weight_decay`` applies to weights of dimension >= 2 only (not biases, norms or scalars)."""

    lr: float = 5e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.01
    eps: float = 1e-8

    def __post_init__(self) -> None:
        _check(self.lr > 0, "optim.lr", "must be > 0")
        _check(all(0 <= b < 1 for b in self.betas), "optim.betas", "each must be in [0, 1)")
        _check(self.weight_decay >= 0, "optim.weight_decay", "must be >= 0")


@dataclass
class ScheduleConfig:
    """Learning rate per step (fractional epochs); see :mod:`flashsr.train.schedule`. Epochs may be fractional."""

    name: Literal["tulip", "flash_paper", "constant"] = "tulip"
    warmup_epochs: float = 60.0
    min_lr: float = 0.0
    restart_epochs: float = 600.0
    restart_decay: float = 0.7

    def __post_init__(self) -> None:
        _check(self.warmup_epochs >= 0, "schedule.warmup_epochs", "must be >= 0")
        _check(self.min_lr >= 0, "schedule.min_lr", "must be >= 0")
        _check(self.restart_epochs > 0, "schedule.restart_epochs", "must be > 0")
        _check(0 < self.restart_decay <= 1, "schedule.restart_decay", "must be in (0, 1]")


@dataclass
class TrainConfig:
    """The run: length, precision, loss, validation and checkpoint policy.

    ``epochs`` sets the schedule; ``max_steps`` (optional) stops earlier. ``amp`` autocasts to bf16 (CUDA, and
    CPUs, where it uses the AMX / AVX-512 bf16 units) or fp16 (CUDA only, with a GradScaler; float32 with a
    warning on CPU); FLASH's frequency branch stays float32 either way. ``loss``: ``l1_log`` is L1 on
    ``log1p(r/80)`` (TULIP/FLASH; needs ``data.encoding: log``), ``l1_m`` L1 in metres (with ``data.encoding:
    linear`` LiDAR-SR's L1 on ``r/100``, times 100); ``mask_empty`` averages over non-empty target pixels
    only. ``grad_clip``: max global grad norm (null: none). ``val_every``: validate every N epochs (and after the
    last; 0: never). ``val_baseline``: a parameter-free model (e.g. ``bicubic``) validated once at the start, for
    reference. ``keep_last_n``: per-epoch weight files kept besides ``last`` and ``best``.
    """

    out_dir: str = "runs/train"
    epochs: int = 600
    max_steps: int | None = None
    seed: int = 0
    device: str = "auto"
    amp: Literal["none", "bf16", "fp16"] = "none"
    compile: bool = False
    grad_clip: float | None = None
    loss: Literal["l1_log", "l1_m"] = "l1_log"
    mask_empty: bool = False
    val_every: int = 1
    val_baseline: str | None = None
    keep_last_n: int = 0
    log_every: int = 10
    tensorboard: bool = True

    def __post_init__(self) -> None:
        _check(self.epochs >= 1, "train.epochs", "must be >= 1")
        _check(self.max_steps is None or self.max_steps >= 1, "train.max_steps", "must be >= 1 or null")
        _check(self.grad_clip is None or self.grad_clip > 0, "train.grad_clip", "must be > 0 or null")
        _check(self.val_every >= 0, "train.val_every", "must be >= 0")
        _check(self.keep_last_n >= 0, "train.keep_last_n", "must be >= 0")
        _check(self.log_every >= 1, "train.log_every", "must be >= 1")
        _check(bool(re.fullmatch(r"auto|cpu|cuda(:\d+)?", str(self.device))), "train.device",
               f"must be auto, cpu, cuda or cuda:N, got {self.device!r}")


@dataclass
class Config:
    """A whole training run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        s = self.schedule
        _check(s.name != "tulip" or s.warmup_epochs < self.train.epochs, "schedule.warmup_epochs",
               f"the tulip schedule needs warmup_epochs < train.epochs ({self.train.epochs})")
        _check(self.train.loss != "l1_log" or self.data.encoding == "log", "train.loss",
               "l1_log is L1 on log1p(r/80); with data.encoding=linear use l1_m (LiDAR-SR's L1 on r/100, x100)")
        kw = self.model.kwargs
        if kw.get("residual") is not None:  # the residual base converts network space <-> metres itself
            _check(kw.setdefault("encoding", self.data.encoding) == self.data.encoding, "model.kwargs.encoding",
                   f"must equal data.encoding ({self.data.encoding!r}) for a residual model")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """``value`` checked against type hint ``tp`` (and converted: int -> float, list -> tuple, dict -> dataclass)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, option, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        _check(value in args, key, f"expected one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        _check(isinstance(value, dict), key, f"expected a mapping, got {value!r}")
        return _build(tp, value, key + ".")
    if origin is tuple:
        _check(isinstance(value, (list, tuple)) and len(value) == len(args), key,
               f"expected a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        _check(isinstance(value, dict), key, f"expected a mapping, got {value!r}")
        return dict(value)
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 5e-3 (no dot) as a string
            with contextlib.suppress(ValueError):
                value = float(value)
        _check(isinstance(value, (int, float)) and not isinstance(value, bool), key,
               f"expected a number, got {value!r}")
        return float(value)
    _check(isinstance(value, tp) and not (tp is int and isinstance(value, bool)), key,
           f"expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")
    return value


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f"; allowed: {', '.join(names)}"
            raise ConfigError(f"unknown key {prefix + str(key)!r}{hint}")
    return cls(**{k: _coerce(v, hints[k], prefix + k) for k, v in data.items()})


def _set_dotted(data: dict[str, Any], override: str) -> None:
    key, sep, text = override.partition("=")
    if not sep or not key:
        raise ConfigError(f"override {override!r} is not of the form key=value (e.g. train.epochs=3)")
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {override!r}: value is not valid YAML ({e})") from None
    *parents, leaf = key.split(".")
    node = data
    for i, part in enumerate(parents):
        if node.get(part) is None:
            node[part] = {}
        node = node[part]
        if not isinstance(node, dict):
            raise ConfigError(f"override {override!r}: {'.'.join(parents[:i + 1])} is not a section")
    node[leaf] = value


def config_from_dict(data: dict[str, Any], overrides: list[str] = ()) -> Config:
    """A validated :class:`Config` from plain data plus dotted overrides."""
    data = yaml.safe_load(yaml.safe_dump(data))  # deep copy; the caller's dict is left alone
    for override in overrides:
        _set_dotted(data, override)
    try:
        return _build(Config, data)
    except TypeError as e:  # a dataclass constructor refusing something _coerce let through
        raise ConfigError(str(e)) from None


#: The training configs shipped inside the package (``flashsr train --config NAME`` finds them by name).
PACKAGED_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def packaged_configs() -> list[str]:
    """Names of the shipped configs (``flash_tiny_sim``, ...)."""
    return sorted(p.stem for p in PACKAGED_CONFIGS.glob("*.yaml"))


def resolve_config(spec: "str | Path") -> Path:
    """A config file: ``spec`` itself when it is a file, else the shipped config of that name (``.yaml``
    optional); ``ConfigError`` listing the shipped names otherwise."""
    path = Path(spec)
    if path.is_file():
        return path
    packaged = PACKAGED_CONFIGS / (path.name if path.suffix == ".yaml" else f"{path.name}.yaml")
    if len(path.parts) == 1 and packaged.is_file():
        return packaged
    raise ConfigError(f"{spec}: no such config file, and not a shipped config ({', '.join(packaged_configs())})")


def load_config(path: "str | Path", overrides: list[str] = ()) -> Config:
    """Read ``path`` (a YAML file or a shipped config's name, :func:`resolve_config`; ``yaml.safe_load``), apply
    ``overrides`` (``"a.b=value"``) and validate."""
    path = resolve_config(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file; give a YAML config or a shipped config's name") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config must be a mapping of sections, got {type(data).__name__}")
    try:
        return config_from_dict(data, overrides)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain data (lists, not tuples) for ``config.yaml`` and comparisons; :func:`config_from_dict` inverts it."""
    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def dump_config(cfg: Config) -> str:
    """The resolved config as YAML text (what the run writes as ``config.yaml``)."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)
