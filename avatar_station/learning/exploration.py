"""Exploration: in units a person can judge, converted to weight space, decayed, sampled.

Shape exploration is given as the **peak standard deviation of the trajectory deviation** it causes
(``shape_std``, metres for x, y, z and radians for roll, pitch, yaw). Weight noise ``ε_d ~ N(0, σ_w,d² I_K)``
moves dimension ``d`` of the trajectory by ``δy_d(t) = G_t ε_d`` (``G_t`` the row of
``Dmp.weight_response()`` at step ``t``), whose standard deviation at step ``t`` is ``σ_w,d ‖G_t‖₂``. So::

    σ_w,d = m_d · σ_y,d / max_t ‖G_t‖₂                                     (weight_std)

with ``m_d`` the dimension's mask (0 or 1): at its most sensitive instant the trajectory then deviates with
standard deviation ``σ_y,d`` (:func:`peak_deviation_std` is the inverse). In the DMP's *scaled* formulation
the deviation is further multiplied by that dimension's ``k_d = (g − y0)_d / (g − y0)_demo,d``.

Goal exploration ``goal_std`` is in metres (x, y, z) and radians (roll, pitch, yaw; default 0, so only the
position is explored), used only when ``learn_goal`` is on. Sampled goals are clipped to the task's goal
bounds, and their ``ε^g`` is what was actually executed. eNAC explores in action space instead: per-step
noise of standard deviation ``action_std`` (metres/radians) added to the mean trajectory.

Decay (the paper's linear schedule): ``γ_i = max((U_max − i)/U_max, floor)``, floor 0.1. ``γ`` scales the
**variance** (``Σ_i = γ_i Σ_init``), so every standard deviation here is multiplied by ``√γ_i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.learning.policy import Policy
from avatar_station.learning.rollouts import RollOuts
from avatar_station.learning.task import GoalBounds
from common.dmp import N_DIMS

Array = NDArray[np.float64]
Vec6 = tuple[float, float, float, float, float, float]
Mask6 = tuple[bool, bool, bool, bool, bool, bool]
ALL_DIMS: Mask6 = (True, True, True, True, True, True)


@dataclass(frozen=True)
class ExplorationSettings:
    """Initial exploration levels (at ``γ = 1``) and which dimensions explore.

    Defaults: shape 2 cm / 0.1 rad peak deviation; goal 4 cm in x, y, z (the paper's 0.04) and none in the
    angles; eNAC action noise 5 mm / 0.02 rad per step; all dimensions explored; decay floor 0.1.
    """

    shape_std: Vec6 = (0.02, 0.02, 0.02, 0.1, 0.1, 0.1)
    shape_mask: Mask6 = ALL_DIMS
    learn_goal: bool = False
    goal_std: Vec6 = (0.04, 0.04, 0.04, 0.0, 0.0, 0.0)
    goal_mask: Mask6 = ALL_DIMS
    action_std: Vec6 = (0.005, 0.005, 0.005, 0.02, 0.02, 0.02)
    decay_floor: float = 0.1

    def __post_init__(self) -> None:
        for name in ("shape_std", "goal_std", "action_std"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != N_DIMS or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"{name} must be six non-negative finite numbers, got {v!r}")
            object.__setattr__(self, name, v)
        for name in ("shape_mask", "goal_mask"):
            m = tuple(getattr(self, name))
            if len(m) != N_DIMS or not all(isinstance(x, bool | np.bool_) for x in m):
                raise ValueError(f"{name} must be six booleans, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(bool(x) for x in m))
        if not isinstance(self.learn_goal, bool | np.bool_):
            raise ValueError(f"learn_goal must be a boolean, got {self.learn_goal!r}")
        if not (math.isfinite(self.decay_floor) and 0 < self.decay_floor <= 1):
            raise ValueError(f"decay_floor must be in (0, 1], got {self.decay_floor!r}")

    def goal_std_vector(self) -> Array:
        """The goal exploration actually used (zero unless ``learn_goal``), ``(6,)``."""
        if not self.learn_goal:
            return np.zeros(N_DIMS)
        return np.asarray(self.goal_std) * np.asarray(self.goal_mask, dtype=float)

    def action_std_vector(self) -> Array:
        """eNAC's per-step action noise, masked like the shape, ``(6,)``."""
        return np.asarray(self.action_std) * np.asarray(self.shape_mask, dtype=float)


def decay(update: int, max_updates: int, floor: float = 0.1) -> float:
    """``γ_i = max((U_max − i)/U_max, floor)``; ``1`` when ``U_max = 0`` (nothing to decay over)."""
    if update < 0 or max_updates < 0:
        raise ValueError(f"update and max_updates must be non-negative, got {update}, {max_updates}")
    if max_updates == 0:
        return 1.0
    return max((max_updates - update) / max_updates, floor)


def weight_std(settings: ExplorationSettings, response: ArrayLike) -> Array:
    """Weight-space standard deviation per dimension ``σ_w,d = m_d σ_y,d / max_t ‖G_t‖₂``, ``(6,)``."""
    peak = _peak_gain(response)
    return np.asarray(settings.shape_std) * np.asarray(settings.shape_mask, dtype=float) / peak


def peak_deviation_std(std: ArrayLike, response: ArrayLike) -> Array:
    """Inverse of :func:`weight_std`: the peak trajectory-deviation standard deviation ``σ_w ‖G_t‖``."""
    return np.asarray(std, dtype=float) * _peak_gain(response)


def _peak_gain(response: ArrayLike) -> float:
    g = np.asarray(response, dtype=float)
    if g.ndim != 2:
        raise ValueError(f"weight response must have shape (N, K), got {g.shape}")
    peak = float(np.max(np.linalg.norm(g, axis=1)))
    if not (math.isfinite(peak) and peak > 0):
        raise ValueError("the weight response is zero: weights do not move this trajectory")
    return peak


def sample_parameters(
    policy: Policy,
    n: int,
    weight_std: ArrayLike,
    goal_std: ArrayLike,
    gamma: float,
    rng: np.random.Generator,
    bounds: GoalBounds | None = None,
) -> RollOuts:
    """``n`` parameter-space roll-outs ``θ + ε``, ``g + ε^g`` at exploration level ``γ``.

    Draws ``ε`` ``(n, 6, K)`` then ``ε^g`` ``(n, 6)`` from ``rng`` (always both, so the generator advances
    the same way whatever is explored); goals are clipped to ``bounds``.
    """
    ws, gs, scale = _levels(weight_std, goal_std, gamma)
    if n < 0:
        raise ValueError(f"number of roll-outs must be non-negative, got {n}")
    eps = rng.standard_normal((n, N_DIMS, policy.n_basis)) * (scale * ws)[None, :, None]
    eps_g = rng.standard_normal((n, N_DIMS)) * (scale * gs)[None, :]
    goals = policy.goal[None, :] + eps_g
    if bounds is not None:
        goals = bounds.clip(goals)
    return RollOuts(
        policy.weights[None] + eps,
        goals,
        np.broadcast_to(scale * ws, (n, N_DIMS)),
        np.broadcast_to(scale * gs, (n, N_DIMS)),
    )


def sample_actions(
    policy: Policy,
    mean_trajectory: ArrayLike,
    n: int,
    action_std: ArrayLike,
    gamma: float,
    rng: np.random.Generator,
) -> RollOuts:
    """``n`` action-space roll-outs (eNAC): ``μ_θ(t) + ε_t`` with independent noise at every step."""
    mu = np.asarray(mean_trajectory, dtype=float)
    if mu.ndim != 2 or mu.shape[1] != N_DIMS:
        raise ValueError(f"mean trajectory must have shape (N, 6), got {mu.shape}")
    std, _, scale = _levels(action_std, np.zeros(N_DIMS), gamma)
    if n < 0:
        raise ValueError(f"number of roll-outs must be non-negative, got {n}")
    noise = rng.standard_normal((n, *mu.shape)) * (scale * std)[None, None, :]
    zeros = np.zeros((n, N_DIMS))
    return RollOuts(
        np.broadcast_to(policy.weights, (n, *policy.weights.shape)),
        np.broadcast_to(policy.goal, (n, N_DIMS)),
        zeros,
        zeros,
        mu[None] + noise,
        np.broadcast_to(scale * std, (n, N_DIMS)),
    )


def _levels(std: ArrayLike, goal_std: ArrayLike, gamma: float) -> tuple[Array, Array, float]:
    s = np.asarray(std, dtype=float)
    gs = np.asarray(goal_std, dtype=float)
    for name, v in (("exploration std", s), ("goal exploration std", gs)):
        if v.shape != (N_DIMS,) or not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"{name} must be six non-negative finite numbers, got {v!r}")
    if not (math.isfinite(gamma) and 0 < gamma <= 1):
        raise ValueError(f"exploration level gamma must be in (0, 1], got {gamma!r}")
    return s, gs, math.sqrt(gamma)
