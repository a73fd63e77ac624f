"""Vectorised analytic ray casting against batches of unit primitives.

Everything here works in the *sensor-centred frame*: the world moved so that the sensor origin is at 0 and turned
so that the ego heading is +x, with z measured up from the (sloped) road, whose surface is at ``z = Street.road_z``.
Rays are ``origin[row] + t * dir[row, col]`` where ``t`` is the range in metres (directions come from unit
sensor-frame rays through a linear map, so ``t`` keeps its meaning).

The ground (curved road, raised sidewalks/yards and kerb faces, :class:`Street`) is intersected densely for all
rays that point down.
Primitives are cast in two stages, both vectorised over rays:

1. *culling*: each primitive's bounding footprint gives a conservative elevation/azimuth window, i.e. a block of
   rows x columns of the range image; the blocks of all primitives of one shape become one flat array of
   (ray, primitive) pairs;
2. *intersection*: the pairs are moved into each primitive's unit frame and intersected with the unit shape
   (slab test for boxes, quadratics for cylinders and spheres, half-space clipping for convex templates). The
   nearest hit per ray wins (``np.minimum.at``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flashsr.simulate.scene import BOX, CYLINDER, SPHERE, TEMPLATES

TWO_PI = 2 * np.pi


@dataclass
class Rays:
    """One scan's rays, rows sorted by ascending nominal elevation.

    Attributes:
        origins: ``(3, H)`` float32 metres, emitter position per row.
        dirs: ``(3, H * W)`` float32, direction per ray (row-major ``row * W + col``); unit in the sensor frame.
        row_elev: ``(H,)`` float64 nominal elevation per row, radians, ascending.
        col_az: ``(W,)`` float64 nominal azimuth per column in ``[0, 2 pi)``.
        margin_el, margin_az: radians; the largest deviation of any ray's actual elevation / azimuth from its
            row's / column's nominal value (jitter, tilt and slope), used to keep culling conservative.
        offsets: optional ``(3, H * W)`` float32 metres added to the row's origin per ray (the sensor moving
            during the sweep); None: every ray of a row starts at the row's origin.
    """

    origins: np.ndarray
    dirs: np.ndarray
    row_elev: np.ndarray
    col_az: np.ndarray
    margin_el: float
    margin_az: float
    offsets: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.row_elev), len(self.col_az)

    def ray_origins(self, ray: np.ndarray, row: np.ndarray | None = None) -> np.ndarray:
        """Origins ``(3, n)`` float32 of the rays with flat indices ``ray`` (``row``: their rows, if known)."""
        if self.offsets is None:
            return self.origins.take(ray // self.shape[1] if row is None else row, axis=1)
        if "_full" not in self.__dict__:  # every ray's own origin, made once
            self.__dict__["_full"] = np.repeat(self.origins, self.shape[1], axis=1) + self.offsets
        return self.__dict__["_full"].take(ray, axis=1)

    @classmethod
    def build(cls, origins: np.ndarray, dirs: np.ndarray, row_elev: np.ndarray, col_az: np.ndarray,
              offsets: np.ndarray | None = None) -> "Rays":
        """From ``origins (H, 3)`` and ``dirs (H, W, 3)`` (any float dtype), the nominal angles and optional
        per-ray origin ``offsets (H, W, 3)``."""
        flat = np.ascontiguousarray(dirs.reshape(-1, 3).T, np.float32)
        h, w = dirs.shape[:2]
        el = np.arctan2(flat[2], np.hypot(flat[0], flat[1])).reshape(h, w)
        az = np.arctan2(flat[1], flat[0]).reshape(h, w)
        d_az = np.mod(az - col_az[None, :] + np.pi, TWO_PI) - np.pi
        off = None if offsets is None else np.ascontiguousarray(offsets.reshape(-1, 3).T, np.float32)
        return cls(np.ascontiguousarray(origins.T, np.float32), flat, row_elev, np.mod(col_az, TWO_PI),
                   float(np.abs(el - row_elev[:, None]).max()), float(np.abs(d_az).max()), off)


def angular_bounds(center: np.ndarray, half: np.ndarray, yaw: np.ndarray, pad: float) -> tuple[np.ndarray, ...]:
    """Conservative view window of upright boxes seen from the origin.

    Args:
        center, half: ``(P, 3)`` metres; yaw: ``(P,)`` radians; pad: metres added on every side (emitter offsets).

    Returns:
        ``el_lo, el_hi, az_lo, az_hi, d_min`` each ``(P,)``: elevation limits, azimuth interval (``az_hi - az_lo``
        in ``[0, 2 pi]``, ``2 pi`` when the origin is over the footprint) in radians, nearest footprint distance m.
    """
    hx, hy = half[:, 0] + pad, half[:, 1] + pad
    c, s = np.cos(yaw), np.sin(yaw)
    px, py = center[:, 0], center[:, 1]
    qx, qy = np.abs(c * px + s * py), np.abs(-s * px + c * py)  # origin in box coordinates (by symmetry)
    d_min = np.hypot(np.maximum(qx - hx, 0), np.maximum(qy - hy, 0))
    ux, uy = np.array([1.0, 1.0, -1.0, -1.0]), np.array([1.0, -1.0, 1.0, -1.0])
    cx = px[:, None] + c[:, None] * hx[:, None] * ux - s[:, None] * hy[:, None] * uy
    cy = py[:, None] + s[:, None] * hx[:, None] * ux + c[:, None] * hy[:, None] * uy
    d_max = np.hypot(cx, cy).max(axis=1)
    z0, z1 = center[:, 2] - half[:, 2] - pad, center[:, 2] + half[:, 2] + pad
    el_hi = np.arctan2(z1, np.where(z1 > 0, d_min, d_max))
    el_lo = np.arctan2(z0, np.where(z0 < 0, d_min, d_max))
    mid = np.arctan2(py, px)
    rel = np.angle(np.exp(1j * (np.arctan2(cy, cx) - mid[:, None])))
    az_lo, az_hi = mid + rel.min(axis=1), mid + rel.max(axis=1)
    inside = d_min <= 0
    az_lo[inside], az_hi[inside] = 0.0, TWO_PI
    return el_lo, el_hi, az_lo, az_hi, d_min


def candidate_pairs(rays: Rays, el_lo: np.ndarray, el_hi: np.ndarray, az_lo: np.ndarray,
                    az_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (primitive, ray) pairs whose ray lies in the primitive's view window.

    Returns ``(prim, row, ray)``: ``(n,)`` int arrays, index into the windows, sorted row and flat ray index.
    """
    h, w = rays.shape
    order = np.argsort(rays.col_az, kind="stable")
    az_sorted = rays.col_az[order]
    r0 = np.searchsorted(rays.row_elev, el_lo - rays.margin_el, side="left")
    r1 = np.searchsorted(rays.row_elev, el_hi + rays.margin_el, side="right")
    lo = np.mod(az_lo - rays.margin_az, TWO_PI)
    span = az_hi - az_lo + 2 * rays.margin_az
    k0 = np.searchsorted(az_sorted, lo, side="left")
    k1 = np.searchsorted(np.concatenate([az_sorted, az_sorted + TWO_PI]), lo + span, side="right")
    full = span >= TWO_PI
    k0[full], k1[full] = 0, w
    n_rows, n_cols = np.maximum(r1 - r0, 0), np.maximum(k1 - k0, 0)
    # one segment per (primitive, row): a run of consecutive columns in azimuth order
    seg_prim = np.repeat(np.arange(len(n_rows), dtype=np.int32), n_rows)
    first = np.cumsum(n_rows) - n_rows
    seg_row = (r0[seg_prim] + np.arange(len(seg_prim)) - first[seg_prim]).astype(np.int32)
    seg_len = n_cols[seg_prim]
    start = np.cumsum(seg_len) - seg_len
    total = int(seg_len.sum())
    k = np.arange(total, dtype=np.int32) + np.repeat((k0[seg_prim] - start).astype(np.int32), seg_len)
    k[k >= w] -= w  # windows that wrap past 2 pi
    row = np.repeat(seg_row, seg_len)
    col = k if np.array_equal(order, np.arange(w)) else order[k].astype(np.int32)
    return np.repeat(seg_prim, seg_len), row, row * w + col


