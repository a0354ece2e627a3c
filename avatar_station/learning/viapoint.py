"""A cheap analytic task: the classic DMP learning demo of passing through a via-point.

The demonstration is a minimum-jerk movement in 6-D; the task asks the hand's position (x, y, z) to pass
through a via-point at a given fraction of the movement (default mid-time), optionally to end at a target
off the demonstrated goal (which only goal learning can reach: the forcing term fades with the phase), and
penalises acceleration a little. Costs, in units of ``distance_scale`` (1 cm)::

    q_t   = (‖p(t_via) − v‖ / s)²  at the via step (the classic PI² placement: a state cost at that
            instant)  +  w_a ‖p̈(t)‖² dt  at every step
    φ     = (‖p(T) − e‖ / s)²   if an end target e is set

Success: every set target is met within ``tolerance`` (5 mm). ``target_std`` perturbs the targets per
roll-out from its seed (a stand-in for perception uncertainty), deterministically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.learning.task import GoalBounds, TaskResult
from common.dmp import N_DIMS, Dmp, fit
from common.workspace import check_pose

Array = NDArray[np.float64]

DEMO_START = (0.0, 0.0, 0.30, 0.0, 0.0, 0.0)
DEMO_GOAL = (0.30, 0.10, 0.20, 0.2, -0.1, 0.5)


def minimum_jerk_demo(
    start: ArrayLike = DEMO_START, goal: ArrayLike = DEMO_GOAL, duration: float = 1.0, dt: float = 0.01
) -> tuple[Array, Array]:
    """``(times (N,), poses (N, 6))`` of a minimum-jerk movement from ``start`` to ``goal``."""
    y0 = check_pose("start", start)
    g = check_pose("goal", goal)
    t = np.linspace(0.0, duration, max(round(duration / dt), 1) + 1)
    s = t / duration
    return t, y0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, g - y0)


@dataclass(frozen=True, eq=False)
class ViaPointTask:
    """Pass through ``viapoint`` (x, y, z) at ``via_fraction`` of the movement, end at ``end_target``,
    or both."""

    viapoint: tuple[float, ...] | None = None
    end_target: tuple[float, ...] | None = None
    via_fraction: float = 0.5
    distance_scale: float = 0.01
    accel_weight: float = 1e-2
    tolerance: float = 0.005
    target_std: float = 0.0
    bounds: GoalBounds | None = None

    def __post_init__(self) -> None:
        if self.viapoint is None and self.end_target is None:
            raise ValueError("a via-point task needs a via-point, an end target, or both")
        for name in ("viapoint", "end_target"):
            v = getattr(self, name)
            if v is not None:
                a = tuple(float(x) for x in v)
                if len(a) != 3 or not all(math.isfinite(x) for x in a):
                    raise ValueError(f"{name} must be three finite coordinates (x, y, z), got {v!r}")
                object.__setattr__(self, name, a)
        if not 0.0 <= self.via_fraction <= 1.0:
            raise ValueError(f"via_fraction must be in [0, 1], got {self.via_fraction!r}")
        for name in ("distance_scale", "tolerance"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("accel_weight", "target_std"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")

    def goal_bounds(self) -> GoalBounds | None:
        return self.bounds

    def evaluate(self, times: Array, trajectories: Array, seeds: NDArray[np.int64]) -> TaskResult:
        """Costs of each trajectory ``(B, N, 6)``; only x, y, z matter."""
        t = np.asarray(times, dtype=float)
        y = np.asarray(trajectories, dtype=float)
        b, n = y.shape[0], y.shape[1]
        if y.ndim != 3 or y.shape[2] != N_DIMS or t.shape != (n,) or np.shape(seeds) != (b,):
            raise ValueError(f"bad batch: times {t.shape}, trajectories {y.shape}, seeds {np.shape(seeds)}")
        dt = float(t[1] - t[0])
        p = y[:, :, :3]
        offsets = self._target_offsets(np.asarray(seeds))  # (B, 2, 3)
        acc = np.gradient(np.gradient(p, dt, axis=1), dt, axis=1)
        state = self.accel_weight * np.sum(acc**2, axis=2) * dt
        terminal = np.zeros(b)
        success = np.ones(b, dtype=bool)
        metrics: dict[str, Array] = {}
        if self.viapoint is not None:
            i = round(self.via_fraction * (n - 1))
            err = np.linalg.norm(p[:, i] - (np.asarray(self.viapoint) + offsets[:, 0]), axis=1)
            state[:, i] += (err / self.distance_scale) ** 2
            success &= err <= self.tolerance
            metrics["via_error"] = err
        if self.end_target is not None:
            err = np.linalg.norm(p[:, -1] - (np.asarray(self.end_target) + offsets[:, 1]), axis=1)
            terminal += (err / self.distance_scale) ** 2
            success &= err <= self.tolerance
            metrics["end_error"] = err
        return TaskResult(state, terminal, success, metrics)

    def _target_offsets(self, seeds: NDArray[np.int64]) -> Array:
        if self.target_std == 0:
            return np.zeros((seeds.shape[0], 2, 3))
        return np.stack([np.random.default_rng(int(s)).normal(0.0, self.target_std, (2, 3)) for s in seeds])


def standard_problem(
    offset: ArrayLike = (0.0, 0.03, 0.04), n_basis: int = 50, duration: float = 1.0
) -> tuple[Dmp, ViaPointTask]:
    """The benchmark: a DMP fitted to the minimum-jerk demo and a via-point ``offset`` (5 cm by default)
    off the demo's mid-time position."""
    t, poses = minimum_jerk_demo(duration=duration)
    dmp = fit(t, poses, n_basis)
    mid = poses[round(0.5 * (len(t) - 1)), :3]
    return dmp, ViaPointTask(viapoint=tuple(float(x) for x in mid + np.asarray(offset, dtype=float)))
