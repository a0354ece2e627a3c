"""Rigid-body frames for 6-D end-effector poses.

Notation fixed for the whole project: a pose is ``(x, y, z, roll, pitch, yaw)`` in metres and radians, and
its rotation is ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (intrinsic z-y'-x'', the aerospace convention).
Quaternions are MuJoCo's ``(w, x, y, z)``. Every function takes arrays with any leading batch shape and has
no Python loop over the batch.

The conversion from a rotation back to roll/pitch/yaw is singular at pitch = ±π/2; the project keeps the
hand's neutral orientation (palm down, pitch 0) far from it, and converting roll/pitch/yaw to a rotation or a
quaternion (what execution needs) is never singular.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def euler_to_matrix(rpy: ArrayLike) -> Array:
    """Rotation matrices ``(..., 3, 3)`` for roll/pitch/yaw angles ``(..., 3)``."""
    a = np.asarray(rpy, dtype=float)
    cr, sr = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cy, sy = np.cos(a[..., 2]), np.sin(a[..., 2])
    r = np.empty((*a.shape[:-1], 3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def matrix_to_euler(r: ArrayLike) -> Array:
    """Roll/pitch/yaw ``(..., 3)`` of rotation matrices ``(..., 3, 3)``; yaw and roll in (-π, π]."""
    m = np.asarray(r, dtype=float)
    pitch = np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat(rpy: ArrayLike) -> Array:
    """Unit quaternions ``(..., 4)`` as ``(w, x, y, z)`` for roll/pitch/yaw ``(..., 3)``."""
    a = np.asarray(rpy, dtype=float) * 0.5
    cr, sr = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cy, sy = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_to_euler(q: ArrayLike) -> Array:
    """Roll/pitch/yaw ``(..., 3)`` of quaternions ``(..., 4)`` in ``(w, x, y, z)`` order."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def pose_to_matrix(pose: ArrayLike) -> Array:
    """Homogeneous transforms ``(..., 4, 4)`` for poses ``(..., 6)``."""
    p = np.asarray(pose, dtype=float)
    t = np.zeros((*p.shape[:-1], 4, 4))
    t[..., :3, :3] = euler_to_matrix(p[..., 3:6])
    t[..., :3, 3] = p[..., :3]
    t[..., 3, 3] = 1.0
    return t


def matrix_to_pose(t: ArrayLike) -> Array:
    """Poses ``(..., 6)`` of homogeneous transforms ``(..., 4, 4)``."""
    m = np.asarray(t, dtype=float)
    return np.concatenate([m[..., :3, 3], matrix_to_euler(m[..., :3, :3])], axis=-1)


def nearest_angles(angles: ArrayLike, reference: ArrayLike) -> Array:
    """The angles equivalent to ``angles`` (mod 2π) that lie within π of ``reference``.

    Used after a conversion through a rotation matrix, so that a retargeted goal does not jump by 2π
    against the unwrapped demonstration it belongs to.
    """
    a = np.asarray(angles, dtype=float)
    ref = np.asarray(reference, dtype=float)
    return ref + (a - ref + np.pi) % (2.0 * np.pi) - np.pi


def transfer_pose(pose: ArrayLike, frame_then: ArrayLike, frame_now: ArrayLike) -> Array:
    """Re-express a pose attached to a frame that moved from ``frame_then`` to ``frame_now``.

    ``pose`` is written in the frame as it was (``T_then⁻¹ · T_pose``) and read back in the frame as it
    is (``T_now · …``): a grasp pose moves and turns with its object. The angles of the result are the
    equivalents nearest to ``pose``'s own angles plus the frame's yaw change, so unwrapped trajectories stay
    continuous.
    """
    p = np.asarray(pose, dtype=float)
    then = np.asarray(frame_then, dtype=float)
    now = np.asarray(frame_now, dtype=float)
    rel = pose_to_matrix(now) @ np.linalg.inv(pose_to_matrix(then))
    out = matrix_to_pose(rel @ pose_to_matrix(p))
    expected = p[..., 3:6].copy()
    expected[..., 2] += now[..., 5] - then[..., 5]
    out[..., 3:6] = nearest_angles(out[..., 3:6], expected)
    return out
