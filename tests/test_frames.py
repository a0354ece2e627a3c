"""Pose conventions: Euler ↔ matrix ↔ quaternion agree with MuJoCo and with each other."""

from __future__ import annotations

import mujoco
import numpy as np

from common import frames


def random_rpy(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n)]
    )


def test_matrix_round_trip() -> None:
    rpy = random_rpy(200)
    np.testing.assert_allclose(frames.matrix_to_euler(frames.euler_to_matrix(rpy)), rpy, atol=1e-12)


def test_quaternion_matches_matrix_through_mujoco() -> None:
    rpy = random_rpy(50, seed=1)
    quats = frames.euler_to_quat(rpy)
    mats = frames.euler_to_matrix(rpy)
    for q, m in zip(quats, mats, strict=True):
        out = np.zeros(9)
        mujoco.mju_quat2Mat(out, q)
        np.testing.assert_allclose(out.reshape(3, 3), m, atol=1e-12)
    np.testing.assert_allclose(frames.quat_to_euler(quats), rpy, atol=1e-12)


def test_convention_is_z_y_x() -> None:
    yaw_only = frames.euler_to_matrix([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(yaw_only @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    r = frames.euler_to_matrix([0.3, -0.2, 1.1])
    rx = frames.euler_to_matrix([0.3, 0, 0])
    ry = frames.euler_to_matrix([0, -0.2, 0])
    rz = frames.euler_to_matrix([0, 0, 1.1])
    np.testing.assert_allclose(r, rz @ ry @ rx, atol=1e-12)


def test_nearest_angles() -> None:
    out = frames.nearest_angles(np.array([-3.0, 3.0]), np.array([3.0, -3.0]))
    np.testing.assert_allclose(out, [-3.0 + 2 * np.pi, 3.0 - 2 * np.pi])


def test_transfer_pose_batch() -> None:
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.normal(size=(10, 3)), random_rpy(10, seed=3) * 0.3])
    then = np.array([0.5, 0.0, 0.05, 0, 0, 0.2])
    now = np.array([0.2, 0.3, 0.05, 0, 0, -1.0])
    out = frames.transfer_pose(poses, then, now)
    back = frames.transfer_pose(out, now, then)
    np.testing.assert_allclose(back, poses, atol=1e-12)
