"""Scan files: read and write point clouds, validated, written atomically, never over an input.

Readers (by suffix): KITTI ``.bin`` (float32 x, y, z, intensity), nuScenes ``.pcd.bin`` (float32 x5), ``.npy``
(``(N, >=3)`` points, or an ``(H, W)`` / ``(H, W, C)`` range image with channel 0 = metres), ``.pcd`` (ASCII and
binary), ``.ply`` (ASCII and binary). Writers: ``.bin``, ``.pcd`` (binary), ``.ply`` (binary little-endian), ``.npy``,
``.las`` (and ``.laz`` where laspy has a LAZ backend; see :func:`_write_las`).

Policy for bad data: files that are empty, truncated or of the wrong shape raise :class:`ScanFileError` naming the
file and the problem. Points with NaN/Inf coordinates are dropped with a warning by default
(``nonfinite="drop"``), or raise with ``nonfinite="error"``.
"""
from __future__ import annotations

import os
import re
import shutil
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator, Literal

import numpy as np

SCAN_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")


class ScanFileError(ValueError):
    """A scan file that cannot be used; the message names the file and the problem."""

    def __init__(self, path: "str | Path", problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = Path(path), problem


def scan_suffix(path: "str | Path") -> str:
    """The scan format of ``path``: ``.pcd.bin``, ``.bin``, ``.npy``, ``.pcd`` or ``.ply``."""
    name = Path(path).name.lower()
    if name.endswith(".pcd.bin"):
        return ".pcd.bin"
    return Path(name).suffix


def is_scan_file(path: "str | Path") -> bool:
    return scan_suffix(path) in SCAN_SUFFIXES + (".pcd.bin",)


def read_scan(path: "str | Path", *, columns: int | None = None,
              nonfinite: Literal["drop", "error"] = "drop", notes: list[str] | None = None) -> np.ndarray:
    """Read a point cloud file into ``(N, C)`` float32, ``C >= 3`` (x, y, z metres, then intensity and extras).

    Args:
        path: the file; the format comes from its suffix.
        columns: float32 values per point for raw ``.bin`` files (default 4 for ``.bin``, 5 for ``.pcd.bin``).
        nonfinite: ``"drop"`` points with NaN/Inf coordinates (with a warning) or ``"error"``.
        notes: when given, what would be warned (points dropped) is appended here instead: no global warning
            state is touched, so threads can read scans side by side (:mod:`flashsr.parallel`).

    A ``.npy`` range image cannot be read as points without a sensor: use :func:`read_range_image`.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(path, "no such file")
    size = path.stat().st_size
    if size == 0:
        raise ScanFileError(path, "file is empty")
    kind = scan_suffix(path)
    if kind in (".bin", ".pcd.bin"):
        pts = _read_raw(path, size, columns or (5 if kind == ".pcd.bin" else 4))
    elif kind == ".npy":
        pts = _load_npy(path)
        if not _looks_like_points(pts):
            raise ScanFileError(path, f"array of shape {pts.shape} looks like a range image, not (N, >=3) points; "
                                      "use read_range_image() or pass --sensor to project it")
    elif kind == ".pcd":
        pts = _read_pcd(path)
    elif kind == ".ply":
        pts = _read_ply(path)
    else:
        raise ScanFileError(path, f"unknown scan format {kind!r}; supported: .bin, .pcd.bin, .npy, .pcd, .ply")
    return _validate_points(path, np.asarray(pts, dtype=np.float32), nonfinite, notes)


def read_range_image(path: "str | Path") -> np.ndarray:
    """Read an ``(H, W)`` or ``(H, W, C)`` range-image ``.npy`` (channel 0 = metres, 0 = empty) as float32."""
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(path, "no such file")
    img = _load_npy(path)
    if img.ndim not in (2, 3) or _looks_like_points(img):
        raise ScanFileError(path, f"expected an (H, W) or (H, W, C) range image, got shape {img.shape}")
    img = np.asarray(img, dtype=np.float32)
    if not np.isfinite(img).all():
        raise ScanFileError(path, "range image contains NaN or Inf")
    if (img[..., 0] if img.ndim == 3 else img).min() < 0:
        raise ScanFileError(path, "range image has negative ranges")
    return img


def _looks_like_points(arr: np.ndarray) -> bool:
    return arr.ndim == 2 and 3 <= arr.shape[1] <= 16 and arr.shape[0] > arr.shape[1]


def _load_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ScanFileError(path, f"not a readable .npy file ({e})") from None
    if not np.issubdtype(arr.dtype, np.number):
        raise ScanFileError(path, f"dtype {arr.dtype} is not numeric")
    if arr.size == 0:
        raise ScanFileError(path, "array is empty")
    return arr


def _read_raw(path: Path, size: int, columns: int) -> np.ndarray:
    record = 4 * columns
    if size % record:
        hints = [c for c in (3, 4, 5, 6) if c != columns and size % (4 * c) == 0]
        hint = f"; the size fits {hints[0]} columns (pass --columns {hints[0]}, columns={hints[0]} in Python)" \
            if hints else ""
        raise ScanFileError(path, f"size {size} bytes is not a multiple of the {record}-byte record "
                                  f"({columns} float32 per point){hint}")
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)


#: Coordinates farther than this (metres) are no LiDAR measurement (the longest-range sensors reach ~1 km): such
#: points are dropped like NaN ones, with a note.
MAX_COORD_M = 1e4


def _validate_points(path: Path, pts: np.ndarray, nonfinite: str,
                     notes: list[str] | None = None) -> np.ndarray:
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ScanFileError(path, f"points must be (N, >=3), got shape {pts.shape}")
    if len(pts) == 0:
        raise ScanFileError(path, "file holds no points")
    if np.isfinite(pts).all() and np.abs(pts[:, :3]).max() <= MAX_COORD_M:  # the common case, 20x faster
        return np.ascontiguousarray(pts)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(pts[:, :3]) <= MAX_COORD_M).all(axis=1)  # NaN compares False: bad too
    if bad.any():
        what = f"NaN/Inf coordinates or coordinates beyond {MAX_COORD_M:g} m"
        if nonfinite == "error":
            raise ScanFileError(path, f"{int(bad.sum())} points have {what}")
        note = f"{path}: dropped {int(bad.sum())} of {len(pts)} points with {what}"
        if notes is None:
            warnings.warn(note)
        else:
            notes.append(note)
        pts = pts[~bad]
        if len(pts) == 0:
            raise ScanFileError(path, f"no points left: every point has {what}")
    return np.ascontiguousarray(pts)


# --- PCD ---------------------------------------------------------------------------------------------------------

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _check_xyz(path: Path, names: list[str]) -> None:
    """Refuse (:class:`ScanFileError`) a header whose fields lack any of x, y, z."""
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise ScanFileError(path, f"fields {missing} missing (has {names})")


def _pick_xyzi(path: Path, names: list[str], table: np.ndarray) -> np.ndarray:
    _check_xyz(path, names)
    cols = [table[:, names.index(c)] for c in "xyz"]
    for inten in ("intensity", "reflectance", "reflectivity", "i"):
        if inten in names:
            cols.append(table[:, names.index(inten)])
            break
    if "confidence" in names:  # an up-sampled cloud: x, y, z, intensity (0 when absent), confidence
        cols += [np.zeros(len(table))] * (4 - len(cols)) + [table[:, names.index("confidence")]]
    return np.stack(cols, axis=1)


def _read_pcd(path: Path) -> np.ndarray:
    data = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise ScanFileError(path, "PCD header has no DATA line")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
    except (KeyError, ValueError, IndexError) as e:
        raise ScanFileError(path, f"malformed PCD header ({e})") from None
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise ScanFileError(path, "PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    if n == 0:
        raise ScanFileError(path, "PCD holds no points")
    fmt = header["DATA"][0].lower()
    flat: list[str] = []
    dtypes = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        if (typ, size) not in _PCD_TYPES:
            raise ScanFileError(path, f"unsupported PCD field type {typ}{size}")
        for k in range(count):
            flat.append(name if count == 1 else f"{name}{k}")
            dtypes.append(("<" + _PCD_TYPES[(typ, size)]))
    if fmt == "ascii":
        try:
            table = np.loadtxt(data[pos:].decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise ScanFileError(path, f"bad ASCII PCD body ({e})") from None
        if table.shape != (n, len(flat)):
            raise ScanFileError(path, f"ASCII PCD body is {table.shape}, header says ({n}, {len(flat)})")
    elif fmt == "binary":
        rec = np.dtype([(f"f{i}", t) for i, t in enumerate(dtypes)])
        if len(data) - pos < n * rec.itemsize:
            raise ScanFileError(path, f"binary PCD body truncated: {len(data) - pos} bytes for {n} points of "
                                      f"{rec.itemsize} bytes")
        body = np.frombuffer(data, dtype=rec, count=n, offset=pos)
        table = np.stack([body[f"f{i}"].astype(np.float64) for i in range(len(flat))], axis=1)
    else:
        raise ScanFileError(path, f"PCD DATA {fmt!r} not supported (ascii and binary are)")
    return _pick_xyzi(path, flat, table)


def xyzi_fields(points: np.ndarray, confidence: bool = False) -> tuple[tuple[str, ...], np.ndarray]:
    """The fixed fields every sink of a cloud writes: ``("x", "y", "z", "intensity")`` and ``(M, 4)`` float32 from
    ``points (M, >=3)`` (intensity 0 when absent, extra columns dropped); with ``confidence`` (an up-sampled cloud,
    whose last column is the confidence) a fifth field ``confidence`` from that column."""
    names = ("x", "y", "z", "intensity") + ("confidence",) * confidence
    base = points[:, :-1] if confidence else points
    out = np.zeros((len(points), len(names)), dtype="<f4")
    out[:, : min(4, base.shape[1])] = base[:, :4]
    if confidence:
        out[:, 4] = points[:, -1]
    return names, out


def point_records(points: np.ndarray, confidence: bool = False, ring: np.ndarray | None = None,
                  time_s: np.ndarray | None = None) -> tuple[list[tuple[str, str, int]], np.ndarray]:
    """The packed records a cloud message carries: :func:`xyzi_fields` (float32 x, y, z, intensity[, confidence]),
    then ``ring`` as uint16 (2 bytes of padding keep the next field aligned) and ``time`` as float32 s where
    given, as velodyne_pointcloud and ouster-ros publish them. Returns ``([(name, "<f4" | "<u2", byte offset)],
    records)``, ``records`` a structured array whose ``itemsize`` is the point stride."""
    names, pts = xyzi_fields(points, confidence)
    layout = [(n, "<f4", 4 * i) for i, n in enumerate(names)]
    end = 4 * len(names)
    if ring is not None:
        layout.append(("ring", "<u2", end))
        end += 4
    if time_s is not None:
        layout.append(("time", "<f4", end))
        end += 4
    records = np.zeros(len(pts), np.dtype({"names": [n for n, _, _ in layout], "formats": [f for _, f, _ in layout],
                                           "offsets": [o for _, _, o in layout], "itemsize": end}))
    for i, n in enumerate(names):
        records[n] = pts[:, i]
    if ring is not None:
        records["ring"] = ring
    if time_s is not None:
        records["time"] = time_s
    return layout, records


def _field_names(columns: int, confidence: bool = False) -> list[str]:
    """Names of the columns flashsr writes: x, y, z, intensity, extra0, extra1, ..., and ``confidence`` for the
    last column of an up-sampled cloud (``confidence=True``)."""
    if confidence:
        return _field_names(columns - 1) + ["confidence"]
    return ["x", "y", "z", "intensity"][:columns] + [f"extra{i}" for i in range(columns - 4)]


def _write_pcd(f, points: np.ndarray, names: list[str]) -> None:
    c = len(names)
    header = ("# .PCD v0.7 - written by flashsr\nVERSION 0.7\n"
              f"FIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * c)}\nTYPE {' '.join(['F'] * c)}\n"
              f"COUNT {' '.join(['1'] * c)}\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {len(points)}\nDATA binary\n")
    f.write(header.encode("ascii"))
    f.write(np.ascontiguousarray(points, dtype="<f4").tobytes())


# --- PLY ---------------------------------------------------------------------------------------------------------

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanFileError(path, "not a PLY file (no 'ply' magic or no end_header)")
    body_start = data.find(b"\n", end) + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, n, props, in_vertex, before = None, 0, [], False, 0
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n = int(parts[2])
            elif n == 0:
                before += 1  # an element before the vertices: unsupported below
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise ScanFileError(path, "list properties on vertices are not supported")
            if parts[1] not in _PLY_TYPES:
                raise ScanFileError(path, f"unknown PLY type {parts[1]!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if before:
        raise ScanFileError(path, "PLY elements before 'vertex' are not supported")
    if n == 0:
        raise ScanFileError(path, "PLY holds no vertices")
    names = [p[0] for p in props]
    _check_xyz(path, names)  # before the body: a header without vertex properties has nothing to read
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii").split("\n")[:n]
        try:
            table = np.loadtxt(rows, dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise ScanFileError(path, f"bad ASCII PLY body ({e})") from None
        if table.shape != (n, len(names)):
            raise ScanFileError(path, f"ASCII PLY body is {table.shape}, header says ({n}, {len(names)})")
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        rec = np.dtype([(name, order + t) for name, t in props])
        if len(data) - body_start < n * rec.itemsize:
            raise ScanFileError(path, f"binary PLY body truncated: {len(data) - body_start} bytes for {n} "
                                      f"vertices of {rec.itemsize} bytes")
        body = np.frombuffer(data, dtype=rec, count=n, offset=body_start)
        table = np.stack([body[name].astype(np.float64) for name in names], axis=1)
    else:
        raise ScanFileError(path, f"unknown PLY format {fmt!r}")
    return _pick_xyzi(path, names, table)


def _write_ply(f, points: np.ndarray, names: list[str]) -> None:
    header = "ply\nformat binary_little_endian 1.0\ncomment written by flashsr\n" \
             f"element vertex {len(points)}\n" + "".join(f"property float {n}\n" for n in names) + "end_header\n"
    f.write(header.encode("ascii"))
    f.write(np.ascontiguousarray(points, dtype="<f4").tobytes())


# --- LAS ---------------------------------------------------------------------------------------------------------

def _check_laz() -> None:
    import laspy

    if not laspy.LazBackend.detect_available():
        raise ValueError("writing .laz needs a LAZ backend for laspy (pip install 'laspy[lazrs]'); or write .las")


def _write_las(f, points: np.ndarray, names: list[str], compress: bool) -> None:
    """LAS 1.4, point format 6: x, y, z at 0.1 mm resolution; ``intensity`` (uint16) is column 3 times 65535 when
    every value lies in [0, 1] (LAS intensities are normalised to 16 bits), else rounded and clipped to 0-65535;
    further columns are float32 extra dimensions named by ``names`` (``extra0``, ..., ``confidence``)."""
    import laspy

    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.header.scales = np.full(3, 1e-4)
    las.header.offsets = np.floor(points[:, :3].min(axis=0)) if len(points) else np.zeros(3)
    names = names[4:]
    las.add_extra_dims([laspy.ExtraBytesParams(name=n, type=np.float32) for n in names])
    las.x, las.y, las.z = (points[:, i].astype(np.float64) for i in range(3))
    if points.shape[1] > 3:
        inten = points[:, 3].astype(np.float64)
        inten = inten * 65535 if len(inten) and inten.min() >= 0 and inten.max() <= 1 else inten
        las.intensity = np.clip(np.round(inten), 0, 65535).astype(np.uint16)
    for i, name in enumerate(names):
        las[name] = points[:, 4 + i]
    las.write(f, do_compress=compress)


# --- writing -----------------------------------------------------------------------------------------------------

#: :func:`atomic_write`'s temporary file for ``path``: ``.<name>.`` + :func:`tempfile.mkstemp`'s random part (8 of
#: ``[a-z0-9_]``, ``tempfile._RandomNameSequence``) + ``.tmp``, beside ``path``.
_TEMP_NAME = re.compile(r"\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp")


def stale_temps(paths: Iterable["str | Path"], matching: "re.Pattern[str] | None" = None) -> list[Path]:
    """The temporary files :func:`atomic_write` left beside any of ``paths`` when it was killed before its rename
    (SIGKILL, power loss; an exception removes its own), and the staging folders of the same name that
    :func:`flashsr.sources.rosbag.write_upsampled_bag` leaves (``tempfile.mkdtemp``): hidden regular files or
    folders (not links) named ``.<name>.<8 random>.tmp`` after one of ``paths`` (or, with ``matching``, after any
    name in their folders that it fullmatches: the outputs of a capture, named as its rotations are decoded),
    nothing else. Each folder is listed once."""
    wanted: dict[Path, set[str]] = {}
    for path in map(Path, paths):
        wanted.setdefault(path.parent, set()).add(path.name)
    found = []
    for folder, names in wanted.items():
        try:
            entries = list(os.scandir(folder))
        except OSError:  # not there yet: nothing was left in it
            continue
        for entry in entries:
            match = _TEMP_NAME.fullmatch(entry.name)
            if (match and (match["name"] in names or (matching and matching.fullmatch(match["name"])))
                    and (entry.is_file(follow_symlinks=False) or entry.is_dir(follow_symlinks=False))):
                found.append(folder / entry.name)
    return found


def remove_stale_temps(paths: Iterable["str | Path"], on_message: Callable[[str], None],
                       matching: "re.Pattern[str] | None" = None) -> None:
    """Remove the :func:`stale_temps` of ``paths`` (folders with their contents), each announced with
    ``on_message``: a rerun clears what a killed run left beside the outputs it writes now."""
    for temp in stale_temps(paths, matching):
        if temp.is_dir():
            shutil.rmtree(temp, ignore_errors=True)
        else:
            temp.unlink(missing_ok=True)
        on_message(f"removed {temp}: the temporary file of a write that was killed")


@contextmanager
def atomic_write(path: "str | Path", *, overwrite: bool = False) -> Iterator:
    """Open a temporary file next to ``path`` for binary writing; rename it onto ``path`` only on success.

    Refuses (``FileExistsError``) to replace an existing file unless ``overwrite``; a failed write leaves no
    partial file behind.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; refusing to overwrite")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # see _TEMP_NAME
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the permissions open() would
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: "str | Path", text: str, *, overwrite: bool = True) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, overwrite=overwrite) as f:
        f.write(text.encode("utf-8"))


