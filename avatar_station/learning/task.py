"""What the learning loop calls: a :class:`Task` scores a batch of trajectories.

The task returns **state costs only** (per step, already integrated over the step, and terminal); the
learners add the control cost ``½ θᵀRθ`` themselves, so PI² can use its projected form. Each roll-out
comes with one integer seed drawn from the loop's generator, so a task that draws per-roll-out
conditions (an object pose from the perception uncertainty, say) does so deterministically on whatever
machine runs it. Row 0 of every batch is the noise-free policy.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.dmp import N_DIMS

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GoalBounds:
    """Lower and upper limits ``(6,)`` for the goal (``±inf`` where unbounded): physically valid grasps
    only (``docs/algorithms.md#policy-search``). Sampled and learned goals are clipped to them."""

    lower: Array
    upper: Array

    def __post_init__(self) -> None:
        lo = np.array(self.lower, dtype=float)
        hi = np.array(self.upper, dtype=float)
        if lo.shape != (N_DIMS,) or hi.shape != (N_DIMS,):
            raise ValueError(f"goal bounds must be two 6-vectors, got shapes {lo.shape} and {hi.shape}")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError("goal bounds contain NaN")
        if np.any(lo > hi):
            bad = [int(i) for i in np.flatnonzero(lo > hi)]
            raise ValueError(f"goal lower bound exceeds upper bound in dimensions {bad}")
        for a in (lo, hi):
            a.flags.writeable = False
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    def clip(self, goals: ArrayLike) -> Array:
        """Goals ``(..., 6)`` clipped into the bounds."""
        return np.clip(np.asarray(goals, dtype=float), self.lower, self.upper)

    def contains(self, goals: ArrayLike) -> bool:
        g = np.asarray(goals, dtype=float)
        return bool(np.all(g >= self.lower) and np.all(g <= self.upper))


@dataclass(frozen=True, eq=False)
class TaskResult:
    """Per roll-out of a batch of ``B``: ``state_costs`` ``(B, N)``, ``terminal_costs`` ``(B,)``,
    ``success`` ``(B,)`` booleans and named ``metrics`` ``{name: (B,)}`` (e.g. ``"fingers"``)."""

    state_costs: Array
    terminal_costs: Array
    success: NDArray[np.bool_]
    metrics: Mapping[str, Array] = field(default_factory=dict)


@runtime_checkable
class Task(Protocol):
    """A task the loop learns on."""

    def evaluate(self, times: Array, trajectories: Array, seeds: NDArray[np.int64]) -> TaskResult:
        """Score ``trajectories`` ``(B, N, 6)`` on the DMP's grid ``times`` ``(N,)``; ``seeds`` ``(B,)``
        gives each roll-out its own deterministic conditions. Must not keep references to the inputs."""
        ...

    def goal_bounds(self) -> GoalBounds | None:
        """Limits for the learned goal, or ``None`` if any goal is physically valid."""
        ...


def check_result(result: TaskResult, batch: int, n_steps: int) -> TaskResult:
    """The task's answer validated and copied (``ValueError`` naming the bad field)."""
    if not isinstance(result, TaskResult):
        raise ValueError(f"a task must return a TaskResult, got {type(result).__name__}")
    state = np.array(result.state_costs, dtype=float)
    if state.shape != (batch, n_steps):
        raise ValueError(f"task state_costs must have shape ({batch}, {n_steps}), got {state.shape}")
    terminal = np.array(result.terminal_costs, dtype=float)
    if terminal.shape != (batch,):
        raise ValueError(f"task terminal_costs must have shape ({batch},), got {terminal.shape}")
    for name, a in (("state_costs", state), ("terminal_costs", terminal)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"task {name} contain NaN or infinite values")
    success = np.asarray(result.success)
    if success.shape != (batch,) or success.dtype != np.bool_:
        raise ValueError(f"task success must be ({batch},) booleans, got {success.dtype} {success.shape}")
    metrics: dict[str, Array] = {}
    for name, value in result.metrics.items():
        m = np.array(value, dtype=float)
        if m.shape != (batch,):
            raise ValueError(f"task metric {name!r} must have shape ({batch},), got {m.shape}")
        metrics[str(name)] = m
    return TaskResult(state, terminal, success.copy(), metrics)
