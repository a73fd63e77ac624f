"""Inference: up-sample range images and point clouds with any flashsr model (``Upsampler``).

Data path (DESIGN "one data path"): low-res points --project(sensor.low_res(factor))--> ``(h, W)`` metres
--to_network (log1p(r/80); r/100 for a model trained with the linear encoding)--> model --from_network-->
``(H, W)`` metres --keep 2-80 m, copy measured rows back--> unproject.

Decisions:

- **Measured data is never altered.** The output image holds the input rows ``offset::factor`` bit-exactly; the
  output point cloud is *every* input point, in input order, bit-exactly (also points that lost their pixel to
  another point, or that fall outside the low-res field of view), followed by the points unprojected from the
  predicted rows only. Predicted pixels outside the valid range are dropped: ``valid_range`` when set, else the
  model's training window (2-80 m for the shipped models and official checkpoints, FLASH/TULIP), else the
  target sensor's own ``min_range``-``max_range`` (:meth:`Upsampler.output_range`).
- **Every predicted point has a confidence** (:mod:`flashsr.confidence`: the calibrated probability that it lies
  within 0.5 m of a real return), the last column of every output cloud (1 for measured points).
- **Output policy** ``keep``: ``"confident"`` (default) emits the predicted points with confidence >=
  :data:`KEEP_CONFIDENT` on which the model and the strongest interpolation agree
  (:func:`flashsr.confidence.departs_from`) and, where the model has a ground margin (``ground_margin_m``; the
  shipped KITTI models have none), only those on the smoothest brackets (:data:`flashsr.confidence.SMOOTH`) or
  near the ground (:func:`flashsr.confidence.near_ground`), and, where the model has ``ground_brackets`` on
  (``tulip_tiny``, ``tulip_tiny_os1-128``), also the agreeing points of ground brackets whatever their confidence
  (:func:`flashsr.confidence.ground_brackets`): the policy chosen by the downstream odometry
  benchmark (``benchmarks/bench_downstream.py``, ``benchmarks/README.md`` "Downstream": points that depart from
  the interpolation made KISS-ICP worse even where they were more often right, and confident points off the
  ground and the smoothest surfaces made simulated drives drift); a number emits the points with
  confidence >= it, departing or not; ``"all"`` emits every prediction. Where the model has a point screen
  (``screen``, :mod:`flashsr.screen`; the shipped VLP-16 and OS1-64 models), ``"confident"`` last drops the kept
  points that the screen rates likely off the surface by more than 0.1 m. Except with ``"all"``, predicted rows
  outside the input's measured rows (past the sensor's measured vertical field of view) are never emitted.
  Evaluation scores the raw prediction.
- **Placement** (``placement``, :data:`PLACEMENTS`): where a predicted pixel's point goes. ``"grid"`` puts it on
  its pixel's direction, the sensor's inverse projection: for the TULIP convention (SPEC 2.1, the HDL-64E and
  Velodyne sensors) a column's bin *edge*, half a column (1.5 on a quarter of the turn) beside the measured
  points of that column. ``"measured"`` keeps its range and elevation and puts it at the azimuth of its
  bracket's measured points (:func:`bracket_azimuths`), where the sensor fired. A robot's odometry reads that
  offset as a rotation of the predicted points against the measured ones: on the real KITTI frames ``"measured"``
  cut KISS-ICP's RPE by 11 % (``benchmarks/README.md``, "Downstream"). Default (None): ``"grid"`` with
  ``keep="all"`` (every prediction exactly as the model's image gives it, the output before the policy
  existed), ``"measured"`` with every other policy.
- Predicted points carry the input's extra columns (intensity, ...) as 0; with ``with_std`` one more column holds
  the MC-dropout std in metres (0 for measured points), before the confidence.
- ``drop_beams=K`` simulates a low-res sensor from a high-res scan: only points whose high-res row
  (:func:`flashsr.projection.point_rows`) is in ``offset::K`` are kept, and they are the "input" above, so the
  output can be scored against the original scan. ``K`` must equal the model's factor.
- MC dropout (``mc_samples=N``) follows LiDAR-SR: per-pixel mean/std over N passes in metres, a predicted pixel
  with ``std > max_rel_std * mean`` is emptied. The model needs a dropout layer with ``p > 0`` (build it with
  ``dropout=0.1``, say); otherwise :func:`flashsr.models.mc_dropout.mc_predict` raises.
- ``amp`` runs the model under autocast: float16 on CUDA, bfloat16 on CPU; outputs are cast back to float32.
- :meth:`Upsampler.compile` runs the network through ``torch.compile`` (inductor: a C++ compiler on the CPU).
  Each new input shape compiles once (tens of seconds on a 2-core CPU), then frames run faster (measured in
  ``benchmarks/README.md``, "Speed of the whole path"); worth it for a stream or a folder, not for one scan. If
  compiling fails (no compiler), a warning says why and the model runs eagerly. MC dropout always runs eagerly.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from torch import nn

from flashsr.confidence import (BEYOND, DEFAULT_TABLE, GROUND_MARGIN_M, SMOOTH, ConfidenceTable, bracket_kind,
                                departs_from, ground_brackets, near_ground, on_brackets)
from flashsr.errors import UsageError, first_line
from flashsr.io import ScanFileError
from flashsr.models import create_model, is_learned, list_models, load_model, read_meta
from flashsr.models.interpolate import BASELINES
from flashsr.models.mc_dropout import mc_filter, mc_predict
from flashsr.models.pretrained import WEIGHTS_DIR, shipped_models, weights_path
from flashsr.projection import (RangeImage, check_encoding, check_sensor_fit, clip_range, from_network,
                                point_rows, project, to_network, unproject)
from flashsr.screen import PointScreen
from flashsr.sensors import DEFAULT_SENSOR, Sensor, check_factor_offset, get_sensor, sensor_from_dict
from flashsr.sources.driver_fields import DenseCloud, dense_fields
from flashsr.surface import edge_pixels

#: Keys that only an official FLASH state dict has (TULIP's has neither).
_FLASH_KEYS = ("freq_weight", "skip_connections.", "encoder_layers.")


def official_family(keys: Iterable[str]) -> str:
    """``"flash"`` or ``"tulip"`` from the key names of an official state dict (SPEC 3, shared/reference)."""
    return "flash" if any(k in key for key in keys for k in _FLASH_KEYS) else "tulip"


class CheckpointError(UsageError, ValueError):
    """A file given as a model that is not a loadable checkpoint (the message names the file and the reason)."""


class SensorMismatch(UsageError, ValueError):
    """A checkpoint asked to up-sample for a sensor other than the one it was trained for."""


def check_range(valid_range: tuple[float, float]) -> tuple[float, float]:
    """``(min, max)`` metres of emitted predictions, checked: ``0 <= min < max`` (``ValueError`` otherwise)."""
    lo, hi = (float(v) for v in valid_range)
    if not 0.0 <= lo < hi:
        raise ValueError(f"the valid range needs 0 <= MIN < MAX metres, got {lo:g} {hi:g}")
    return lo, hi


#: Nearest emitted prediction, metres, on a sensor that states no minimum range: nearer "returns" of an
#: interpolation are overshoots between a return and an empty pixel, not surfaces.
MIN_RANGE_M = 0.5

#: Share of a scan's points off the low-res rows above which it is taken for a full-resolution scan.
MAX_OFF_ROWS = 0.5


def check_scan(points: np.ndarray, sensor: Sensor, factor: int, offset: int, drop_beams: int | None,
               where: "str | Path", rows: np.ndarray | None = None) -> None:
    """Refuse (:class:`~flashsr.io.ScanFileError` naming ``where``) a scan that does not fit the run: another
    sensor's (:func:`~flashsr.projection.check_sensor_fit`: the high-res ``sensor`` with ``drop_beams``, else its
    low-res rows), or, without ``drop_beams``, a full-resolution scan of ``sensor`` (over :data:`MAX_OFF_ROWS` of
    its points on the rows the model predicts: up-sampling it would add points where lasers measured).
    :meth:`Upsampler.upsample_batch`, ``flashsr upsample`` and ``flashsr stream`` all check this way.

    ``rows``: the points' rows on the scan's own sensor (:func:`low_res_input`); a scan that comes with them says
    which lasers measured it, so the full-resolution test is not guessed from elevations: it fails when rows
    reach past the scan sensor's beams."""
    check_sensor_fit(points, sensor if drop_beams else sensor.low_res(factor, offset), where)
    if drop_beams or not len(points):
        return
    if rows is not None:
        beams = sensor.beams // factor
        if int(np.max(rows)) >= beams:
            raise ScanFileError(where, f"its rows reach {int(np.max(rows))} but the model's input sensor has "
                                       f"{beams}: a full-resolution {sensor.name} scan? pass drop_beams={factor} "
                                       f"(--drop-beams {factor}) to up-sample its rows {offset}::{factor}")
        return
    point_row = point_rows(points, sensor)
    off = float(np.mean((point_row >= 0) & (point_row % factor != offset)))
    if off > MAX_OFF_ROWS:
        raise ScanFileError(where, f"{off:.0%} of its points lie on rows the model predicts: a full-resolution "
                                   f"{sensor.name} scan? pass drop_beams={factor} (--drop-beams {factor}) to "
                                   f"up-sample its rows {offset}::{factor}")


