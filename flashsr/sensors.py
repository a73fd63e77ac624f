"""LiDAR sensor descriptions: beam layout, image size, azimuth convention and range limits.

A :class:`Sensor` says how a rotating LiDAR's points map to a range image. Two beam layouts exist:

- *uniform*: ``beams`` rows spread evenly between ``fov_down_deg`` and ``fov_up_deg``;
- *table*: one elevation per physical laser (``elevations_deg``), e.g. the HDL-64E factory calibration.

and two vertical conventions:

- ``vertical="centers"``: each row *is* an elevation (row centres at the uniform grid or the table); a point goes
  to the nearest row (TULIP/FLASH: ``row = round((elev - fov_down) / step)``);
- ``vertical="bins"``: the FOV is cut into ``beams`` equal bins and a point goes to the bin it falls in
  (RangeNet++/SemanticKITTI: ``row = floor((1 - (elev - fov_down) / fov) * H)``).

``row0`` says whether row 0 is the ``"bottom"`` (lowest elevation; TULIP) or ``"top"`` beam (RangeNet++, Ouster).
``azimuth`` picks the column formula (``"tulip"``: SPEC 2.1, ``"rangenet"``: SPEC 2.2).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

# HDL-64E factory elevations (KITTI's unit), sorted top to bottom, degrees (SPEC 2.3).
HDL64E_KITTI_ELEVATIONS = (
    1.937, 1.574, 1.305, 0.872, 0.579, 0.181, -0.089, -0.452, -0.803, -1.201, -1.494, -1.833, -2.208, -2.547,
    -2.874, -3.236, -3.539, -3.936, -4.216, -4.588, -4.914, -5.251, -5.611, -5.958, -6.329, -6.676, -6.999,
    -7.287, -7.679, -8.058, -8.310, -8.711, -9.026, -9.574, -10.062, -10.471, -10.957, -11.599, -12.115,
    -12.562, -13.041, -13.485, -14.048, -14.598, -15.189, -15.657, -16.177, -16.554, -17.187, -17.730, -18.323,
    -18.797, -19.320, -19.736, -20.223, -20.788, -21.318, -21.936, -22.438, -22.857, -23.322, -23.971, -24.507,
    -24.999,
)

# Emitter heights above the sensor origin for the lasers above, metres, same order. Fitted by flashsr from the
# real KITTI scans in shared/data/real (rings from the native point order, tan(apparent elevation) = tan(e) + h/d
# per ring); the fitted e match the table above to 0.004 deg and h agrees across three scans to 0.5 mm.
HDL64E_KITTI_HEIGHTS = (
    0.209, 0.209, 0.208, 0.208, 0.207, 0.207, 0.207, 0.206, 0.206, 0.205, 0.205, 0.204, 0.204, 0.204, 0.203,
    0.203, 0.203, 0.202, 0.202, 0.201, 0.201, 0.201, 0.2, 0.2, 0.2, 0.2, 0.199, 0.199, 0.199, 0.198, 0.198,
    0.198, 0.126, 0.125, 0.125, 0.125, 0.124, 0.124, 0.124, 0.123, 0.123, 0.123, 0.122, 0.122, 0.122, 0.121,
    0.121, 0.121, 0.12, 0.12, 0.12, 0.119, 0.119, 0.119, 0.119, 0.118, 0.118, 0.118, 0.117, 0.117, 0.117,
    0.116, 0.116, 0.116,
)


def check_factor_offset(factor: int, offset: int = 0, height: int | None = None) -> None:
    """``ValueError`` unless rows ``offset::factor`` are a beam down-sampling: ``factor >= 1`` and ``0 <= offset <
    factor``, and with ``height``, ``factor`` dividing those ``height`` rows. The one check of every layer that
    keeps or predicts rows (sensors, projection, surface classes, :class:`~flashsr.infer.Upsampler`)."""
    if factor < 1 or not 0 <= offset < factor:
        raise ValueError(f"need factor >= 1 and 0 <= offset < factor, got factor={factor}, offset={offset}")
    if height is not None and height % factor:
        raise ValueError(f"image height {height} is not divisible by factor {factor}")


@dataclass(frozen=True)
class Sensor:
    """A rotating LiDAR and its range-image layout.

    Attributes:
        name: identifier, e.g. ``"kitti-tulip"``.
        beams: number of rows ``H`` of the full-resolution range image.
        width: number of columns ``W`` (azimuth steps over 360 degrees).
        fov_up_deg, fov_down_deg: elevation limits in degrees (uniform layouts; for tables, derived).
        elevations_deg: optional per-laser elevation table in degrees, any order (sorted internally).
        row0: ``"bottom"`` or ``"top"``: which beam row 0 holds.
        azimuth: ``"tulip"`` or ``"rangenet"`` column convention.
        vertical: ``"centers"`` (nearest row) or ``"bins"`` (equal bins, floor).
        max_range: metres; farther returns are treated as empty.
        min_range: metres; nearer returns are treated as empty (self-hits).
        beam_heights_m: optional per-laser height of the emitter above the sensor origin, metres, in the same
            order as ``elevations_deg``. When given, projection assigns rows with the height accounted for.
        mount_height_m: height of the sensor origin above the ground, metres (used by the simulator).
        description: free text (model, source of the numbers).
    """

    name: str
    beams: int
    width: int = 1024
    fov_up_deg: float | None = None
    fov_down_deg: float | None = None
    elevations_deg: tuple[float, ...] | None = None
    row0: Literal["bottom", "top"] = "bottom"
    azimuth: Literal["tulip", "rangenet"] = "tulip"
    vertical: Literal["centers", "bins"] = "centers"
    max_range: float = 120.0
    min_range: float = 0.0
    beam_heights_m: tuple[float, ...] | None = None
    mount_height_m: float = 1.73
    description: str = ""
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        def bad(msg: str) -> ValueError:
            return ValueError(f"sensor {self.name!r}: {msg}")

        if self.beams < 1 or self.width < 1:
            raise bad(f"beams and width must be positive, got {self.beams} x {self.width}")
        if self.row0 not in ("bottom", "top"):
            raise bad(f"row0 must be 'bottom' or 'top', got {self.row0!r}")
        if self.azimuth not in ("tulip", "rangenet"):
            raise bad(f"azimuth must be 'tulip' or 'rangenet', got {self.azimuth!r}")
        if self.vertical not in ("centers", "bins"):
            raise bad(f"vertical must be 'centers' or 'bins', got {self.vertical!r}")
        if not (0 <= self.min_range < self.max_range):
            raise bad(f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.elevations_deg is not None:
            elev = tuple(float(e) for e in self.elevations_deg)
            if len(elev) != self.beams:
                raise bad(f"elevations_deg has {len(elev)} entries but beams={self.beams}")
            if len(set(elev)) != len(elev):
                raise bad("elevations_deg has duplicate values")
            if self.vertical != "centers":
                raise bad("a per-beam table needs vertical='centers'")
            object.__setattr__(self, "elevations_deg", elev)
            object.__setattr__(self, "fov_up_deg", max(elev))
            object.__setattr__(self, "fov_down_deg", min(elev))
        elif self.fov_up_deg is None or self.fov_down_deg is None:
            raise bad("give either elevations_deg or both fov_up_deg and fov_down_deg")
        if not self.fov_up_deg > self.fov_down_deg:
            raise bad(f"fov_up_deg ({self.fov_up_deg}) must exceed fov_down_deg ({self.fov_down_deg})")
        if self.beam_heights_m is not None:
            if self.elevations_deg is None or len(self.beam_heights_m) != self.beams:
                raise bad("beam_heights_m needs an elevations_deg table of the same length")
            object.__setattr__(self, "beam_heights_m", tuple(float(h) for h in self.beam_heights_m))

    @property
    def is_table(self) -> bool:
        """True for a per-beam elevation table, False for a uniform FOV."""
        return self.elevations_deg is not None

    def derived(self, key: str, build: Callable[[], np.ndarray]) -> np.ndarray:
        """The per-sensor array ``key`` (row elevations, pixel directions, ...), from ``build()`` the first time.

        Thread-safe: the array is built completely before it is published, in one atomic ``dict.setdefault``, so
        threads sharing a sensor never see a half-built array and all get the same one (two threads may both
        build it the first time; one result wins). Callers must not modify the array returned.
        """
        try:
            return self._cache[key]
        except KeyError:
            return self._cache.setdefault(key, build())

    def _row_order(self, bottom_up: np.ndarray) -> np.ndarray:
        return bottom_up if self.row0 == "bottom" else bottom_up[::-1].copy()

    def row_elevations_deg(self) -> np.ndarray:
        """Elevation of each image row in degrees, ``(H,)`` float64, in row order (row 0 first)."""
        def build() -> np.ndarray:
            if self.is_table:
                bottom_up = np.sort(np.asarray(self.elevations_deg, dtype=np.float64))
            elif self.vertical == "centers":
                bottom_up = np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams)
            else:
                step = (self.fov_up_deg - self.fov_down_deg) / self.beams
                bottom_up = self.fov_down_deg + (np.arange(self.beams) + 0.5) * step
            return self._row_order(bottom_up)

        return self.derived("elev", build)

    def row_heights_m(self) -> np.ndarray:
        """Emitter height above the origin per row, metres, ``(H,)`` float64 (zeros without a height table)."""
        def build() -> np.ndarray:
            if self.beam_heights_m is None:
                return np.zeros(self.beams)
            order = np.argsort(np.asarray(self.elevations_deg))
            return self._row_order(np.asarray(self.beam_heights_m, dtype=np.float64)[order])

        return self.derived("heights", build)

    def low_res(self, factor: int, offset: int = 0) -> "Sensor":
        """The sensor made of rows ``offset::factor`` (what beam down-sampling keeps), as a new Sensor."""
        check_factor_offset(factor, offset)
        elev = self.row_elevations_deg()[offset::factor]
        heights = self.row_heights_m()[offset::factor]
        return dataclasses.replace(
            self, name=f"{self.name}/{factor}", beams=len(elev), elevations_deg=tuple(elev), vertical="centers",
            fov_up_deg=None, fov_down_deg=None,
            beam_heights_m=tuple(heights) if self.beam_heights_m is not None else None,
        )

    def high_res(self, factor: int, offset: int = 0) -> "Sensor":
        """The ``factor`` times denser sensor whose rows ``offset::factor`` are this sensor's rows exactly (what an
        up-sampler of that factor predicts from this sensor's scans; the inverse of :meth:`low_res`): elevations
        linear between measured rows and extrapolated past the first and last one, emitter heights of the
        nearest measured row."""
        check_factor_offset(factor, offset)
        rows = self.row_elevations_deg()
        if len(rows) < 2:
            raise ValueError(f"sensor {self.name!r} has {len(rows)} beam; up-sampling needs at least 2")
        u = (np.arange(len(rows) * factor) - offset) / factor  # position in measured-row units
        k = np.clip(np.floor(u).astype(np.int64), 0, len(rows) - 2)
        elev = rows[k] + (u - k) * (rows[k + 1] - rows[k])
        heights = self.row_heights_m()[np.clip(np.rint(u).astype(np.int64), 0, len(rows) - 1)]
        return dataclasses.replace(
            self, name=f"{self.name}x{factor}", beams=len(elev), elevations_deg=tuple(elev), vertical="centers",
            fov_up_deg=None, fov_down_deg=None,
            beam_heights_m=tuple(heights) if self.beam_heights_m is not None else None,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (for YAML/JSON and checkpoint metadata); :func:`sensor_from_dict` inverts it."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        for key in ("elevations_deg", "beam_heights_m"):
            if d[key] is not None:
                d[key] = list(d[key])
        if self.is_table:
            d.pop("fov_up_deg"), d.pop("fov_down_deg")
        return d


_FIELDS = {f.name for f in dataclasses.fields(Sensor) if f.init}


def sensor_from_dict(data: dict[str, Any]) -> Sensor:
    """Build a Sensor from plain data (e.g. a YAML mapping); unknown keys raise ``ValueError``."""
    unknown = set(data) - _FIELDS
    if unknown:
        raise ValueError(f"unknown sensor keys {sorted(unknown)}; allowed: {sorted(_FIELDS)}")
    if "name" not in data or "beams" not in data:
        raise ValueError("a sensor needs at least 'name' and 'beams'")
    return Sensor(**data)


SENSORS: dict[str, Sensor] = {
    s.name: s
    for s in (
        Sensor("kitti-tulip", 64, 1024, fov_up_deg=2.0, fov_down_deg=-24.8, max_range=120.0,
               description="TULIP/FLASH convention for KITTI HDL-64E (SPEC 2.1): uniform rows, row 0 bottom"),
        Sensor("kitti-rangenet", 64, 1024, fov_up_deg=3.0, fov_down_deg=-25.0, row0="top", azimuth="rangenet",
               vertical="bins", max_range=120.0,
               description="RangeNet++/SemanticKITTI convention (SPEC 2.2): equal bins, row 0 top"),
        Sensor("hdl64e-kitti", 64, 1024, elevations_deg=HDL64E_KITTI_ELEVATIONS, beam_heights_m=HDL64E_KITTI_HEIGHTS,
               max_range=120.0,
               description="KITTI's Velodyne HDL-64E: factory per-laser elevations (SPEC 2.3) and emitter heights "
                           "fitted on real KITTI scans; row 0 bottom"),
        Sensor("hdl32e", 32, 1024, fov_up_deg=10.67, fov_down_deg=-30.67, max_range=100.0, mount_height_m=1.84,
               description="Velodyne HDL-32E / nuScenes LIDAR_TOP: 32 beams, 4/3 deg step"),
        Sensor("vlp16", 16, 1024, fov_up_deg=15.0, fov_down_deg=-15.0, max_range=100.0,
               description="Velodyne VLP-16: 16 beams, 2 deg step"),
        Sensor("vlp16-x4", 64, 1024, fov_up_deg=16.5, fov_down_deg=-15.0, max_range=100.0,
               description="virtual 64-beam sensor with the VLP-16's field of view: 0.5 deg rows from -15 deg, "
                           "rows 0::4 are the 16 real lasers (-15..+15 by 2); rows 61-63 extrapolate above the top "
                           "laser"),
        Sensor("os1-32", 32, 1024, fov_up_deg=16.6, fov_down_deg=-16.6, row0="top", max_range=120.0,
               description="Ouster OS1-32 (approximate uniform FOV), destaggered, row 0 top"),
        Sensor("os1-64", 64, 1024, fov_up_deg=16.6, fov_down_deg=-16.6, row0="top", max_range=120.0,
               description="Ouster OS1-64 (approximate uniform FOV; LiDAR-SR's sensor), destaggered, row 0 top"),
        Sensor("os1-128", 128, 1024, fov_up_deg=21.0, fov_down_deg=-21.0, row0="top", max_range=120.0,
               description="Ouster OS1-128 (approximate uniform FOV), destaggered, row 0 top"),
    )
}


def _table_sensors() -> dict[str, Sensor]:
    """Per-laser sensors of real Velodyne and Ouster LiDARs (``vlp16-calib``, ``os1-128-1024``, ...) from
    ``sensor_tables.json``, which ``scripts/gen_sensor_tables.py`` writes from velodyne_decoder's built-in
    calibrations and Ouster metadata (beam_altitude_angles, columns per frame)."""
    data = json.loads(Path(__file__).with_name("sensor_tables.json").read_text())
    table = {d["name"]: sensor_from_dict(d) for d in data["sensors"]}
    clash = set(table) & set(SENSORS)
    if clash:
        raise ValueError(f"sensor_tables.json redefines built-in sensors {sorted(clash)}")
    return table


SENSORS.update(_table_sensors())

DEFAULT_SENSOR = "kitti-tulip"


def get_sensor(spec: "str | Path | dict[str, Any] | Sensor" = DEFAULT_SENSOR) -> Sensor:
    """Resolve a sensor: a built-in name, a YAML file path, a dict, or a Sensor (returned as is)."""
    if isinstance(spec, Sensor):
        return spec
    if isinstance(spec, dict):
        return sensor_from_dict(spec)
    spec_str = str(spec)
    if spec_str in SENSORS:
        return SENSORS[spec_str]
    path = Path(spec_str)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        import yaml

        data = yaml.safe_load(path.read_text())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a sensor file must hold a mapping, got {type(data).__name__}")
        return sensor_from_dict(data)
    raise KeyError(f"unknown sensor {spec_str!r}; built-ins: {', '.join(SENSORS)} (or a .yaml file)")
