"""Poses and the workspace: the one check every 6-D pose goes through, and where a pose may be.

A pose is ``(x, y, z, roll, pitch, yaw)``: metres in the table frame (the table top is ``z = 0``, its
centre the origin) and radians. :func:`check_pose` (one pose) and :func:`check_poses` (``(N, 6)``) make
sure it is six finite numbers; with ``workspace=True`` they also refuse a position outside the
**workspace** — the table's area and up to :data:`WORKSPACE_HIGH` above it, the safety envelope's box — or
an angle beyond :data:`MAX_ANGLE`. Both stations run every pose that crosses a boundary through them (an
uploaded demonstration, an ``object_pose``, a JobRequest's DMP and object, a WorldState report), so a
demonstration 2.5 km off the table or an object at ``x = 1e300`` is refused with the field named instead
of reaching a simulation.

``slack`` widens the box for recorded motion: a hand with tremor at the table may dip a little below its
top without the demonstration being absurd (:data:`RECORDING_SLACK`).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

TABLE_HALF: Final = 0.8
"""Half the table's side (m): the table top spans ``[-0.8, 0.8]`` in x and y (``common.scene``)."""
WORKSPACE_LOW: Final = (-TABLE_HALF, -TABLE_HALF, 0.0)
WORKSPACE_HIGH: Final = (TABLE_HALF, TABLE_HALF, 0.8)
MAX_ANGLE: Final = 4.0 * math.pi
"""Largest roll, pitch or yaw accepted (rad): two turns either way leaves room for unwrapped angles."""
RECORDING_SLACK: Final = 0.02
"""Metres a recorded pose (a demonstration) may lie outside the workspace (tremor against the table)."""
_AXES: Final = ("x", "y", "z", "roll", "pitch", "yaw")


class PoseError(ValueError):
    """A pose that is not six finite numbers, or lies outside the workspace (the message names it)."""


def check_pose(name: str, pose: ArrayLike, *, workspace: bool = False, slack: float = 0.0) -> Array:
    """``pose`` as a fresh float array ``(6,)``; :class:`PoseError` naming ``name`` if it is not a finite
    6-D pose or (``workspace``) lies outside the workspace widened by ``slack`` metres."""
    try:
        a = np.array(pose, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise PoseError(f"{name} is not numeric: {exc}") from None
    if a.shape != (6,):
        raise PoseError(f"{name} must be a 6-D pose (x, y, z, roll, pitch, yaw), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise PoseError(f"{name} contains NaN or infinite values")
    if workspace:
        _inside(name, a[None], slack, single=True)
    return a


def check_poses(
    name: str, poses: ArrayLike, batch: int | None = None, *, workspace: bool = False, slack: float = 0.0
) -> Array:
    """``poses`` as a float array ``(N, 6)`` (``N == batch`` when given); :class:`PoseError` naming
    ``name`` and the first bad row otherwise."""
    try:
        a = np.asarray(poses, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise PoseError(f"{name} is not numeric: {exc}") from None
    if a.ndim != 2 or a.shape[1] != 6:
        raise PoseError(f"{name} must have shape (B, 6), got {a.shape}")
    if batch is not None and a.shape[0] != batch:
        raise PoseError(f"{name} must have {batch} rows to match the batch, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise PoseError(f"{name} contains NaN or infinite values")
    if workspace:
        _inside(name, a, slack, single=False)
    return a


def in_workspace(pose: ArrayLike, slack: float = 0.0) -> bool:
    """Whether ``pose`` is a finite 6-D pose inside the workspace (widened by ``slack``)."""
    try:
        check_pose("pose", pose, workspace=True, slack=slack)
    except PoseError:
        return False
    return True


def _inside(name: str, a: Array, slack: float, *, single: bool) -> None:
    low = np.asarray(WORKSPACE_LOW) - slack
    high = np.asarray(WORKSPACE_HIGH) + slack
    bad_pos = (a[:, :3] < low) | (a[:, :3] > high)
    bad_ang = np.abs(a[:, 3:]) > MAX_ANGLE
    bad = np.concatenate([bad_pos, bad_ang], axis=1)
    if not bad.any():
        return
    row, col = (int(v) for v in np.argwhere(bad)[0])
    where = name if single else f"{name} row {row}"
    value = float(a[row, col])
    if col < 3:
        raise PoseError(
            f"{where}: {_AXES[col]} = {value:.6g} m lies outside the workspace "
            f"({_AXES[col]} in [{low[col]:.3g}, {high[col]:.3g}] m)"
        )
    raise PoseError(f"{where}: {_AXES[col]} = {value:.6g} rad is beyond ±{MAX_ANGLE:.4g} rad")
