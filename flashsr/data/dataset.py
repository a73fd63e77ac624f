"""Frames as range images, and the torch Dataset of (low-res, high-res) training pairs in network space."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from flashsr.io import ScanFileError, read_range_image, read_scan, scan_suffix
from flashsr.projection import check_encoding, check_sensor_fit, clip_range, downsample, project, to_network
from flashsr.sensors import Sensor


def load_range_image(path: "str | Path", sensor: Sensor, *, columns: int | None = None,
                     check_fov: bool = False, notes: list[str] | None = None) -> np.ndarray:
    """A frame as an ``(H, W)`` float32 range image in metres for ``sensor``.

    Scan files are projected with :func:`flashsr.projection.project`; a ``.npy`` range image (from
    ``flashsr prepare`` or a destaggered Ouster image) is read as is and must match the sensor's shape.
    ``check_fov``: refuse a scan of another sensor (:func:`flashsr.projection.check_sensor_fit`). ``notes``: as
    in :func:`flashsr.io.read_scan` (points dropped are noted there instead of warned).
    """
    path = Path(path)
    if scan_suffix(path) == ".npy":
        arr = np.load(path, mmap_mode="r", allow_pickle=False) if path.is_file() else None
        if arr is not None and arr.ndim == 2 and arr.shape == (sensor.beams, sensor.width):
            return read_range_image(path)
        if arr is not None and arr.ndim == 3 and arr.shape[:2] == (sensor.beams, sensor.width):
            return np.ascontiguousarray(read_range_image(path)[..., 0])
        if arr is not None and (arr.ndim == 2 and arr.shape[1] > 16 or arr.ndim == 3):
            raise ScanFileError(path, f"range image of shape {arr.shape} does not match sensor {sensor.name!r} "
                                      f"({sensor.beams}, {sensor.width})")
    points = read_scan(path, columns=columns, notes=notes)
    if check_fov:
        check_sensor_fit(points, sensor, path)
    return project(points, sensor).range


def default_cache_dir() -> Path:
    """``$FLASHSR_CACHE``, else ``$XDG_CACHE_HOME/flashsr`` (``~/.cache/flashsr``): where frame stacks live."""
    if os.environ.get("FLASHSR_CACHE"):
        return Path(os.environ["FLASHSR_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "flashsr"


def _stack_key(files: Sequence[Path], sensor: Sensor, columns: int | None) -> str:
    """Hash of what a frame stack depends on: each file's resolved path, size and mtime, the sensor, columns."""
    h = hashlib.sha256(json.dumps([sensor.to_dict(), columns]).encode())
    for f in files:
        st = f.stat()
        h.update(f"{f.resolve()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]


def frame_stack(files: Sequence["str | Path"], sensor: Sensor, *, columns: int | None = None,
                cache_dir: "str | Path | None" = None) -> np.ndarray:
    """All ``files`` as one read-only memory-mapped ``(N, H, W)`` float32 stack of range images in metres.

    Projected once (:func:`load_range_image`, with a progress bar) into ``cache_dir`` (default
    :func:`default_cache_dir`) as ``frames-<key>.npy``, where the key hashes each file's path, size and mtime,
    the sensor and ``columns``: a changed file or sensor makes a new stack, never a stale one. The file is written
    under a temporary name and renamed when complete, so an interrupted preparation leaves no stack behind.
    Every process (data-loader workers, DDP ranks) maps the same file: the OS page cache shares it.
    """
    files = [Path(f) for f in files]
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache_dir / f"frames-{_stack_key(files, sensor, columns)}.npy"
    if not path.is_file():
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            stack = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32,
                                              shape=(len(files), sensor.beams, sensor.width))
            for i, f in enumerate(tqdm(files, desc=f"cache range images ({sensor.name})", unit="frame",
                                       mininterval=2.0)):
                stack[i] = load_range_image(f, sensor, columns=columns)
            stack.flush()
            del stack
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return np.load(path, mmap_mode="r")