#: Vertical field of view a checkpoint tolerates between its training sensor and the one it is applied to, deg.
FOV_TOLERANCE_DEG = 1.0


def check_trained_sensor(trained: Sensor, given: Sensor, model: str) -> None:
    """Refuse (:class:`SensorMismatch`) a sensor whose beam count or vertical field of view (beyond
    :data:`FOV_TOLERANCE_DEG` at either end) differs from the one the model was trained for: the model would
    predict rows of a geometry it never saw. Same geometry, other calibration (``kitti-tulip`` vs
    ``hdl64e-kitti``) passes."""
    a, b = trained.row_elevations_deg(), given.row_elevations_deg()
    if trained.beams != given.beams or max(abs(a.min() - b.min()), abs(a.max() - b.max())) > FOV_TOLERANCE_DEG:
        raise SensorMismatch(f"{model} was trained for sensor {trained.name} ({trained.beams} beams, "
                             f"{a.min():+.1f}..{a.max():+.1f} deg), not {given.name} ({given.beams} beams, "
                             f"{b.min():+.1f}..{b.max():+.1f} deg); up-sample scans of its own sensor, or train a "
                             f"model for {given.name}")


def shipped_for(sensor: Sensor) -> list[str]:
    """Shipped models trained for ``sensor``'s geometry (same beam count and vertical field of view within
    :data:`FOV_TOLERANCE_DEG`): what to suggest when a model does not fit a scan."""
    fits = []
    for name in shipped_models():
        try:
            check_trained_sensor(sensor_from_dict(read_meta(weights_path(name))["sensor"]), sensor, name)
        except ValueError:
            continue
        fits.append(name)
    return fits


def target_sensor(upsampler: "Upsampler", source: Sensor, drop_beams: int | None = None,
                  model: str = "the model") -> Sensor:
    """The layout a scan of a sensor that says what it is (a capture, driver packets, a live stream) is up-sampled
    onto: the source's own with ``drop_beams`` (it is the high-res sensor), else the source made ``factor`` times
    denser (:meth:`~flashsr.sensors.Sensor.high_res`: its rows are exactly the source's). A learned model trained
    for another geometry is refused (:class:`SensorMismatch`), naming the shipped models that fit."""
    target = source if drop_beams else source.high_res(upsampler.factor, upsampler.offset)
    if is_learned(upsampler.model):
        try:
            check_trained_sensor(upsampler.sensor, target, model)
        except SensorMismatch as e:
            hint = [f"shipped for it: {', '.join(fits)}"] if (fits := shipped_for(target)) else []
            if not drop_beams and (fits := shipped_for(source)):
                hint.append(f"{source.name} is the high-res sensor of {', '.join(fits)}: add --drop-beams "
                            f"{upsampler.factor} to up-sample its rows 0::{upsampler.factor}")
            raise SensorMismatch(str(e) + "".join(f"; {h}" for h in hint)) from None
    return target


