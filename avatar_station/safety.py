"""The safety envelope: the last check between a planned trajectory and the robot.

Only a trajectory that passed in simulation *and* lies inside this envelope is deployed. It is pure
(arrays in, a report out) and judges the commanded tool-point trajectory of the whole deployment (the reach
the DMP produced plus the closing and lift phases), sampled at a fixed step:

- **workspace box**: every position inside ``[workspace_low, workspace_high]``;
- **table clearance**: the tool point, which is at the open fingertips' height, never below
  ``min_height`` above the table top (``z = 0``); the floor of the box, stated separately because it is
  the limit that protects the robot and the table;
- **speed and acceleration**: translational and angular, by one-sided finite differences;
- **finite values**: NaN or infinite poses are rejected outright.

Exploration noise never reaches the robot unchecked: the pipeline deploys only the noise-free policy, and
even that passes through :func:`check_trajectory`. A rejected trajectory is reported with every violated
limit, the worst value and where it happens.

The same limits are constraints inside the simulation check and the learning (a plan the envelope would
refuse is no success): :func:`check_deployments` judges a whole batch of roll-outs at once, exactly as
:func:`check_deployment` judges one, and says per roll-out how far beyond each limit it goes
(:class:`EnvelopeBatch`, the grasp task's penalty term).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.scene import GRASP_CLEARANCE, TIMESTEP
from common.sim import GraspTiming, commanded_poses
from common.workspace import WORKSPACE_HIGH, WORKSPACE_LOW

Array = NDArray[np.float64]
CHECK_STEP = 0.01  # seconds: the command rate at which a deployment is judged


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the envelope (metres, seconds, radians). Defaults suit the table scene."""

    workspace_low: tuple[float, float, float] = WORKSPACE_LOW
    workspace_high: tuple[float, float, float] = WORKSPACE_HIGH
    min_height: float = GRASP_CLEARANCE - 0.012
    max_speed: float = 1.5
    max_acceleration: float = 10.0
    max_angular_speed: float = 4.0
    max_angular_acceleration: float = 60.0

    def __post_init__(self) -> None:
        low, high = np.asarray(self.workspace_low), np.asarray(self.workspace_high)
        if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
            raise ValueError("workspace_low must be below workspace_high in x, y and z")
        for name in ("max_speed", "max_acceleration", "max_angular_speed", "max_angular_acceleration"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")


@dataclass(frozen=True)
class Violation:
    """One limit broken: its worst value, the bound, and when (seconds from the start)."""

    limit: str
    value: float
    bound: float
    time: float

    def __post_init__(self) -> None:
        for name in ("value", "bound", "time"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def __str__(self) -> str:
        return f"{self.limit}: {self.value:.4g} beyond {self.bound:.4g} at t = {self.time:.2f} s"


@dataclass(frozen=True)
class SafetyReport:
    ok: bool
    violations: tuple[Violation, ...] = ()
    peaks: dict[str, float] = field(default_factory=dict)

    @property
    def reason(self) -> str:
        return "; ".join(str(v) for v in self.violations)

    def as_dict(self) -> dict[str, object]:
        return {"ok": self.ok, "violations": [asdict(v) for v in self.violations], "peaks": self.peaks}


def check_deployment(
    reach: ArrayLike, dt: float, timing: GraspTiming | None = None, limits: SafetyLimits | None = None
) -> SafetyReport:
    """Judge what a deployment would command: the reach ``(N, 6)`` at step ``dt`` followed by the
    closing and lift phases of ``timing``, at the robot's command rate (``CHECK_STEP``; finer samples of
    the linearly interpolated command would turn its corners into spurious acceleration peaks)."""
    poses, _grip, _n = commanded_poses(np.asarray(reach, dtype=float)[None], dt, timing)
    every = max(round(CHECK_STEP / TIMESTEP), 1)
    return check_trajectory(poses[0, ::every], every * TIMESTEP, limits)


@dataclass(frozen=True, eq=False)
class EnvelopeBatch:
    """A batch of ``B`` deployments judged against the envelope: ``ok`` ``(B,)``; ``excess`` per limit
    ``{name: (B,)}``, how far beyond the bound the worst sample goes as a fraction of the limit's
    :attr:`SCALES` (0 inside; the workspace and table clearance in units of 10 cm and of ``min_height``,
    speeds and accelerations relative to their bound); ``peaks`` as :class:`SafetyReport` has them."""

    ok: NDArray[np.bool_]
    excess: dict[str, Array]
    peaks: dict[str, Array]

    LIMITS: ClassVar[tuple[str, ...]] = (
        "workspace",
        "table clearance",
        "speed",
        "acceleration",
        "angular speed",
        "angular acceleration",
    )
    WORKSPACE_SCALE: ClassVar[float] = 0.1

    @property
    def total_excess(self) -> Array:
        """``Σ_l excess_l`` ``(B,)``."""
        return np.sum([self.excess[name] for name in self.LIMITS], axis=0)

    def violated(self, i: int) -> list[str]:
        """The limits roll-out ``i`` breaks."""
        return [name for name in self.LIMITS if self.excess[name][i] > 0]


def check_deployments(
    reaches: ArrayLike, dt: float, timing: GraspTiming | None = None, limits: SafetyLimits | None = None
) -> EnvelopeBatch:
    """:func:`check_deployment` for a batch of reaches ``(B, N, 6)`` at step ``dt`` (the same commanded
    motion at the same command rate, the same limits and differences): ``ok[i]`` equals
    ``check_deployment(reaches[i], dt, timing, limits).ok``. Non-finite reaches are refused with
    ``ValueError`` (as by :func:`~common.sim.commanded_poses`)."""
    lim = limits or SafetyLimits()
    r = np.asarray(reaches, dtype=float)
    if r.ndim != 3 or r.shape[2] != 6:
        raise ValueError(f"reaches must have shape (B, N, 6), got {r.shape}")
    poses, _grip, _n = commanded_poses(r, dt, timing)
    every = max(round(CHECK_STEP / TIMESTEP), 1)
    p = poses[:, ::every]
    h = every * TIMESTEP
    if p.shape[1] < 3:
        raise ValueError(f"a deployment needs at least 3 samples at the command rate, got {p.shape[1]}")
    low, high = np.asarray(lim.workspace_low), np.asarray(lim.workspace_high)
    below = np.max(low[None, None, :] - p[:, :, :3], axis=1)  # (B, 3): the worst excursion per axis
    above = np.max(p[:, :, :3] - high[None, None, :], axis=1)
    workspace = np.sum(np.maximum(below, 0.0) + np.maximum(above, 0.0), axis=1)
    z_min = p[:, :, 2].min(axis=1)
    clearance = np.maximum(lim.min_height - z_min, 0.0)
    peaks: dict[str, Array] = {"min_height": z_min}
    excess: dict[str, Array] = {
        "workspace": workspace / EnvelopeBatch.WORKSPACE_SCALE,
        "table clearance": clearance / lim.min_height if lim.min_height > 0 else clearance,
    }
    angles = np.unwrap(p[:, :, 3:6], axis=1)
    for name, series, bound_v, bound_a in (
        ("", p[:, :, :3], lim.max_speed, lim.max_acceleration),
        ("angular ", angles, lim.max_angular_speed, lim.max_angular_acceleration),
    ):
        vel = np.diff(series, axis=1) / h
        acc = np.diff(vel, axis=1) / h
        speed = np.linalg.norm(vel, axis=2).max(axis=1)
        accel = np.linalg.norm(acc, axis=2).max(axis=1)
        peaks[f"{name}speed".replace(" ", "_")] = speed
        peaks[f"{name}acceleration".replace(" ", "_")] = accel
        excess[f"{name}speed"] = np.maximum(speed - bound_v, 0.0) / bound_v
        excess[f"{name}acceleration"] = np.maximum(accel - bound_a, 0.0) / bound_a
    inside = ~np.any([excess[name] > 0 for name in EnvelopeBatch.LIMITS], axis=0)
    return EnvelopeBatch(ok=inside, excess=excess, peaks=peaks)


def check_trajectory(poses: ArrayLike, dt: float, limits: SafetyLimits | None = None) -> SafetyReport:
    """Judge a tool-point trajectory ``(N, 6)`` sampled every ``dt`` seconds against the envelope."""
    lim = limits or SafetyLimits()
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape[1] != 6 or p.shape[0] < 3:
        raise ValueError(f"poses must have shape (N >= 3, 6), got {p.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt!r}")
    if not np.all(np.isfinite(p)):
        bad = int(np.argmax(~np.all(np.isfinite(p), axis=1)))
        return SafetyReport(False, (Violation("finite", float("nan"), 0.0, bad * dt),), {})

    violations: list[Violation] = []
    low, high = np.asarray(lim.workspace_low), np.asarray(lim.workspace_high)
    for axis, name in enumerate("xyz"):
        below = low[axis] - p[:, axis]
        above = p[:, axis] - high[axis]
        if below.max() > 0:
            i = int(np.argmax(below))
            violations.append(Violation(f"workspace {name} min", p[i, axis], low[axis], i * dt))
        if above.max() > 0:
            i = int(np.argmax(above))
            violations.append(Violation(f"workspace {name} max", p[i, axis], high[axis], i * dt))
    z_min = int(np.argmin(p[:, 2]))
    if p[z_min, 2] < lim.min_height:
        violations.append(Violation("table clearance", float(p[z_min, 2]), lim.min_height, z_min * dt))

    angles = np.unwrap(p[:, 3:6], axis=0)
    peaks: dict[str, float] = {"min_height": float(p[z_min, 2])}
    for name, series, bound_v, bound_a in (
        ("", p[:, :3], lim.max_speed, lim.max_acceleration),
        ("angular ", angles, lim.max_angular_speed, lim.max_angular_acceleration),
    ):
        # One-sided differences: central ones cancel a step-to-step zig-zag, which is exactly the
        # motion (action noise sent straight to the robot) the envelope must catch.
        vel = np.diff(series, axis=0) / dt
        acc = np.diff(vel, axis=0) / dt
        speed = np.linalg.norm(vel, axis=1)
        accel = np.linalg.norm(acc, axis=1)
        peaks[f"{name}speed".replace(" ", "_")] = float(speed.max())
        peaks[f"{name}acceleration".replace(" ", "_")] = float(accel.max())
        for label, norm, bound in ((f"{name}speed", speed, bound_v), (f"{name}acceleration", accel, bound_a)):
            i = int(np.argmax(norm))
            if norm[i] > bound:
                violations.append(Violation(label, float(norm[i]), bound, i * dt))
    return SafetyReport(not violations, tuple(violations), peaks)