@dataclass
class Augment:
    """Training augmentations: geometric ones on the full-resolution image (before beam down-sampling), noise on
    the network input only.

    Attributes:
        roll: roll the image by a random number of columns (a rotation of the sensor about z).
        flip: mirror the azimuth axis with probability 0.5.
        crop_width: keep a random window of this many columns (None: full width).
        input_noise_m: std in metres of Gaussian noise added to the measured (non-empty) pixels of the low-res
            input, the target staying clean (LiDAR-SR trains with 0.03 m, SPEC 3.3); a noisy range that leaves
            ``(0, inf)`` is clamped to 1 mm so that a measured pixel never turns empty. 0: off.
    """

    roll: bool = True
    flip: bool = True
    crop_width: int | None = None
    input_noise_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.input_noise_m >= 0:
            raise ValueError(f"input_noise_m must be >= 0, got {self.input_noise_m}")

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.roll:
            image = np.roll(image, int(rng.integers(image.shape[-1])), axis=-1)
        if self.flip and rng.random() < 0.5:
            image = image[..., ::-1]
        if self.crop_width is not None and self.crop_width < image.shape[-1]:
            start = int(rng.integers(image.shape[-1] - self.crop_width + 1))
            image = image[..., start:start + self.crop_width]
        return np.ascontiguousarray(image)

    def noise(self, low_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``low_m`` (metres, any shape) with ``input_noise_m`` Gaussian noise on its non-empty pixels (``low_m``
        itself, no draw, when the noise is off)."""
        if not self.input_noise_m:
            return low_m
        noisy = low_m + rng.normal(0.0, self.input_noise_m, low_m.shape).astype(np.float32)
        return np.where(low_m > 0, np.maximum(noisy, np.float32(1e-3)), low_m)


class RangePairDataset(Dataset):
    """(low-res, high-res) range-image pairs in network space, one per frame.

    Item ``i`` is ``(low, high)``: ``high`` is ``(1, H, W)`` float32 network-space ranges of frame ``i``
    (``encoding``, :func:`flashsr.projection.to_network`: ``log1p(r / 80)`` by default; pixels outside
    ``range_window`` metres set to 0, empty, unless ``window_target=False``), ``low`` is ``(1, H / factor, W)``
    rows ``offset::factor`` of it, always windowed (plus noise on its measured pixels with
    ``augment.input_noise_m``). ``window_target=False`` is the evaluation protocol's ground truth (validation):
    the model sees what it sees in training, the target is the scan as measured. With ``augment``, each item draws
    its augmentation from a generator seeded by ``(seed, epoch, i)``, so a run is reproducible and resumable
    (call :meth:`set_epoch`). ``cache``: ``False``/``"none"`` projects every frame on every read; ``True``/
    ``"memory"`` keeps each frame's windowed image in memory after its first read (use with ``num_workers=0``,
    since worker processes do not share it); ``"disk"`` projects all frames once into a memory-mapped stack
    (:func:`frame_stack`, in ``cache_dir``) that every worker and later run shares. Augmentation runs per item on
    a copy in every mode.
    """

    def __init__(self, files: Sequence["str | Path"], sensor: Sensor, *, factor: int = 4, offset: int = 0,
                 augment: Augment | None = None, range_window: tuple[float, float] | None = None,
                 seed: int = 0, columns: int | None = None, cache: "bool | str" = False, encoding: str = "log",
                 cache_dir: "str | Path | None" = None, window_target: bool = True):
        if not files:
            raise ValueError("RangePairDataset needs at least one file")
        if sensor.beams % factor:
            raise ValueError(f"sensor {sensor.name!r} has {sensor.beams} beams, not divisible by factor {factor}")
        self.files = [Path(f) for f in files]
        self.sensor, self.factor, self.offset = sensor, factor, offset
        self.augment, self.range_window, self.seed, self.columns = augment, range_window, seed, columns
        self.window_target = window_target
        self.encoding = check_encoding(encoding)
        self.epoch = 0
        mode = {False: "none", True: "memory"}.get(cache, cache)
        if mode not in ("none", "memory", "disk"):
            raise ValueError(f"cache must be none, memory or disk, got {cache!r}")
        self._cache: dict[int, np.ndarray] | None = {} if mode == "memory" else None
        self._stack = frame_stack(self.files, sensor, columns=columns, cache_dir=cache_dir) if mode == "disk" \
            else None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.files)

    def measured_image(self, i: int) -> np.ndarray:
        """Frame ``i`` in metres, ``(H, W)``, as measured: neither windowed nor augmented."""
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        if self._stack is not None:
            image = np.array(self._stack[i])  # a private copy out of the shared map
        else:
            image = load_range_image(self.files[i], self.sensor, columns=self.columns)
        if self._cache is not None:
            self._cache[i] = image
        return image

    def _window(self, image: np.ndarray) -> np.ndarray:
        return image if self.range_window is None else clip_range(image, *self.range_window)

    def range_image(self, i: int) -> np.ndarray:
        """Frame ``i`` in metres, ``(H, W)``, windowed but not augmented."""
        return self._window(self.measured_image(i))

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        image = self.measured_image(i)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            image = self.augment(image, rng)
            low_m = self.augment.noise(self._window(downsample(image, self.factor, self.offset)), rng)
        else:
            low_m = self._window(downsample(image, self.factor, self.offset))
        high = self._window(image) if self.window_target else image
        return (torch.from_numpy(to_network(low_m, self.encoding))[None],
                torch.from_numpy(to_network(np.ascontiguousarray(high), self.encoding))[None])
