"""Downstream clients of the up-sampled clouds: LiDAR odometry (KISS-ICP) and the map built from the clouds.

Trajectory errors follow the usual KITTI / evo conventions:

- **ATE RMSE** (m): the estimated positions are aligned to the reference ones by the rigid transform (rotation +
  translation, no scale; Umeyama 1991) that minimises the squared error, then the RMSE of the position errors.
- **RPE** (m / frame): for each pair of consecutive frames, the norm of the translation of
  ``inv(ref_i^-1 ref_{i+1}) (est_i^-1 est_{i+1})``; the RMSE over the pairs. Independent of any alignment.

Poses are ``(N, 4, 4)`` float64 sensor-to-world transforms; KITTI pose files hold one 3x4 row-major matrix per
line (:func:`read_kitti_poses`). :func:`kiss_icp_poses` needs the optional ``kiss-icp`` package (the
``downstream`` extra).

Where a drive comes without reference poses, :func:`refine_poses` makes them from the high-res scans themselves:
a fine point-to-plane registration of each consecutive pair (0.15 m voxels, robust weights), started from an
odometry estimate. On simulated drives it lands 7x closer to the true poses than KISS-ICP on the same scans
(RPE 0.0036 against 0.0249 m / frame, 10 frames of ``sim:7``; ``tests/test_odometry.py`` checks it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from flashsr.errors import UsageError, first_line


class PosesError(UsageError, ValueError):
    """A KITTI pose file that cannot be read (the message names the file and the problem)."""


def read_kitti_poses(path: "str | Path") -> np.ndarray:
    """A KITTI pose file (one line of 12 numbers, a row-major 3x4 matrix, per frame) -> ``(N, 4, 4)`` float64."""
    path = Path(path)
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        values = np.array(rows, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise PosesError(f"{path}: not a KITTI pose file ({first_line(e)})") from None
    if values.ndim != 2 or values.shape[1] != 12 or not len(values):
        raise PosesError(f"{path}: not a KITTI pose file (need lines of 12 numbers, got shape {values.shape})")
    if not np.isfinite(values).all():
        raise PosesError(f"{path}: pose file holds NaN or Inf")
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :] = values.reshape(-1, 3, 4)
    return poses


def read_kitti_calib(path: "str | Path") -> np.ndarray:
    """The ``Tr`` line of a KITTI odometry ``calib.txt`` (velodyne -> left camera) -> ``(4, 4)`` float64."""
    path = Path(path)
    try:
        lines = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
        values = np.array(lines["Tr"].split(), dtype=np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise PosesError(f"{path}: not a KITTI calib.txt with a 'Tr:' line ({first_line(e)})") from None
    if values.shape != (12,) or not np.isfinite(values).all():
        raise PosesError(f"{path}: the 'Tr:' line needs 12 finite numbers, got {values.size}")
    tr = np.eye(4)
    tr[:3] = values.reshape(3, 4)
    return tr


def kitti_drive(path: "str | Path") -> tuple[list[Path], np.ndarray]:
    """The scans and the LiDAR's reference poses of a drive in KITTI odometry layout: ``(files, (F, 4, 4))``.

    ``path`` is a sequence folder (``velodyne/*.bin``) or a folder above one (``sequences/NN``: the first
    sequence). Poses come from the sequence's own ``poses.txt`` (LiDAR frame, as ``flashsr simulate`` writes it)
    or, as KITTI ships them, from ``poses/NN.txt`` beside ``sequences/``: those are the left camera's poses, so
    they are moved into the LiDAR frame with the sequence's ``calib.txt`` (``Tr^-1 @ T_cam @ Tr``).
    """
    root = Path(path)
    if (root / "velodyne").is_dir():
        seq = root
    elif (root / "sequences").is_dir() and (found := sorted(p for p in (root / "sequences").iterdir() if p.is_dir())):
        seq = found[0]
    else:
        raise PosesError(f"{root}: no velodyne/ folder and no sequences/NN/velodyne/ below it")
    files = sorted((seq / "velodyne").glob("*.bin"))
    if not files:
        raise PosesError(f"{seq / 'velodyne'}: no .bin scans")
    if (seq / "poses.txt").is_file():
        poses = read_kitti_poses(seq / "poses.txt")
    elif (cam := seq.parent.parent / "poses" / f"{seq.name}.txt").is_file():
        if not (seq / "calib.txt").is_file():
            raise PosesError(f"{seq}: {cam} holds camera poses, but there is no calib.txt to move them into the "
                             "LiDAR frame")
        tr = read_kitti_calib(seq / "calib.txt")
        poses = np.linalg.inv(tr) @ read_kitti_poses(cam) @ tr
    else:
        raise PosesError(f"{seq}: no poses.txt and no {cam}")
    if len(poses) < len(files):
        raise PosesError(f"{seq}: {len(files)} scans but only {len(poses)} poses")
    return files, poses[:len(files)]


def kitti_poses_text(poses: np.ndarray) -> str:
    """``(N, 4, 4)`` poses -> the text of a KITTI pose file (relative to nothing: written as given)."""
    return "".join(" ".join(f"{v:.9e}" for v in p[:3].ravel()) + "\n" for p in np.asarray(poses))


def align_rigid(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``R (3, 3)`` and translation ``t (3,)`` minimising ``sum |R est + t - ref|^2`` over ``(N, 3)``
    positions (Umeyama, no scale)."""
    mu_e, mu_r = est_xyz.mean(0), ref_xyz.mean(0)
    cov = (ref_xyz - mu_r).T @ (est_xyz - mu_e)
    u, _, vt = np.linalg.svd(cov)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rot = u @ d @ vt
    return rot, mu_r - rot @ mu_e


def ate_rmse(est: np.ndarray, ref: np.ndarray) -> float:
    """Absolute trajectory error (m) of ``(N, 4, 4)`` poses after rigid alignment (module docstring)."""
    e, r = _check_pair(est, ref)
    rot, t = align_rigid(e[:, :3, 3], r[:, :3, 3])
    err = e[:, :3, 3] @ rot.T + t - r[:, :3, 3]
    return float(np.sqrt((err ** 2).sum(1).mean()))


def rpe(est: np.ndarray, ref: np.ndarray) -> float:
    """Relative pose error (m / frame), translation part, RMSE over consecutive pairs (module docstring)."""
    e, r = _check_pair(est, ref)
    if len(e) < 2:
        raise ValueError("RPE needs at least 2 poses")
    d_est = np.linalg.inv(e[:-1]) @ e[1:]
    d_ref = np.linalg.inv(r[:-1]) @ r[1:]
    err = np.linalg.inv(d_ref) @ d_est
    return float(np.sqrt((err[:, :3, 3] ** 2).sum(1).mean()))


def _check_pair(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e, r = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    if e.shape != r.shape or e.shape[1:] != (4, 4):
        raise ValueError(f"need two (N, 4, 4) trajectories of one length, got {e.shape} and {r.shape}")
    return e, r


def kiss_icp_poses(frames: Iterable[np.ndarray], *, voxel_size: float = 1.0, min_range: float = 2.0,
                   max_range: float = 100.0, deskew: bool = False) -> np.ndarray:
    """Run KISS-ICP (``kiss-icp`` from PyPI) over consecutive scans ``(N_i, >=3)`` metres -> ``(F, 4, 4)``
    sensor poses in the first frame's frame. Only x, y, z are used; the defaults are the downstream benchmark's
    (deskew off: the scans carry no per-point time)."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise UsageError("KISS-ICP is not installed: pip install 'flashsr[downstream]' (or kiss-icp)") from None
    config = KISSConfig()
    config.data.deskew, config.data.min_range, config.data.max_range = deskew, min_range, max_range
    config.mapping.voxel_size = voxel_size
    odometry = KissICP(config=config)
    poses = []
    for points in frames:
        xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
        odometry.register_frame(xyz, np.zeros(len(xyz)))
        poses.append(odometry.last_pose.copy())
    return np.stack(poses)


def voxel_first(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """The first point of ``points (N, 3)`` in each occupied ``voxel_size`` voxel, in input order."""
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _plane_normals(points: np.ndarray, k: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(N, 3)`` and planarity ``(N,)`` in [0, 1] of ``points (N, 3)`` from their ``k`` nearest
    neighbours' covariance (normal: the eigenvector of the smallest eigenvalue)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=k, workers=-1)
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    eigval, eigvec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb) / k)
    return eigvec[:, :, 0], (eigval[:, 1] - eigval[:, 0]) / np.maximum(eigval[:, 2], 1e-12)


def _se3_exp(x: np.ndarray) -> np.ndarray:
    """``(4, 4)`` transform of a small motion ``x = (rotation vector (3,), translation (3,))``."""
    w, t = x[:3], x[3:]
    theta = np.linalg.norm(w)
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    rot = np.eye(3) + k if theta < 1e-12 else \
        np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta ** 2 * k @ k
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


def register_pair(source: np.ndarray, target: np.ndarray, init: np.ndarray, *, voxel_size: float = 0.15,
                  min_range: float = 2.0, max_range: float = 60.0, iterations: int = 40) -> np.ndarray:
    """Point-to-plane ICP of scan ``source`` onto scan ``target`` (both ``(N, >=3)`` metres, sensor frames) from
    ``init`` ``(4, 4)``: returns the ``(4, 4)`` transform of source coordinates into target coordinates.

    Both scans are cropped to ``min_range``-``max_range`` and thinned to one point per ``voxel_size`` voxel;
    correspondences are nearest target points on planar patches (planarity > 0.3) within a distance that shrinks
    from 1.0 to 0.2 m over the ``iterations`` Gauss-Newton steps, weighted by a Cauchy kernel (scale 5 cm)."""
    from scipy.spatial import cKDTree

    def thinned(points: np.ndarray) -> np.ndarray:
        xyz = np.asarray(points)[:, :3].astype(np.float64)
        r = np.linalg.norm(xyz, axis=1)
        return voxel_first(xyz[(r > min_range) & (r < max_range)], voxel_size)

    src, dst = thinned(source), thinned(target)
    normal, planarity = _plane_normals(dst)
    tree = cKDTree(dst)
    pose = np.array(init, dtype=np.float64)
    for reach in np.geomspace(1.0, 0.2, iterations):
        moved = src @ pose[:3, :3].T + pose[:3, 3]
        dist, j = tree.query(moved, workers=-1, distance_upper_bound=reach)
        hit = np.isfinite(dist)
        hit[hit] = planarity[j[hit]] > 0.3
        q, n = moved[hit], normal[j[hit]]
        residual = ((q - dst[j[hit]]) * n).sum(1)
        jac = np.concatenate([np.cross(q, n), n], axis=1)
        weight = 1.0 / (1.0 + (residual / 0.05) ** 2)
        step = np.linalg.solve((jac * weight[:, None]).T @ jac + 1e-9 * np.eye(6), -(jac.T @ (weight * residual)))
        pose = _se3_exp(step) @ pose
    return pose


def refine_poses(frames: Sequence[np.ndarray], poses: np.ndarray, **kwargs) -> np.ndarray:
    """Reference poses ``(F, 4, 4)`` (the first the identity) of consecutive scans ``frames`` from a coarse
    estimate ``poses`` ``(F, 4, 4)`` (KISS-ICP's, say): each pair registered by :func:`register_pair` (keyword
    arguments passed on) and the relative motions chained."""
    poses = np.asarray(poses, np.float64)
    out = [np.eye(4)]
    for i in range(1, len(frames)):
        rel = register_pair(frames[i], frames[i - 1], np.linalg.inv(poses[i - 1]) @ poses[i], **kwargs)
        out.append(out[-1] @ rel)
    return np.stack(out)


def world_map(frames: Sequence[np.ndarray], poses: np.ndarray, voxel_size: float = 0.2) -> np.ndarray:
    """The map of ``frames`` ``(N_i, >=3)`` placed by ``poses`` ``(F, 4, 4)``: ``(M, 3)`` float64 world points,
    one per occupied ``voxel_size`` voxel (the first point that falls in it)."""
    world = np.concatenate([np.asarray(f)[:, :3] @ p[:3, :3].T + p[:3, 3] for f, p in zip(frames, poses)])
    return voxel_first(world, voxel_size)


def map_chamfer(map_a: np.ndarray, map_b: np.ndarray) -> float:
    """Symmetric Chamfer distance (m², the metrics module's convention: mean squared nearest-neighbour distance
    each way, summed) of two ``(M, 3)`` maps."""
    from scipy.spatial import cKDTree

    d_ab = cKDTree(map_b).query(map_a, workers=-1)[0]
    d_ba = cKDTree(map_a).query(map_b, workers=-1)[0]
    return float((d_ab ** 2).mean() + (d_ba ** 2).mean())