def model_for(source: Sensor, factor: int = 4, drop_beams: int | None = None) -> str:
    """The shipped model trained for ``source`` made ``factor`` times denser (with ``drop_beams``: for
    ``source`` itself, thinned to every ``drop_beams``-th row), else ``bilinear_skip`` (the strongest
    interpolation, which fits every sensor): the default model of sensor streams."""
    return next(iter(shipped_for(source if drop_beams else source.high_res(factor))), BASELINES[0])


def model_upscale(model: nn.Module, default: int = 4) -> int:
    """Vertical factor of a registry model (``model.upscale`` or ``model.config.upscale``)."""
    upscale = getattr(model, "upscale", None) or getattr(getattr(model, "config", None), "upscale", None)
    return int(upscale or default)


#: The default output policy's confidence threshold (module docstring), chosen with
#: ``benchmarks/bench_downstream.py``.
KEEP_CONFIDENT = 0.7
#: Where predicted points go (module docstring, :func:`merge_points`).
PLACEMENTS = ("grid", "measured")


def keep_threshold(keep: "str | float") -> float | None:
    """The confidence threshold of an output policy (``"all"``: None, ``"confident"``: :data:`KEEP_CONFIDENT`, a
    number in [0, 1]: itself); ``ValueError`` for anything else."""
    if keep == "all":
        return None
    if keep == "confident":
        return KEEP_CONFIDENT
    try:
        value = float(keep)
    except (TypeError, ValueError):
        value = float("nan")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"keep must be 'confident', 'all' or a confidence threshold in [0, 1], got {keep!r}")
    return value


@dataclass
class Prediction:
    """Result of :meth:`Upsampler.predict`.

    Attributes:
        range: ``(B, H, W)`` float32 metres; measured rows are the input, predicted pixels are 0 (not emitted:
            empty, outside ``valid_range`` or dropped by the output policy) or in ``valid_range``.
        confidence: ``(B, H, W)`` float32 in [0, 1] (:mod:`flashsr.confidence`): 1 on measured rows, 0 where
            ``range`` is 0.
        std: ``(B, H, W)`` float32 MC-dropout std in metres (0 on measured rows), or None without MC dropout.
    """

    range: np.ndarray
    confidence: np.ndarray
    std: np.ndarray | None = None