# --- unit-shape kernels: local origins o = (ox, oy, oz), directions d; return entry and exit t ----------------

def _slab(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit t of the slab ``|o + t d| <= 1`` (``d = 0``: +-inf inside the slab, a miss outside)."""
    inv = 1.0 / d
    t1, t2 = (-1.0 - o) * inv, (1.0 - o) * inv
    return np.minimum(t1, t2), np.maximum(t1, t2)


def _box(o, d):
    lo_x, hi_x = _slab(o[0], d[0])
    lo_y, hi_y = _slab(o[1], d[1])
    lo_z, hi_z = _slab(o[2], d[2])
    return np.maximum(np.maximum(lo_x, lo_y), lo_z), np.minimum(np.minimum(hi_x, hi_y), hi_z)


def _quadratic(a, b, c):
    """Roots of ``a t^2 + 2 b t + c`` (entry, exit); ``(inf, -inf)`` when there are none."""
    disc = b * b - a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = (-b - root) / a, (-b + root) / a
    miss = disc < 0
    t0[miss], t1[miss] = np.inf, -np.inf
    return t0, t1


def _cylinder(o, d):
    t0, t1 = _quadratic(d[0] * d[0] + d[1] * d[1], o[0] * d[0] + o[1] * d[1], o[0] * o[0] + o[1] * o[1] - 1.0)
    lo_z, hi_z = _slab(o[2], d[2])
    return np.maximum(t0, lo_z), np.minimum(t1, hi_z)


def _sphere(o, d):
    return _quadratic(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], o[0] * d[0] + o[1] * d[1] + o[2] * d[2],
                      o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - 1.0)


def _template(planes: np.ndarray):
    """Kernel for a convex template given as half-spaces ``n . p <= off`` (rows ``nx, ny, nz, off``)."""
    def kernel(o, d):
        t_in = np.full(o[0].shape, -np.inf, dtype=o[0].dtype)
        t_out = np.full(o[0].shape, np.inf, dtype=o[0].dtype)
        for nx, ny, nz, off in planes.astype(o[0].dtype):
            den = nx * d[0] + ny * d[1] + nz * d[2]
            q = (off - (nx * o[0] + ny * o[1] + nz * o[2])) / den
            np.maximum(t_in, q, out=t_in, where=den < 0)
            np.minimum(t_out, q, out=t_out, where=den >= 0)  # den == 0: +-inf keeps/kills parallel rays
        return t_in, t_out
    return kernel


KERNELS = {BOX: _box, CYLINDER: _cylinder, SPHERE: _sphere, **{k: _template(p) for k, p in TEMPLATES.items()}}


def local_normals(shape: int, p: np.ndarray) -> np.ndarray:
    """Outward normal ``(3, n)`` (not normalised) of unit shape ``shape`` at surface points ``p (3, n)``."""
    if shape == SPHERE:
        return p.copy()
    if shape == CYLINDER:
        cap = np.abs(p[2]) > np.hypot(p[0], p[1])
        return np.stack([np.where(cap, 0, p[0]), np.where(cap, 0, p[1]), np.where(cap, np.sign(p[2]), 0)])
    if shape == BOX:  # the face is the axis where |p| reaches 1
        a = np.abs(p)
        on_x, on_y = (a[0] >= a[1]) & (a[0] >= a[2]), a[1] >= a[2]
        return np.stack([np.where(on_x, np.sign(p[0]), 0), np.where(~on_x & on_y, np.sign(p[1]), 0),
                         np.where(~on_x & ~on_y, np.sign(p[2]), 0)]).astype(p.dtype)
    planes = TEMPLATES[shape]
    face = np.argmax(planes[:, :3] @ p - planes[:, 3:], axis=0)
    return planes[face, :3].T.astype(p.dtype)


@dataclass
class Primitives:
    """Primitives in the sensor-centred street frame (one scan), ``P`` of them.

    ``center``, ``half`` ``(P, 3)`` metres, ``yaw`` ``(P,)`` radians, ``shape`` ``(P,)`` int; ``mean_free_path``
    ``(P,)`` metres (> 0: a volume such as a tree canopy that returns from a random depth and lets rays through
    when they leave it first); ``pass_prob`` ``(P,)`` chance that a ray passes a porous surface (fences).
    """

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    shape: np.ndarray
    mean_free_path: np.ndarray
    pass_prob: np.ndarray

    def __post_init__(self) -> None:
        # street -> unit frame: x_l = a00 x + a01 y + b0, y_l = a10 x + a11 y + b1, z_l = a22 z + b2
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        inv = 1.0 / self.half
        a00, a01, a10, a11, a22 = inv[:, 0] * c, inv[:, 0] * s, -inv[:, 1] * s, inv[:, 1] * c, inv[:, 2]
        cx, cy, cz = self.center.T
        self._affine = np.array([a00, a01, a10, a11, a22, -(a00 * cx + a01 * cy), -(a10 * cx + a11 * cy),
                                 -a22 * cz], dtype=np.float32)

    def to_local(self, idx: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[tuple, tuple]:
        """Ray origins/directions ``(3, n)`` float32 into the unit frames of primitives ``idx (n,)``, as
        ``(x, y, z)`` tuples of ``(n,)`` arrays."""
        a00, a01, a10, a11, a22, b0, b1, b2 = self._affine[:, idx]
        ol = (a00 * o[0] + a01 * o[1] + b0, a10 * o[0] + a11 * o[1] + b1, a22 * o[2] + b2)
        dl = (a00 * d[0] + a01 * d[1], a10 * d[0] + a11 * d[1], a22 * d[2])
        return ol, dl

    def to_street(self, idx: np.ndarray, n_local: np.ndarray) -> np.ndarray:
        """Local normals ``(3, n)`` -> unit normals in the street frame ``(3, n)`` float32 (the transpose of the
        linear part of :meth:`to_local` maps gradients back)."""
        a00, a01, a10, a11, a22 = self._affine[:5, idx]
        out = np.stack([a00 * n_local[0] + a10 * n_local[1], a01 * n_local[0] + a11 * n_local[1], a22 * n_local[2]])
        return out / np.linalg.norm(out, axis=0)


@dataclass
class Street:
    """The ground in the sensor-centred frame, for a street whose centre line is a circular arc.

    The centre line is a circle around ``center`` ``(2,)`` with signed ``radius`` (> 0: the street turns left); a
    point's lateral offset is ``u = radius - sign(radius) * |p - center|`` (positive to the left). The road
    (``z = road_z``) covers ``|u| < half_width`` and the cross streets, strips ``cross_half`` wide on each side of
    the rays from the centre along the unit directions ``cross_dirs`` ``(C, 2)``; everywhere else the ground is
    raised by ``curb`` (sidewalks, yards) with vertical kerb faces at the road edges. Metres.

    ``crown`` (metres, >= 0) gives the street a cambered (crowned) surface: ``z = road_z - crown * (u /
    half_width) ** 2`` on the street, so it drains to the gutters, which (and the cross streets beyond them) lie
    ``crown`` below the centre line; 0 keeps the road flat.
    """

    road_z: float
    center: np.ndarray
    radius: float
    half_width: float
    curb: float
    cross_dirs: np.ndarray
    cross_half: float
    crown: float = 0.0

    def road_height(self, u: np.ndarray) -> np.ndarray:
        """Road surface height ``z`` ``(n,)`` at lateral offsets ``u`` (metres; also valid on cross streets)."""
        return self.road_z - self.crown * np.minimum(np.square(u / self.half_width), 1.0)

    def _crowned(self, o: np.ndarray, d: np.ndarray, t_flat: np.ndarray) -> np.ndarray:
        """Range ``(n,)`` at which rays ``o, d`` ``(3, n)`` meet the crowned road surface, starting from their
        hit ``t_flat`` on the flat plane ``z = road_z`` (the surface lies between it and ``road_z - crown``):
        safeguarded Newton steps on ``o_z + t d_z - road_height(u(t))``, kept inside that bracket."""
        t_low = (np.float32(self.road_z - self.crown) - o[2]) / d[2]
        t = t_flat.copy()
        sign = np.float32(np.sign(self.radius))
        for _ in range(3):
            px, py = o[0] + t * d[0] - self.center[0], o[1] + t * d[1] - self.center[1]
            dist = np.maximum(np.hypot(px, py), 1e-6)
            u = self.radius - sign * dist
            inside = np.abs(u) < self.half_width
            du_dt = -sign * (px * d[0] + py * d[1]) / dist
            f = o[2] + t * d[2] - self.road_height(u)
            slope = d[2] + np.where(inside, 2 * self.crown * u / self.half_width ** 2 * du_dt, 0.0)
            t = np.clip(t - f / np.minimum(slope, 0.5 * d[2]), t_flat, t_low)
        return t.astype(np.float32)

    def road_normal(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Unit upward normal ``(3, n)`` float32 of the road surface at points ``(px, py)``."""
        rx, ry = px - self.center[0], py - self.center[1]
        dist = np.maximum(np.hypot(rx, ry), 1e-6)
        u = self.radius - np.sign(self.radius) * dist
        dz_du = np.where(np.abs(u) < self.half_width, -2 * self.crown * u / self.half_width ** 2, 0.0)
        # grad u = -sign(radius) * (rx, ry) / dist
        gx, gy = dz_du * -np.sign(self.radius) * rx / dist, dz_du * -np.sign(self.radius) * ry / dist
        n = np.stack([-gx, -gy, np.ones_like(gx)])
        return (n / np.linalg.norm(n, axis=0)).astype(np.float32)

    def lateral(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Lateral offset ``u`` ``(n,)`` of points from the centre line, metres (positive to the left)."""
        return self.radius - np.sign(self.radius) * np.hypot(px - self.center[0], py - self.center[1])

    def along(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Arc length ``(n,)`` along the centre line from the sensor to each point's foot, metres."""
        ax, ay = -self.center
        bx, by = px - self.center[0], py - self.center[1]
        return self.radius * np.arctan2(ax * by - ay * bx, ax * bx + ay * by)

    def cross_offset(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Distance ``(n,)`` from each point to the nearest cross-street centre line (inf without one), metres."""
        rx, ry = (px - self.center[0])[:, None], (py - self.center[1])[:, None]
        nx, ny = self.cross_dirs[:, 0], self.cross_dirs[:, 1]
        offset = np.where(rx * nx + ry * ny > 0, np.abs(rx * ny - ry * nx), np.inf)
        return offset.min(axis=1, initial=np.inf)

    def in_road(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: the points lie on the road (the street itself or a cross street)."""
        road = np.abs(self.lateral(px, py)) < self.half_width
        off = np.flatnonzero(~road)
        road[off] = self.cross_offset(px[off], py[off]) < self.cross_half
        return road


# ids of ground and fixed-obstacle hits in Hits.prim (primitives use 0..P-1, -1 = no hit)
ROAD, RAISED, CURB, BLOCKED = -2, -3, -4, -5


def cast_ground(rays: Rays, street: Street, max_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest ground hit per ray: ``t`` ``(H*W,)`` float32 (``max_range`` where none), ground id ``(H*W,)``
    (ROAD, RAISED, CURB or -1) and unit normal ``(3, H*W)`` float32.

    A falling ray meets the raised level first: if it is over raised ground there, that is the hit; if it is over
    the road at both levels it hits the road; otherwise it crossed a kerb face in between, which is solved for
    those few rays only (a ray that leaves and re-enters the road between the two levels, a few centimetres, is
    treated as staying on it).
    """
    h, w = rays.shape
    n = h * w
    t_all = np.full(n, max_range, np.float32)
    kind_all = np.full(n, -1)
    normal = np.zeros((3, n), np.float32)
    down = np.flatnonzero(rays.dirs[2] < 0)  # the ground is below the sensor
    o = rays.ray_origins(down)
    d = rays.dirs[:, down]
    z_lo, z_hi = np.float32(street.road_z), np.float32(street.road_z + street.curb)
    t_hi, t_lo = (z_hi - o[2]) / d[2], (z_lo - o[2]) / d[2]
    road_hi = street.in_road(o[0] + t_hi * d[0], o[1] + t_hi * d[1])
    if street.crown > 0:  # the road surface lies below z_lo away from the centre line
        on = np.flatnonzero(road_hi)
        t_lo[on] = street._crowned(o[:, on], d[:, on], t_lo[on])
    road_lo = road_hi.copy()
    road_lo[road_hi] = street.in_road(o[0, road_hi] + t_lo[road_hi] * d[0, road_hi],
                                      o[1, road_hi] + t_lo[road_hi] * d[1, road_hi])
    t = np.where(road_lo, t_lo, t_hi)
    kind = np.where(road_lo, ROAD, RAISED)
    nx, ny, nz = np.zeros(len(down), np.float32), np.zeros(len(down), np.float32), np.ones(len(down), np.float32)
    if street.crown > 0:
        on = np.flatnonzero(road_lo)
        nx[on], ny[on], nz[on] = street.road_normal(o[0, on] + t[on] * d[0, on], o[1, on] + t[on] * d[1, on])
    kerb = np.flatnonzero(road_hi & ~road_lo)
    t_k, nx[kerb], ny[kerb] = _kerb_faces(o[:, kerb].astype(np.float64), d[:, kerb].astype(np.float64), street,
                                          t_hi[kerb].astype(np.float64), t_lo[kerb].astype(np.float64))
    t[kerb], kind[kerb], nz[kerb] = t_k, CURB, 0.0
    ok = (t > 0) & (t < max_range)
    hit = down[ok]
    t_all[hit], kind_all[hit] = t[ok], kind[ok]
    normal[0, hit], normal[1, hit], normal[2, hit] = nx[ok], ny[ok], nz[ok]
    return t_all, kind_all, normal


def _kerb_faces(o: np.ndarray, d: np.ndarray, street: Street, t_from: np.ndarray,
                t_to: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First kerb face crossed by rays ``o, d`` ``(3, n)`` between ``t_from`` and ``t_to``: ``t`` and the
    horizontal unit normal ``(nx, ny)``, each ``(n,)`` (``t_to`` and a zero normal where none is found)."""
    best, nx, ny = t_to.copy(), np.zeros(len(t_to)), np.zeros(len(t_to))

    def offer(t: np.ndarray, ok: np.ndarray, normal: tuple) -> None:
        win = ok & (t >= t_from) & (t < best)
        best[win] = t[win]
        nx[win], ny[win] = (np.broadcast_to(c, t.shape)[win] for c in normal)

    rx, ry = o[0] - street.center[0], o[1] - street.center[1]
    a, b = d[0] * d[0] + d[1] * d[1], rx * d[0] + ry * d[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        for edge in (-1.0, 1.0):  # kerbs along the street: circles around the centre
            r_kerb = abs(street.radius) - np.sign(street.radius) * edge * street.half_width
            disc = np.sqrt(b * b - a * (rx * rx + ry * ry - r_kerb * r_kerb))
            for t in ((-b - disc) / a, (-b + disc) / a):
                px, py = rx + t * d[0], ry + t * d[1]
                ok = street.cross_offset(px + street.center[0], py + street.center[1]) >= street.cross_half
                offer(t, ok, (px / r_kerb, py / r_kerb))
        for cx, cy in street.cross_dirs:  # kerbs of cross streets: planes parallel to their centre lines
            tau_o, tau_d = rx * cy - ry * cx, d[0] * cy - d[1] * cx
            for edge in (-1.0, 1.0):
                t = (edge * street.cross_half - tau_o) / tau_d
                px, py = o[0] + t * d[0], o[1] + t * d[1]
                ok = np.abs(street.lateral(px, py)) >= street.half_width
                ok &= (px - street.center[0]) * cx + (py - street.center[1]) * cy > 0
                offer(t, ok, (cy, -cx))
    return best, nx, ny


@dataclass
class Hits:
    """Nearest hit per ray: ``t`` ``(H*W,)`` float32 metres (inf = none), ``prim`` ``(H*W,)`` int64 index into the
    primitives (-1 none, BLOCKED, or a ground id ROAD / RAISED / CURB), ``normal`` ``(3, H*W)`` float32 unit
    (street frame) and ``local`` ``(3, H*W)`` float32 hit point in the primitive's unit frame (0 off primitives)."""

    t: np.ndarray
    prim: np.ndarray
    normal: np.ndarray
    local: np.ndarray


DISTANCE_BANDS = (6.0, 10.0, 15.0, 25.0, 40.0)  # cast nearest band first, so that occluded pairs are skipped


def _offset_span(rays: Rays, az_lo: np.ndarray, az_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per window ``[az_lo, az_hi]`` (radians, ``(P,)``): the middle ``(P, 3)`` of the box that holds the origin
    offsets of every ray in the columns it spans and that box's half-diagonal ``(P,)`` (metres)."""
    h, w = rays.shape
    per = rays.offsets.reshape(3, h, w)
    order = np.argsort(rays.col_az, kind="stable")
    lo_col, hi_col = (np.concatenate([v[:, order]] * 2, axis=1).astype(np.float64)  # doubled: wrapped windows
                      for v in (per.min(axis=1), per.max(axis=1)))
    az_sorted = rays.col_az[order]
    lo = np.mod(az_lo - rays.margin_az, TWO_PI)
    span = np.minimum(az_hi - az_lo + 2 * rays.margin_az, TWO_PI)
    k0 = np.searchsorted(az_sorted, lo, side="left")
    k1 = np.searchsorted(np.concatenate([az_sorted, az_sorted + TWO_PI]), lo + span, side="right")
    k0 = np.clip(k0 - 1, 0, 2 * w - 1)  # one column more on each side
    k1 = np.clip(np.maximum(k1 + 1, k0 + 1), 1, 2 * w)
    full = span >= TWO_PI - 1e-9
    k0[full], k1[full] = 0, w
    mins, maxs = [lo_col], [hi_col]  # sparse tables: level j holds min / max over 2^j columns
    while (1 << len(mins)) <= w:
        j = 1 << (len(mins) - 1)
        mins.append(np.minimum(mins[-1][:, :-j], mins[-1][:, j:]))
        maxs.append(np.maximum(maxs[-1][:, :-j], maxs[-1][:, j:]))
    length = np.minimum(k1 - k0, w)
    level = np.floor(np.log2(np.maximum(length, 1))).astype(int)
    lo_v = np.empty((3, len(k0)))
    hi_v = np.empty((3, len(k0)))
    for j in np.unique(level):
        m = np.flatnonzero(level == j)
        a, b = k0[m], k0[m] + length[m] - (1 << j)
        lo_v[:, m] = np.minimum(mins[j][:, a], mins[j][:, b])
        hi_v[:, m] = np.maximum(maxs[j][:, a], maxs[j][:, b])
    return ((lo_v + hi_v) / 2).T, np.linalg.norm(hi_v - lo_v, axis=0) / 2 + 1e-3


def cast(rays: Rays, prims: Primitives, street: Street, max_range: float, rng: np.random.Generator,
         pad: float, blocked: np.ndarray | None = None) -> Hits:
    """Nearest hit of every ray with the ground and the primitives, up to ``max_range`` metres.

    ``pad`` (metres) enlarges each footprint for culling (use the largest emitter offset plus a margin; per-ray
    origin ``rays.offsets`` are accounted for here); ``rng`` draws the canopy depths and fence pass-throughs.
    ``blocked`` ``(H*W,)`` optionally gives ranges of fixed obstacles (the ego body; inf where none): those rays
    report prim ``BLOCKED``.
    """
    h, w = rays.shape
    best, prim, normal = cast_ground(rays, street, max_range)
    if blocked is not None:
        mine = blocked < best
        best[mine], prim[mine] = blocked[mine], BLOCKED
    el_lo, el_hi, az_lo, az_hi, d_min = angular_bounds(prims.center, prims.half, prims.yaw, pad)
    if rays.offsets is not None and len(prims.center):
        # rays start from moved origins: cull each primitive from the middle of the origins of the columns its
        # window spans, with its footprint padded by their spread (so thin poles keep tight windows)
        reach = float(np.linalg.norm(rays.offsets, axis=0).max())
        _, _, a_lo, a_hi, _ = angular_bounds(prims.center, prims.half, prims.yaw, pad + reach)  # every column
        ref, spread = _offset_span(rays, a_lo, a_hi)  # that may see it
        el_lo, el_hi, az_lo, az_hi, d_min = angular_bounds(prims.center - ref, prims.half, prims.yaw, pad + spread)
    near = (d_min < max_range) & (el_hi >= rays.row_elev[0] - rays.margin_el) & \
        (el_lo <= rays.row_elev[-1] + rays.margin_el)
    band = np.searchsorted(np.asarray(DISTANCE_BANDS), d_min)
    found = []
    for b in range(len(DISTANCE_BANDS) + 1):
        for shape in np.unique(prims.shape[near & (band == b)]):
            ids = np.flatnonzero(near & (band == b) & (prims.shape == shape))
            found.append(_cast_group(rays, prims, int(shape), ids, (el_lo, el_hi, az_lo, az_hi), d_min, best, rng))
    for idx, ray, t in found:
        win = t == best[ray]
        prim[ray[win]] = idx[win]
    best[prim == -1] = np.inf
    local = _surface_points(rays, prims, prim, best, normal)
    return Hits(best, prim, normal, local)


def _surface_points(rays: Rays, prims: Primitives, prim: np.ndarray, t: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Unit-frame hit points ``(3, H*W)`` of the rays that hit primitives (0 elsewhere); writes those rays' street
    normals into ``normal`` ``(3, H*W)``."""
    local = np.zeros_like(normal)
    hit = np.flatnonzero(prim >= 0)
    shape = prims.shape[prim[hit]]
    for s in np.unique(shape):
        r = hit[shape == s]
        p = prim[r]
        ol, dl = prims.to_local(p, rays.ray_origins(r), rays.dirs.take(r, axis=1))
        local[:, r] = pts = np.stack([ol[k] + t[r] * dl[k] for k in range(3)])
        normal[:, r] = prims.to_street(p, local_normals(int(s), pts))
    return local


def _cast_group(rays: Rays, prims: Primitives, shape: int, ids: np.ndarray, window: tuple, d_min: np.ndarray,
                best: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersect primitives ``ids`` (all of one shape) with the rays in their view windows; lowers ``best`` in
    place and returns the improving hits as ``(prim, ray, t)``."""
    sel, row, ray = candidate_pairs(rays, *(a[ids] for a in window))
    idx = ids[sel]
    visible = d_min[idx] < best[ray]  # not behind what the ray already hit
    idx, row, ray = idx[visible], row[visible], ray[visible]
    ol, dl = prims.to_local(idx, rays.ray_origins(ray, row), rays.dirs.take(ray, axis=1))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_in, t_out = KERNELS[shape](ol, dl)
    hit = (t_in <= t_out) & (t_out > 0)
    idx, ray = idx[hit], ray[hit]
    t = _media(prims, idx, np.maximum(t_in[hit], 0), t_out[hit], rng)
    keep = t < best[ray]
    idx, ray, t = idx[keep], ray[keep], t[keep]
    np.minimum.at(best, ray, t)
    return idx, ray, t


def _media(prims: Primitives, idx: np.ndarray, t_in: np.ndarray, t_out: np.ndarray,
           rng: np.random.Generator) -> np.ndarray:
    """Range of each (ray, primitive) hit after volumes and porous surfaces: inf where the ray goes through."""
    t = t_in.copy()
    mfp = prims.mean_free_path[idx]
    vol = np.flatnonzero(mfp > 0)
    if len(vol):
        depth = t_in[vol] + rng.exponential(1.0, len(vol)).astype(np.float32) * mfp[vol]
        t[vol] = np.where(depth <= t_out[vol], depth, np.inf)
    porous = np.flatnonzero(prims.pass_prob[idx] > 0)
    if len(porous):
        t[porous[rng.random(len(porous)) < prims.pass_prob[idx[porous]]]] = np.inf
    return t
