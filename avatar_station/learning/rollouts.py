"""Roll-outs, their costs, the total cost ``J_k`` and the checks every learner runs on its input.

A :class:`RollOuts` records what was executed and with which exploration: the weights and goal of each
roll-out, the standard deviations they were drawn with (so reused roll-outs drawn at an earlier, larger
exploration level are weighted correctly by PoWER and eNAC), and, for action-space exploration, the
executed trajectories. :class:`Costs` holds what the task returned plus the control-cost weight ``r``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.learning.policy import Policy, PolicyBasis
from common.dmp import N_DIMS

Array = NDArray[np.float64]


def _array(a: ArrayLike, name: str, shape: tuple[int, ...], *, non_negative: bool = False) -> Array:
    out = np.array(a, dtype=float, copy=True)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if non_negative and np.any(out < 0):
        raise ValueError(f"{name} must be non-negative")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class RollOuts:
    """``B`` executed roll-outs.

    ``weights`` ``(B, 6, K)`` and ``goals`` ``(B, 6)``: the ``θ_k`` and ``g_k`` that were rolled out (for
    action-space exploration: the mean at sampling time). ``weight_std`` and ``goal_std`` ``(B, 6)``: the
    standard deviations (weight units; metres/radians) they were drawn with, zero where not explored.
    ``trajectories`` ``(B, N, 6)`` and ``action_std`` ``(B, 6)``: only for action-space exploration (eNAC),
    the executed trajectories and the per-step noise they carry; ``action_time_constant`` (seconds) its
    colour in time (``exploration.ActionNoise``; 0: independent at every step), and ``goal_std`` then
    marks the goal dimensions eNAC learns (the noise's level there, zero elsewhere).
    """

    weights: Array
    goals: Array
    weight_std: Array
    goal_std: Array
    trajectories: Array | None = None
    action_std: Array | None = None
    action_time_constant: float = 0.0

    def __post_init__(self) -> None:
        w = np.asarray(self.weights)
        if w.ndim != 3 or w.shape[1] != N_DIMS or w.shape[2] < 1:
            raise ValueError(f"roll-out weights must have shape (B, 6, K), got {w.shape}")
        b = w.shape[0]
        object.__setattr__(self, "weights", _array(w, "roll-out weights", w.shape))
        object.__setattr__(self, "goals", _array(self.goals, "roll-out goals", (b, N_DIMS)))
        for name in ("weight_std", "goal_std"):
            object.__setattr__(self, name, _array(getattr(self, name), name, (b, N_DIMS), non_negative=True))
        if (self.trajectories is None) != (self.action_std is None):
            raise ValueError("trajectories and action_std go together (action-space exploration)")
        if self.trajectories is not None:
            t = np.asarray(self.trajectories)
            if t.ndim != 3 or t.shape[0] != b or t.shape[2] != N_DIMS:
                raise ValueError(f"roll-out trajectories must have shape ({b}, N, 6), got {t.shape}")
            object.__setattr__(self, "trajectories", _array(t, "roll-out trajectories", t.shape))
            assert self.action_std is not None  # checked just above: they go together
            std = _array(self.action_std, "action_std", (b, N_DIMS), non_negative=True)
            object.__setattr__(self, "action_std", std)
        tau = float(self.action_time_constant)
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"action_time_constant must be non-negative and finite, got {tau!r}")
        object.__setattr__(self, "action_time_constant", tau)

    @property
    def count(self) -> int:
        return int(self.weights.shape[0])

    def select(self, index: ArrayLike) -> RollOuts:
        """The roll-outs at ``index`` (an integer array), in that order."""
        i = np.asarray(index, dtype=int)
        traj = None if self.trajectories is None else self.trajectories[i]
        act = None if self.action_std is None else self.action_std[i]
        return RollOuts(
            self.weights[i],
            self.goals[i],
            self.weight_std[i],
            self.goal_std[i],
            traj,
            act,
            self.action_time_constant,
        )

    @staticmethod
    def concat(parts: Sequence[RollOuts]) -> RollOuts:
        """All roll-outs of ``parts`` in order; they must agree on action-space exploration."""
        if not parts:
            raise ValueError("cannot concatenate zero roll-out sets")
        has_traj = {p.trajectories is not None for p in parts}
        if len(has_traj) != 1:
            raise ValueError("cannot mix parameter-space and action-space roll-outs")
        colours = {p.action_time_constant for p in parts}
        if len(colours) != 1:
            raise ValueError(f"cannot mix action noise of different time constants {sorted(colours)}")
        traj = act = None
        if has_traj.pop():
            traj = np.concatenate([p.trajectories for p in parts])
            act = np.concatenate([p.action_std for p in parts])
        return RollOuts(
            np.concatenate([p.weights for p in parts]),
            np.concatenate([p.goals for p in parts]),
            np.concatenate([p.weight_std for p in parts]),
            np.concatenate([p.goal_std for p in parts]),
            traj,
            act,
            colours.pop(),
        )

    def to_plain(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "weights": self.weights.tolist(),
            "goals": self.goals.tolist(),
            "weight_std": self.weight_std.tolist(),
            "goal_std": self.goal_std.tolist(),
        }
        if self.trajectories is not None:
            d["trajectories"] = self.trajectories.tolist()
            d["action_std"] = self.action_std.tolist()  # type: ignore[union-attr]
            d["action_time_constant"] = self.action_time_constant
        return d

    @classmethod
    def from_plain(cls, d: Mapping[str, Any], n_basis: int) -> RollOuts:
        try:
            w = np.asarray(d["weights"], dtype=float).reshape(-1, N_DIMS, n_basis)
            b = w.shape[0]
            traj = d.get("trajectories")
            return cls(
                w,
                np.asarray(d["goals"], dtype=float).reshape(b, N_DIMS),
                np.asarray(d["weight_std"], dtype=float).reshape(b, N_DIMS),
                np.asarray(d["goal_std"], dtype=float).reshape(b, N_DIMS),
                None if traj is None else np.asarray(traj, dtype=float).reshape(b, -1, N_DIMS),
                None if traj is None else np.asarray(d["action_std"], dtype=float).reshape(b, N_DIMS),
                float(d.get("action_time_constant", 0.0)),  # states saved before it existed: white noise
            )
        except KeyError as exc:
            raise ValueError(f"roll-out state lacks {exc.args[0]!r}") from exc


@dataclass(frozen=True, eq=False)
class Costs:
    """State costs ``q`` ``(B, N)`` (per step, already times ``dt``), terminal costs ``φ`` ``(B,)``, and the
    control-cost weight ``r`` (``R = r I_K`` per dimension) the learners add themselves."""

    state: Array
    terminal: Array
    control_weight: float = 0.0

    def __post_init__(self) -> None:
        q = np.asarray(self.state)
        if q.ndim != 2:
            raise ValueError(f"state costs must have shape (B, N), got {q.shape}")
        object.__setattr__(self, "state", _array(q, "state costs", q.shape))
        object.__setattr__(self, "terminal", _array(self.terminal, "terminal costs", (q.shape[0],)))
        r = float(self.control_weight)
        if not (math.isfinite(r) and r >= 0):
            raise ValueError(f"control_weight must be non-negative and finite, got {self.control_weight!r}")
        object.__setattr__(self, "control_weight", r)

    @property
    def count(self) -> int:
        return int(self.terminal.shape[0])

    def select(self, index: ArrayLike) -> Costs:
        i = np.asarray(index, dtype=int)
        return Costs(self.state[i], self.terminal[i], self.control_weight)

    @staticmethod
    def concat(parts: Sequence[Costs]) -> Costs:
        if not parts:
            raise ValueError("cannot concatenate zero cost sets")
        weights = {p.control_weight for p in parts}
        if len(weights) != 1:
            raise ValueError(f"cannot mix costs with different control weights {sorted(weights)}")
        return Costs(
            np.concatenate([p.state for p in parts]),
            np.concatenate([p.terminal for p in parts]),
            weights.pop(),
        )

    def to_plain(self) -> dict[str, Any]:
        return {
            "state": self.state.tolist(),
            "terminal": self.terminal.tolist(),
            "control_weight": self.control_weight,
        }

    @classmethod
    def from_plain(cls, d: Mapping[str, Any], n_steps: int) -> Costs:
        try:
            terminal = np.asarray(d["terminal"], dtype=float).reshape(-1)
            state = np.asarray(d["state"], dtype=float).reshape(terminal.shape[0], n_steps)
            return cls(state, terminal, float(d["control_weight"]))
        except KeyError as exc:
            raise ValueError(f"cost state lacks {exc.args[0]!r}") from exc


def control_costs(weights: Array, control_weight: float, dt: float) -> Array:
    """The unprojected control cost per step ``½ r ‖θ_k‖² dt`` of each roll-out, ``(B,)``."""
    return 0.5 * control_weight * dt * np.sum(weights**2, axis=(1, 2))


def total_costs(rollouts: RollOuts, costs: Costs, basis: PolicyBasis) -> Array:
    """``J_k = φ_k + Σ_t q_{t,k} + N dt ½ r ‖θ_k‖²`` for each roll-out, ``(B,)``."""
    ctrl = control_costs(rollouts.weights, costs.control_weight, basis.dt)
    return costs.terminal + costs.state.sum(axis=1) + basis.n_steps * ctrl


def cost_weights(costs: ArrayLike, h: float, axis: int = -1) -> Array:
    """PI²'s probabilities ``P = exp(−h (S − min S)/(max S − min S))``, normalised along ``axis``.

    Where all costs along ``axis`` are equal (range below ``1e-12`` of their magnitude, so rounding noise
    does not count as information) the weights are uniform.
    """
    s = np.asarray(costs, dtype=float)
    lo = s.min(axis=axis, keepdims=True)
    span = s.max(axis=axis, keepdims=True) - lo
    flat = span <= 1e-12 * np.maximum(1.0, np.abs(lo))
    z = np.where(flat, 0.0, -h * (s - lo) / np.where(flat, 1.0, span))
    p = np.exp(z)
    return p / p.sum(axis=axis, keepdims=True)


def check_inputs(policy: Policy, rollouts: RollOuts, costs: Costs, basis: PolicyBasis) -> None:
    """``ValueError`` unless roll-outs, costs, policy and basis agree in counts and shapes."""
    if rollouts.count < 1:
        raise ValueError("an update needs at least one roll-out")
    if costs.count != rollouts.count:
        raise ValueError(f"got {costs.count} cost rows for {rollouts.count} roll-outs")
    if costs.state.shape[1] != basis.n_steps:
        raise ValueError(
            f"state costs have {costs.state.shape[1]} steps but the DMP's grid has {basis.n_steps}"
        )
    if policy.n_basis != basis.n_basis or rollouts.weights.shape[2] != basis.n_basis:
        raise ValueError(
            f"policy ({policy.n_basis}), roll-outs ({rollouts.weights.shape[2]}) and basis "
            f"({basis.n_basis}) disagree on the number of basis functions"
        )
    if rollouts.trajectories is not None and rollouts.trajectories.shape[1] != basis.n_steps:
        raise ValueError(
            f"roll-out trajectories have {rollouts.trajectories.shape[1]} steps, the grid has {basis.n_steps}"
        )