class Upsampler:
    """A model plus everything needed to apply it to range images and point clouds.

    Args:
        model: maps ``(B, 1, h, W)`` network-space images to ``(B, 1, factor*h, W)``.
        sensor: default high-res sensor (name, YAML path, dict or :class:`Sensor`).
        factor: vertical factor (default: read from the model, else 4).
        offset: low-res rows are high-res rows ``offset::factor`` (TULIP: 0); every model's prediction is moved
            onto those rows (:func:`on_rows`), so any model and interpolation works with any offset.
        device: torch device (``"cpu"``, ``"cuda"``, ``"cuda:1"``).
        amp: autocast the model (float16 on CUDA, bfloat16 on CPU).
        valid_range: predicted ranges outside ``[min, max]`` metres are dropped; None: :meth:`output_range`.
        input_window: when set, input pixels outside ``[min, max]`` metres are zeroed *before the model* (official
            FLASH training did this); the measured rows copied to the output stay unfiltered.
        encoding: the model's network space (:func:`flashsr.projection.to_network`): ``"log"`` (TULIP/FLASH and
            every checkpoint that does not say otherwise) or ``"linear"`` (``r/100``, LiDAR-SR's recipe).
        edge_filter: when set, predicted pixels between two measured rows whose relative range jump
            (:func:`flashsr.surface.bracket_jump`) exceeds it are dropped (the floating-point remedy; its measured
            effect is in ``benchmarks/README.md``). None: off.
        keep: the output policy (module docstring): ``"confident"``, ``"all"`` or a confidence threshold.
        confidence: the model's confidence table (shipped models: their own, from the catalogue).
        ground_margin_m: the ``"confident"`` policy's ground band (module docstring,
            :func:`flashsr.confidence.near_ground`): off the smoothest brackets only points less than this above
            the scan's ground level are emitted; None: no such bound. Shipped models: the catalogue's
            ``ground_margin_m`` where it gives one (None for the KITTI models).
        ground_brackets: whether the ``"confident"`` policy also emits the agreeing points of ground brackets
            (:func:`flashsr.confidence.ground_brackets`), whatever their confidence. Shipped models: the
            catalogue's ``ground_brackets``.
        placement: where predicted points go, ``"grid"`` or ``"measured"`` (module docstring); None: the
            policy's (:meth:`placement_of`).
        screen: the ``"confident"`` policy's point screen (:class:`flashsr.screen.PointScreen`): of the points
            the policy keeps, it drops those it rates likely off the surface; None: no screen. Shipped models:
            the catalogue's ``screen`` where it gives one (the VLP-16 and OS1-64 models).
    """

    def __init__(self, model: nn.Module, *, sensor: "Sensor | str | dict" = DEFAULT_SENSOR,
                 factor: int | None = None, offset: int = 0, device: "str | torch.device" = "cpu",
                 amp: bool = False, valid_range: tuple[float, float] | None = None,
                 input_window: tuple[float, float] | None = None, encoding: str = "log",
                 edge_filter: float | None = None, keep: "str | float" = "confident",
                 confidence: ConfidenceTable = DEFAULT_TABLE,
                 ground_margin_m: float | None = GROUND_MARGIN_M, ground_brackets: bool = False,
                 placement: str | None = None, screen: PointScreen | None = None) -> None:
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        self.model = model.eval().to(self.device)
        self.sensor = get_sensor(sensor)
        self.factor = factor or model_upscale(model)
        self.offset, self.amp = offset, amp
        self.valid_range, self.input_window = valid_range, input_window
        self.keep, self.confidence, self.ground_margin_m = keep, confidence, ground_margin_m
        self.ground_brackets = bool(ground_brackets)
        self.placement = placement
        self.screen = screen
        self.encoding = check_encoding(encoding)
        self.edge_filter = edge_filter
        self._compiled: nn.Module | None = None
        self._interpolation: nn.Module | None = None
        check_factor_offset(self.factor, offset)

    @property
    def keep(self) -> "str | float":
        """The output policy (module docstring); checked whenever it is set (:func:`keep_threshold`)."""
        return self._keep

    @keep.setter
    def keep(self, value: "str | float") -> None:
        keep_threshold(value)
        self._keep = value

    @property
    def placement(self) -> str | None:
        """Where predicted points go: ``"grid"``, ``"measured"`` or None (the policy's: :meth:`placement_of`)."""
        return self._placement

    @placement.setter
    def placement(self, value: str | None) -> None:
        if value is not None and value not in PLACEMENTS:
            raise ValueError(f"placement must be one of {', '.join(PLACEMENTS)} or None, got {value!r}")
        self._placement = value

    def placement_of(self, keep: "str | float | None" = None) -> str:
        """The placement of predicted points under output policy ``keep`` (default: the Upsampler's): the set
        :attr:`placement`, else ``"grid"`` for ``"all"`` and ``"measured"`` for every other policy."""
        if self.placement is not None:
            return self.placement
        return "grid" if (self.keep if keep is None else keep) == "all" else "measured"

    @property
    def ground_margin_m(self) -> float | None:
        """The ``"confident"`` policy's ground band in metres, or None (see the class docstring)."""
        return self._ground_margin_m

    @ground_margin_m.setter
    def ground_margin_m(self, value: float | None) -> None:
        if value is not None and not (np.isfinite(value) and value >= 0):
            raise ValueError(f"ground_margin_m must be a finite number >= 0 or None, got {value!r}")
        self._ground_margin_m = None if value is None else float(value)

    @property
    def valid_range(self) -> tuple[float, float] | None:
        """``(min, max)`` metres of emitted predictions, or None (:meth:`output_range`); checked whenever it is
        set (:func:`check_range`)."""
        return self._valid_range

    @valid_range.setter
    def valid_range(self, value: tuple[float, float] | None) -> None:
        self._valid_range = None if value is None else check_range(value)

    @property
    def edge_filter(self) -> float | None:
        """The edge remedy's relative-jump threshold (None: off); checked whenever it is set."""
        return self._edge_filter

    @edge_filter.setter
    def edge_filter(self, value: float | None) -> None:
        if value is not None and not value > 0:
            raise ValueError(f"edge_filter must be a positive relative jump (e.g. 0.5), got {value}")
        self._edge_filter = value

    def compile(self) -> "Upsampler":
        """Run the network through ``torch.compile`` from now on (see the module docstring); returns self."""
        self._compiled = torch.compile(self.model, dynamic=False)
        return self

    def _network(self, x: torch.Tensor) -> torch.Tensor:
        if self._compiled is None:
            return self.model(x)
        try:
            return self._compiled(x)
        except Exception as e:  # noqa: BLE001 - inductor's errors have no common base; eager gives any real error
            warnings.warn(f"torch.compile failed, running the model eagerly: {first_line(e)}")
            self._compiled = None
            return self.model(x)

    # --- construction ------------------------------------------------------------------------------------------

    @classmethod
    def from_name(cls, name: str, *, device: "str | torch.device" = "cpu", amp: bool = False,
                  sensor: "Sensor | str | dict" = DEFAULT_SENSOR, random_weights: bool = False,
                  **overrides) -> "Upsampler":
        """A registry model (``"bicubic"``, ``"flash_tiny"``, ...) built with ``overrides``.

        A learned model built this way has random weights, which predict nonsense: that needs
        ``random_weights=True`` (tests, timing). Use :meth:`load` for the shipped weights of a name.
        """
        model = create_model(name, **overrides)
        if is_learned(model) and not random_weights:
            raise ValueError(f"{name!r} built by name has random weights; use Upsampler.load({name!r}) for the "
                             f"shipped weights or pass random_weights=True")
        return cls(model, sensor=sensor, device=device, amp=amp)

    @classmethod
    def from_checkpoint(cls, path: "str | Path", device: "str | torch.device" = "cpu", amp: bool = False, *,
                        family: str | None = None, sensor: "Sensor | str | dict | None" = None,
                        **overrides) -> "Upsampler":
        """Load a ``.safetensors`` checkpoint written by flashsr's training code, or an official TULIP/FLASH
        ``.pth``/``.pt`` (``family`` ``"tulip"``/``"flash"``, detected from the key names when None).

        A flashsr checkpoint carries its model config (residual base included), sensor, factor, range encoding
        (and training ``range_window``, used as ``input_window``); an official one is the KITTI setup:
        ``kitti-tulip`` sensor, factor 4, and for FLASH the 2-80 m input window of its training script.
        ``sensor`` overrides the stored sensor (same beams and vertical field of view, else
        :class:`SensorMismatch`: :func:`check_trained_sensor`); ``overrides`` go to ``load_official`` (e.g. ``dropout=0.1`` for
        MC dropout). A file that is neither raises :class:`CheckpointError` naming it and the reason.
        """
        path = Path(path)
        if path.suffix == ".safetensors":
            if overrides:
                raise TypeError(f"model overrides {sorted(overrides)} only apply to official .pth checkpoints")
            try:
                model, meta = load_model(path, device=str(device))
            except Exception as e:  # safetensors' SafetensorError, bad metadata, a state dict that does not fit
                reason = first_line(e, sentence=True)
                raise CheckpointError(f"{path}: not a readable flashsr checkpoint ({reason})") from None
            if "sensor" not in meta:
                raise CheckpointError(f"{path}: no 'sensor' in its metadata (the sensor the model was trained "
                                      "for); not a checkpoint written by flashsr train")
            try:
                trained = sensor_from_dict(meta["sensor"])
            except (TypeError, ValueError) as e:
                reason = first_line(e, sentence=True)
                raise CheckpointError(f"{path}: bad 'sensor' in its metadata ({reason})") from None
            window = meta.get("range_window")
            if sensor is not None:
                check_trained_sensor(trained, get_sensor(sensor), str(path))
            return cls(model, sensor=sensor or trained, factor=meta.get("factor"),
                       device=device, amp=amp, input_window=tuple(window) if window else None,
                       encoding=meta.get("encoding", "log"))
        from flashsr.models.official import load_official, read_checkpoint

        try:
            checkpoint = read_checkpoint(path)
        except Exception as e:  # torch.load raises many types: unpickling refused, not a zip, truncated, ...
            raise CheckpointError(f"{path}: not a safetensors file and not an official checkpoint that loads "
                                  f"with weights_only=True ({first_line(e, sentence=True)})") from None
        family = family or official_family(checkpoint.get("model", checkpoint))
        if sensor is not None:
            check_trained_sensor(get_sensor(DEFAULT_SENSOR), get_sensor(sensor), str(path))
        return cls(load_official(checkpoint, family, **overrides), sensor=sensor or DEFAULT_SENSOR, factor=4,
                   device=device, amp=amp, input_window=(2.0, 80.0) if family.startswith("flash") else None,
                   valid_range=(2.0, 80.0))

    @classmethod
    def load(cls, spec: "str | Path", *, device: "str | torch.device" = "cpu", amp: bool = False,
             sensor: "Sensor | str | dict | None" = None, screen: bool = True) -> "Upsampler":
        """``spec``: a checkpoint file (:meth:`from_checkpoint`), the name of a shipped model (its weights,
        :mod:`flashsr.models.pretrained`) or of a parameter-free baseline (:meth:`from_name`). ``screen=False``
        leaves a shipped model's point screen unread (``benchmarks/train_screen.py`` trains a new one).

        A learned registry name without shipped weights raises ``ValueError`` (it would predict noise).
        """
        if Path(spec).is_file():
            return cls.from_checkpoint(spec, device=device, amp=amp, sensor=sensor)
        name = str(spec)
        if name in shipped_models():
            up = cls.from_checkpoint(weights_path(name), device=device, amp=amp, sensor=sensor)
            if (table := shipped_models()[name].get("confidence")) is not None:
                up.confidence = ConfidenceTable.from_dict(table)
            up.ground_margin_m = shipped_models()[name].get("ground_margin_m", GROUND_MARGIN_M)
            up.ground_brackets = bool(shipped_models()[name].get("ground_brackets", False))
            if screen and (entry := shipped_models()[name].get("screen")) is not None:
                up.screen = PointScreen.load(WEIGHTS_DIR / entry["file"], entry["threshold"])
            return up
        if name in BASELINES:
            return cls.from_name(name, device=device, amp=amp, sensor=sensor or DEFAULT_SENSOR)
        if name in list_models():
            raise ValueError(f"{name!r} has no shipped weights (shipped: {', '.join(sorted(shipped_models()))}); "
                             f"give a checkpoint file from flashsr train")
        raise FileNotFoundError(f"{spec}: neither a checkpoint file nor a model name (shipped: "
                                f"{', '.join(sorted(shipped_models()))}; baselines: {', '.join(BASELINES)})")

    # --- range images ------------------------------------------------------------------------------------------

    def _autocast(self) -> torch.autocast:
        dtype = torch.float16 if self.device.type == "cuda" else torch.bfloat16
        return torch.autocast(self.device.type, dtype=dtype, enabled=self.amp)

    def predict_raw(self, low_m: torch.Tensor, *, mc_samples: int = 0, max_rel_std: float = 0.03,
                    mc_batch: int = 8) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The model's own prediction: ``(B, h, W)`` metres tensor -> ``(B, H, W)`` float32 metres on the model's
        device, with no valid-range window and no copy-back of measured rows (what the evaluation protocols
        need), plus the MC std ``(B, H, W)`` metres (None without MC).

        ``mc_samples > 0`` switches to MC dropout (``mc_batch`` passes per forward) and the LiDAR-SR filter.
        """
        net_in = low_m if self.input_window is None else clip_range(low_m, *self.input_window)
        x = to_network(net_in.to(self.device, torch.float32), self.encoding)[:, None]
        std = None
        with torch.inference_mode(), self._autocast():
            if mc_samples:
                mean, std = mc_predict(self.model, x, samples=mc_samples, batch=mc_batch,
                                       transform=lambda y: from_network(y.float(), self.encoding))
                pred, std = mc_filter(mean, std, max_rel_std), std[:, 0].float()
            else:
                pred = from_network(self._network(x).float(), self.encoding)
        h, w = low_m.shape[-2:]
        if tuple(pred.shape[-2:]) != (h * self.factor, w):
            raise ValueError(f"model returned {tuple(pred.shape[-2:])} for input {(h, w)}, expected "
                             f"{(h * self.factor, w)} (factor {self.factor})")
        pred = on_rows(pred[:, 0].float(), self.offset)
        std = None if std is None else on_rows(std, self.offset)
        if self.edge_filter is not None:
            drop = torch.from_numpy(edge_pixels(low_m, self.factor, self.offset, self.edge_filter))
            pred = pred.masked_fill(drop.to(pred.device), 0.0)
        return pred, std

    def output_range(self, sensor: Sensor | None = None) -> tuple[float, float]:
        """``(min, max)`` metres of emitted predictions on ``sensor`` (default: the Upsampler's):
        ``valid_range`` when set, else the model's training window (``input_window``), else the sensor's
        ``min_range``-``max_range`` (:data:`MIN_RANGE_M` where the sensor states no minimum)."""
        if self.valid_range is not None:
            return self.valid_range
        if self.input_window is not None:
            return self.input_window
        sensor = sensor or self.sensor
        return sensor.min_range or MIN_RANGE_M, sensor.max_range

    def predict(self, low_m: np.ndarray, *, mc_samples: int = 0, max_rel_std: float = 0.03,
                mc_batch: int = 8, keep: "str | float | None" = None,
                sensor: Sensor | None = None) -> Prediction:
        """Up-sample ``(B, h, W)`` (or ``(h, W)``) low-res range images in metres; see :class:`Prediction`.

        The raw prediction (:meth:`predict_raw`) is kept within :meth:`output_range` of ``sensor`` (default:
        the Upsampler's), the output policy ``keep`` (default: the Upsampler's) applied and the measured rows
        copied back exactly.
        """
        low = np.asarray(low_m, dtype=np.float32)
        low = low[None] if low.ndim == 2 else low
        if low.ndim != 3:
            raise ValueError(f"expected (h, W) or (B, h, W) range images, got shape {low.shape}")
        pred, std = self.predict_raw(torch.from_numpy(low), mc_samples=mc_samples, max_rel_std=max_rel_std,
                                     mc_batch=mc_batch)
        return self.finish(low, pred, std, keep=keep, sensor=sensor)

    def finish(self, low_m: np.ndarray, raw: torch.Tensor, std: torch.Tensor | None = None, *,
               keep: "str | float | None" = None, sensor: Sensor | None = None) -> Prediction:
        """The last step of :meth:`predict`: a raw prediction ``(B, H, W)`` metres (:meth:`predict_raw`) kept
        within :meth:`output_range` of ``sensor``, the output policy ``keep`` (default: the Upsampler's) applied,
        with the measured rows of ``low_m`` ``(B, h, W)`` copied back (std 0, confidence 1 there)."""
        pred = clip_range(raw, *self.output_range(sensor)).cpu().numpy()
        kind = bracket_kind(low_m, self.factor, self.offset)
        interp = self.interpolation(low_m)
        departs = departs_from(pred, interp)
        confidence = self.confidence.lookup(kind, departs)
        keep = self.keep if keep is None else keep
        threshold = keep_threshold(keep)
        if threshold is not None:
            drop = (confidence < threshold) | (kind == BEYOND)
            if keep == "confident":
                drop |= departs
                if self.ground_margin_m is not None:
                    drop |= (kind != SMOOTH) & ~self._near_ground(pred, low_m, sensor or self.sensor)
                if self.ground_brackets:
                    drop &= departs | ~ground_brackets(low_m, sensor or self.sensor, self.factor, self.offset)
            pred[drop] = 0.0
        pred[:, self.offset::self.factor] = low_m
        if keep == "confident" and self.screen is not None:
            pred[self.screen.drops(low_m, pred, interp, sensor or self.sensor, self.factor, self.offset)] = 0.0
        confidence[pred <= 0] = 0.0
        if std is not None:
            std = std.cpu().numpy()
            std[:, self.offset::self.factor] = 0.0
        return Prediction(pred, confidence, std)

    def _near_ground(self, pred: np.ndarray, low_m: np.ndarray, sensor: Sensor) -> np.ndarray:
        """:func:`flashsr.confidence.near_ground` of a prediction with its measured rows filled in."""
        full = pred.copy()
        full[:, self.offset::self.factor] = low_m
        return near_ground(full, sensor, self.factor, self.offset, self.ground_margin_m)

    def interpolation(self, low_m: np.ndarray) -> np.ndarray:
        """The strongest interpolation (``bilinear_skip``) of ``(B, h, W)`` metres -> ``(B, H, W)`` metres, which
        the confidence compares every prediction with (:func:`flashsr.confidence.departs_from`)."""
        if self._interpolation is None:
            self._interpolation = create_model(BASELINES[0], upscale=self.factor, encoding=self.encoding)
        x = to_network(torch.from_numpy(np.ascontiguousarray(low_m, np.float32)), self.encoding)[:, None]
        with torch.inference_mode():
            return on_rows(from_network(self._interpolation(x), self.encoding)[:, 0], self.offset).numpy()

    def upsample_image(self, low_m: np.ndarray, **mc) -> np.ndarray:
        """``(h, W)`` -> ``(H, W)`` (or ``(B, h, W)`` -> ``(B, H, W)``) metres; ``mc`` as in :meth:`predict`."""
        pred = self.predict(low_m, **mc).range
        return pred[0] if np.ndim(low_m) == 2 else pred

    # --- point clouds ------------------------------------------------------------------------------------------

    def upsample_batch(self, frames: Sequence[np.ndarray], *, sensor: "Sensor | str | dict | None" = None,
                       drop_beams: int | None = None, mc_samples: int = 0, max_rel_std: float = 0.03,
                       with_std: bool = False, batch: int = 8, keep: "str | float | None" = None,
                       rows: "Sequence[np.ndarray | None] | None" = None) -> list[np.ndarray]:
        """Up-sample several scans, ``batch`` frames per forward pass; returns one array per frame.

        Args:
            frames: ``(N_i, C)`` float32 points (x, y, z metres, then intensity/extras) of low-res scans, or of
                high-res scans with ``drop_beams``.
            sensor: high-res sensor (default: the Upsampler's); low-res scans are projected with
                ``sensor.low_res(factor, offset)``.
            drop_beams: keep only high-res rows ``offset::drop_beams`` of each scan first (see module docstring).
            mc_samples, max_rel_std: MC dropout (see :meth:`predict`).
            with_std: append the MC std (metres) as a column before the confidence.
            keep: the output policy (default: the Upsampler's, see the module docstring).
            rows: per frame, its points' rows on the scan's own sensor where the scan gives them (a capture's or a
                driver's rings: :attr:`flashsr.sources.Rotation.rows`), or None: rows from the points'
                elevations (:func:`low_res_input`).

        Returns:
            per frame ``(N_i + P_i, C [+1] + 1)`` float32: the input points bit-exactly, then ``P_i`` predicted
            points; the last column is the confidence (1 for the input points).

        Raises:
            ScanFileError: a frame that does not fit (:func:`check_scan`: another sensor's, or a high-res scan
                without ``drop_beams``), named ``frame <i>``.
        """
        sensor = self.checked_sensor(sensor, drop_beams=drop_beams, mc_samples=mc_samples, with_std=with_std)
        rows = [None] * len(frames) if rows is None else list(rows)
        if len(rows) != len(frames):
            raise ValueError(f"rows: {len(rows)} arrays for {len(frames)} frames")
        for i, (p, r) in enumerate(zip(frames, rows)):
            check_scan(np.asarray(p), sensor, self.factor, self.offset, drop_beams, f"frame {i}", r)
        inputs = [low_res_input(p, sensor, self.factor, self.offset, drop_beams, r) for p, r in zip(frames, rows)]
        out: list[np.ndarray] = []
        for start in range(0, len(inputs), batch):
            chunk = inputs[start:start + batch]
            pred = self.predict(np.stack([image.range for _, image in chunk]), mc_samples=mc_samples,
                                max_rel_std=max_rel_std, keep=keep, sensor=sensor)
            for i, (points, image) in enumerate(chunk):
                std = pred.std[i] if with_std else None
                out.append(self.merge_points(points, pred.range[i], pred.confidence[i], std, sensor, image.index,
                                             keep))
        return out

    def checked_sensor(self, sensor: "Sensor | str | dict | None", *, drop_beams: int | None = None,
                       mc_samples: int = 0, with_std: bool = False) -> Sensor:
        """The high-res sensor of an up-sampling run (default: the Upsampler's), once the options are known to fit
        it and the model (``ValueError`` otherwise): :meth:`upsample_batch` and :func:`flashsr.batch.upsample_files`."""
        if with_std and not mc_samples:
            raise ValueError("with_std needs mc_samples > 0")
        if drop_beams and drop_beams != self.factor:
            raise ValueError(f"drop_beams={drop_beams} but the model up-samples by {self.factor}")
        sensor = self.sensor if sensor is None else get_sensor(sensor)
        if sensor.beams % self.factor:
            raise ValueError(f"sensor {sensor.name!r} has {sensor.beams} beams, not divisible by {self.factor}")
        return sensor

    def upsample(self, points: np.ndarray, *, rows: np.ndarray | None = None, **kwargs) -> np.ndarray:
        """Up-sample one scan (``rows``: its points' rows, one array); keyword arguments as in
        :meth:`upsample_batch`."""
        return self.upsample_batch([points], rows=None if rows is None else [rows], **kwargs)[0]

    def merge_points(self, points: np.ndarray, range_m: np.ndarray, confidence: np.ndarray,
                     std: np.ndarray | None, sensor: Sensor, index: np.ndarray | None = None,
                     keep: "str | float | None" = None) -> np.ndarray:
        """:func:`merge_points` with this model's factor and offset; ``index`` (the low-res projection's, from
        :func:`low_res_input`) places the predicted points where the placement of policy ``keep`` (default: the
        Upsampler's, :meth:`placement_of`) is ``"measured"``."""
        measured = index is not None and self.placement_of(keep) == "measured"
        return merge_points(points, range_m, confidence, std, sensor, self.factor, self.offset,
                            index=index if measured else None)


def on_rows(model_out: torch.Tensor, offset: int) -> torch.Tensor:
    """A model's output ``(B, H, W)`` (every model puts input row ``i`` at output row ``i * factor``) moved onto the
    high-res rows of an input made of rows ``offset::factor``: row ``r`` takes model row ``r - offset``, so the
    measured rows land on themselves; the ``offset`` rows below the first measured row are empty (0), the model's
    last ``offset`` rows (extrapolated past the last measured row) fall off."""
    if not offset:
        return model_out
    out = torch.zeros_like(model_out)
    out[..., offset:, :] = model_out[..., :-offset, :]
    return out


def upsample_fields(upsampler: "Upsampler", points: np.ndarray, ring: np.ndarray, time_s: np.ndarray | None, *,
                    sensor: Sensor, drop_beams: int | None = None, rows: np.ndarray | None = None,
                    **kwargs) -> DenseCloud:
    """``upsampler.upsample`` of a scan that says each point's laser (``ring`` ``(N,)``) and, where known, its
    absolute time (``time_s`` ``(N,)`` s), onto ``sensor``: the dense cloud with the ``ring`` and ``time`` fields a
    ROS driver publishes (:func:`flashsr.sources.driver_fields.dense_fields`). With ``drop_beams`` the measured
    points are those of the kept rows (:func:`kept_rows`)."""
    dense = upsampler.upsample(points, sensor=sensor, drop_beams=drop_beams, rows=rows, **kwargs)
    factor, offset = upsampler.factor, upsampler.offset
    measured = np.ones(len(points), bool) if drop_beams is None else kept_rows(points, sensor, factor, offset, rows)
    return dense_fields(dense, int(measured.sum()), np.asarray(ring)[measured],
                        None if time_s is None else np.asarray(time_s)[measured], sensor, factor, offset,
                        high_res_input=drop_beams is not None)


def kept_rows(points: np.ndarray, sensor: Sensor, factor: int, offset: int = 0,
              rows: np.ndarray | None = None) -> np.ndarray:
    """``(N,)`` bool: the points of a high-res scan whose ``sensor`` row is in ``offset::factor``; ``rows``: each
    point's row on ``sensor`` where the scan gives it (a capture's rings, :attr:`flashsr.sources.Rotation.rows`),
    else derived from its elevation (:func:`~flashsr.projection.point_rows`)."""
    rows = point_rows(points, sensor) if rows is None else np.asarray(rows)
    return (rows >= 0) & (rows % factor == offset)


def keep_rows(points: np.ndarray, sensor: Sensor, factor: int, offset: int = 0,
              rows: np.ndarray | None = None) -> np.ndarray:
    """The points ``(N, C)`` of a high-res scan whose ``sensor`` row is in ``offset::factor`` (a low-res scan);
    ``rows`` as in :func:`kept_rows`."""
    return points[kept_rows(points, sensor, factor, offset, rows)]


def low_res_input(points: np.ndarray, sensor: Sensor, factor: int, offset: int = 0,
                  drop_beams: int | None = None, rows: np.ndarray | None = None) -> tuple[np.ndarray, RangeImage]:
    """The model's input from one scan: its low-res points ``(N, C)`` (with ``drop_beams``, the rows
    ``offset::factor`` of a high-res scan, :func:`keep_rows`) and their projection on
    ``sensor.low_res(factor, offset)``: the ``(h, W)`` range image in metres and the index of the point on each
    pixel (:class:`~flashsr.projection.RangeImage`; ``merge_points`` places predicted points by it).

    ``rows``: ``(N,)`` int row of each point on the scan's own sensor (with ``drop_beams`` the high-res
    ``sensor``, else ``sensor.low_res(factor, offset)``), where the scan gives them (its rings); then they choose
    the points kept and their pixels' rows. Without them rows come from the points' elevations, which pick
    another laser's row for near points (on an indoor Ouster bag for half of them; benchmarks/README.md, "Rows
    from rings")."""
    points = np.asarray(points)
    if rows is not None:
        rows = np.asarray(rows, dtype=np.int64)
        if drop_beams:
            kept = kept_rows(points, sensor, factor, offset, rows)
            points, rows = points[kept], (rows[kept] - offset) // factor
        rows = np.where(rows < sensor.beams // factor, rows, -1)
    elif drop_beams:
        points = keep_rows(points, sensor, factor, offset)
    return points, project(points, sensor.low_res(factor, offset), rows=rows)


def merge_points(points: np.ndarray, range_m: np.ndarray, confidence: np.ndarray, std: np.ndarray | None,
                 sensor: Sensor, factor: int, offset: int = 0, *, index: np.ndarray | None = None) -> np.ndarray:
    """The low-res input ``points (N, C)`` bit-exactly, followed by the points of the predicted rows (all but
    ``offset::factor``) of ``range_m (H, W)`` metres on ``sensor``, with zeros in the extra columns, the MC
    ``std (H, W)`` metres appended when given, and ``confidence (H, W)`` as the last column (1 for the input
    points): ``(N + P, C [+1] + 1)`` float32.

    Predicted points lie on their pixel's direction (placement ``"grid"``, :func:`~flashsr.projection.unproject`)
    or, with ``index`` (``(h, W)``: the point of ``points`` on each pixel of the low-res image, -1 empty, as
    :func:`low_res_input` gives it), at the same range and elevation but the azimuth of their bracket's measured
    points (placement ``"measured"``, :func:`bracket_azimuths`; the pixel's direction where it has none)."""
    predicted = range_m.copy()
    predicted[offset::factor] = 0.0
    new = unproject(predicted, sensor)
    kept = predicted > 0
    if index is not None:
        azimuth = bracket_azimuths(points, index, factor, offset)[kept]
        placed = ~np.isnan(azimuth)
        horizontal = np.hypot(new[placed, 0], new[placed, 1], dtype=np.float64)
        new[placed, 0] = horizontal * np.cos(azimuth[placed])
        new[placed, 1] = horizontal * np.sin(azimuth[placed])
    n, c = points.shape
    out = np.zeros((n + len(new), c + (std is not None) + 1), np.float32)
    out[:n, :c] = points
    out[n:, :3] = new
    if std is not None:
        out[n:, -2] = std[kept]
    out[:n, -1] = 1.0
    out[n:, -1] = confidence[kept]
    return out


def bracket_azimuths(points: np.ndarray, index: np.ndarray, factor: int, offset: int = 0) -> np.ndarray:
    """``(factor*h, W)`` float64 radians (``atan2(y, x)``): for each predicted pixel between two measured rows,
    the mean direction of the azimuths of its bracket's measured points, the points ``(N, >=2)`` at ``index``
    ``(h, W)`` (-1 empty) in its column on the two rows (the one where the other is empty); NaN where both are
    empty, on the measured rows and on rows outside them."""
    index = np.asarray(index)
    h, w = index.shape
    hit = index >= 0
    if not hit.any():  # also an empty scan, which has no point 0 to stand in for the empty pixels
        return np.full((factor * h, w), np.nan)
    xy = np.asarray(points)[np.where(hit, index, 0), :2].astype(np.float64)
    azimuth = np.arctan2(xy[..., 1], xy[..., 0])
    sin, cos = np.where(hit, np.sin(azimuth), 0.0), np.where(hit, np.cos(azimuth), 0.0)
    pair = np.where(hit[:-1] | hit[1:], np.arctan2(sin[:-1] + sin[1:], cos[:-1] + cos[1:]), np.nan)
    return on_brackets(np.full((factor * h, w), np.nan), pair, factor, offset)
