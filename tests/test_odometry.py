"""Trajectory errors and the KISS-ICP client of the downstream benchmark (flashsr.odometry)."""
import numpy as np
import pytest

from flashsr.odometry import (PosesError, align_rigid, ate_rmse, kiss_icp_poses, kitti_drive, kitti_poses_text,
                              map_chamfer,
                              read_kitti_poses, refine_poses, register_pair, rpe, world_map)


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    out[:, :3, 3] = np.cumsum(rng.normal([1, 0, 0], 0.1, (n, 3)), axis=0)
    return out


def test_ate_is_invariant_to_a_rigid_motion_and_rpe_matches_the_slow_formula():
    ref = _poses(30, 0)
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    moved = ref.copy()
    moved[:, :3, :3] = rot @ ref[:, :3, :3]
    moved[:, :3, 3] = ref[:, :3, 3] @ rot.T + [5, -2, 1]
    assert ate_rmse(moved, ref) < 1e-9 and rpe(moved, ref) < 1e-9
    noisy = ref.copy()
    noisy[:, :3, 3] += np.random.default_rng(1).normal(0, 0.05, (30, 3))
    slow = [np.linalg.norm((np.linalg.inv(np.linalg.inv(ref[i]) @ ref[i + 1])
                            @ (np.linalg.inv(noisy[i]) @ noisy[i + 1]))[:3, 3]) for i in range(29)]
    assert rpe(noisy, ref) == pytest.approx(np.sqrt(np.mean(np.square(slow))))
    r, t = align_rigid(noisy[:, :3, 3], ref[:, :3, 3])
    assert ate_rmse(noisy, ref) == pytest.approx(np.sqrt(np.mean(np.sum((noisy[:, :3, 3] @ r.T + t
                                                                          - ref[:, :3, 3]) ** 2, 1))))
    assert 0.0 < ate_rmse(noisy, ref) < 0.1


def test_kitti_pose_files_round_trip_and_bad_ones_name_the_file(tmp_path):
    ref = _poses(5, 2)
    (tmp_path / "poses.txt").write_text(kitti_poses_text(ref))
    assert np.allclose(read_kitti_poses(tmp_path / "poses.txt"), ref)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(PosesError, match="bad.txt"):
        read_kitti_poses(tmp_path / "bad.txt")


def test_kiss_icp_follows_a_real_drive_and_the_map_of_a_cloud_is_itself(real_data):
    pytest.importorskip("kiss_icp", reason="kiss-icp (the downstream extra) is not installed")
    from flashsr.io import read_scan

    frames = [read_scan(p) for p in sorted((real_data / "kitti-hdl64").glob("kitti_raw_seqA_*.bin"))[:3]]
    poses = kiss_icp_poses(frames)
    assert poses.shape == (3, 4, 4) and np.allclose(poses[0], np.eye(4))
    step = np.linalg.norm(poses[2, :3, 3] - poses[1, :3, 3])
    assert 0.01 < step < 3.0  # this drive moves 0.07 m per frame (10 Hz)
    m = world_map(frames[:1], poses[:1])
    assert map_chamfer(m, m) == 0.0


def test_fine_registration_recovers_a_simulated_motion_from_a_poor_start():
    """register_pair lands within 2 cm and 0.1 deg of the simulator's true motion from a start 0.4 m and 2 deg
    off (KISS-ICP on these scans is off by about 2.5 cm per frame); refine_poses chains the pairs."""
    from flashsr.simulate import Simulator
    from flashsr.simulate.scene import SceneConfig, generate_scene

    sim = Simulator("vlp16-x4", generate_scene(SceneConfig(), 7, 0, 3), seed=7)
    scans = [sim.scan(f) for f in range(3)]
    truth = np.stack([np.linalg.inv(scans[0].pose) @ s.pose for s in scans])
    rel = np.linalg.inv(truth[0]) @ truth[1]
    start = rel.copy()
    yaw = np.radians(2.0)
    start[:3, :3] = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]) @ rel[:3, :3]
    start[:3, 3] += [0.4, -0.1, 0.05]
    est = register_pair(scans[1].points, scans[0].points, start)
    err = np.linalg.inv(rel) @ est
    assert np.linalg.norm(err[:3, 3]) < 0.02
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 0.1
    rough = truth.copy()
    rough[:, :3, 3] += [[0, 0, 0], [0.3, 0.0, 0.0], [0.5, 0.1, 0.0]]
    refined = refine_poses([s.points for s in scans], rough)
    assert np.allclose(refined[0], np.eye(4)) and rpe(refined, truth) < 0.02 < rpe(rough, truth)


def test_kitti_odometry_layout_gives_lidar_poses_from_the_camera_poses_and_calib(tmp_path):
    """KITTI ships the left camera's poses in poses/NN.txt; kitti_drive moves them into the LiDAR frame with
    calib.txt's Tr (a sequence's own poses.txt, as flashsr simulate writes it, is already in the LiDAR frame)."""
    lidar = _poses(4, 3)
    tr = np.eye(4)
    tr[:3, :3] = [[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]  # KITTI's axes: x right, y down, z forward
    tr[:3, 3] = [-0.004, -0.076, -0.272]
    seq = tmp_path / "dataset" / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for i in range(4):
        np.zeros((5, 4), np.float32).tofile(seq / "velodyne" / f"{i:06d}.bin")
    (tmp_path / "dataset" / "poses").mkdir()
    (tmp_path / "dataset" / "poses" / "00.txt").write_text(kitti_poses_text(tr @ lidar @ np.linalg.inv(tr)))
    with pytest.raises(PosesError, match="calib.txt"):
        kitti_drive(tmp_path / "dataset")
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " +
                                   " ".join(f"{v:.9e}" for v in tr[:3].ravel()) + "\n")
    files, poses = kitti_drive(tmp_path / "dataset")
    assert [f.name for f in files] == [f"{i:06d}.bin" for i in range(4)]
    assert np.allclose(poses, lidar, atol=1e-8)
    (seq / "poses.txt").write_text(kitti_poses_text(lidar[:2]))
    with pytest.raises(PosesError, match="4 scans but only 2 poses"):
        kitti_drive(seq)