def write_scan(path: "str | Path", points: np.ndarray, *, overwrite: bool = False,
               confidence: bool = False) -> Path:
    """Write ``(N, >=3)`` points to ``path`` (format by suffix), atomically.

    ``.bin`` holds 4 float32 columns (x, y, z, intensity; intensity 0 when absent, extra columns dropped) so that
    KITTI readers accept it; ``.pcd``/``.ply``/``.npy`` keep every column; ``.las``/``.laz`` as in
    :func:`_write_las`. ``confidence=True`` (an up-sampled cloud, whose last column is the confidence) names that
    column ``confidence`` in every format that names its fields; ``.bin`` stays KITTI's 4 columns (every KITTI
    reader, KISS-ICP's included, reads N x 4), so it carries no confidence: write ``.npy``, ``.pcd``, ``.ply`` or
    ``.las`` for it. Existing files are never replaced unless ``overwrite=True``.
    """
    path = Path(path)
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got shape {points.shape}")
    kind = scan_suffix(path)
    if kind == ".laz":
        _check_laz()
    names = _field_names(points.shape[1], confidence)
    with atomic_write(path, overwrite=overwrite) as f:
        if kind == ".bin":
            f.write(np.ascontiguousarray(xyzi_fields(points, confidence)[1][:, :4]).tobytes())
        elif kind == ".npy":
            np.save(f, points)
        elif kind == ".pcd":
            _write_pcd(f, points, names)
        elif kind == ".ply":
            _write_ply(f, points, names)
        elif kind in (".las", ".laz"):
            _write_las(f, points, names, compress=kind == ".laz")
        else:
            raise ValueError(f"{path}: cannot write format {kind!r}; use .bin, .pcd, .ply, .npy or .las")
    return path


def same_file(a: "str | Path", b: "str | Path") -> bool:
    """True if ``a`` and ``b`` name the same existing file (hard links and symlinks included)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def same_path(a: "str | Path", b: "str | Path") -> bool:
    """True if writing ``b`` would write ``a``: the same existing file (:func:`same_file`: hard links, symlinks) or
    the same path once resolved (``./x``, ``../dir/x``; also when neither exists yet)."""
    return same_file(a, b) or Path(a).resolve() == Path(b).resolve()


def output_name(input_path: "str | Path", suffix: str) -> str:
    """File name for the output of ``input_path`` with format ``suffix`` (``.bin``, ``.pcd``, ...): the input's
    name as it is (spaces, any letter the file system takes) with its scan suffix replaced."""
    name = Path(input_path).name
    kind = scan_suffix(name)
    stem = name[: -len(kind)] if kind and name.lower().endswith(kind) else Path(name).stem
    return stem + suffix
