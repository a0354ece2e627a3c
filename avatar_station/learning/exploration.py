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
bounds, and their ``ε^g`` is what was actually executed. eNAC explores in action space instead: noise of
standard deviation ``action_std`` (metres/radians) added to the mean trajectory at every step, coloured in
time (:class:`ActionNoise`, time constant ``action_time_constant``): independent noise at every 10 ms step
is what a tracking arm filters away and what the safety envelope's acceleration limit forbids, so it
carries no signal the cost can see (docs/algorithms.md#exploration).

Decay (the paper's linear schedule): ``γ_i = max((U_max − i)/U_max, floor)``, floor 0.1. ``γ`` scales the
**variance** (``Σ_i = γ_i Σ_init``), so every standard deviation here is multiplied by ``√γ_i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter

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
    angles; eNAC action noise 1 cm / 0.02 rad (the paper's 0.01 read as metres), coloured with a 0.1 s
    time constant (``action_time_constant``, seconds; 0: independent at every step); all dimensions
    explored; decay floor 0.1.
    """

    shape_std: Vec6 = (0.02, 0.02, 0.02, 0.1, 0.1, 0.1)
    shape_mask: Mask6 = ALL_DIMS
    learn_goal: bool = False
    goal_std: Vec6 = (0.04, 0.04, 0.04, 0.0, 0.0, 0.0)
    goal_mask: Mask6 = ALL_DIMS
    action_std: Vec6 = (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)
    action_time_constant: float = 0.1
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
        tau = self.action_time_constant
        if not (isinstance(tau, int | float) and math.isfinite(tau) and tau >= 0):
            raise ValueError(f"action_time_constant must be a non-negative number of seconds, got {tau!r}")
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

    def action_goal_mask(self) -> NDArray[np.bool_]:
        """The goal dimensions eNAC learns from its action noise: those goal learning explores, ``(6,)``."""
        return (self.goal_std_vector() > 0) & (self.action_std_vector() > 0)


@dataclass(frozen=True)
class ActionNoise:
    """eNAC's action noise in time: white noise through two first-order low-passes (time constant ``τ``,
    ``ρ = exp(−dt/τ)``), started at rest at ``t = 0`` and scaled to unit stationary variance::

        ε_t = c w_t + 2ρ ε_{t−1} − ρ² ε_{t−2},   w_t ~ N(0, 1),   c = √((1 − ρ²)³ / (1 + ρ²))

    i.e. ``ε = F w`` with ``F`` lower-triangular (impulse response ``c (n+1) ρⁿ``). The roll-out's noise
    is then Gaussian with covariance ``σ² F Fᵀ``, whose inverse is exact and banded: :meth:`whiten`
    applies ``F⁻¹`` (``w_t = (ε_t − 2ρ ε_{t−1} + ρ² ε_{t−2}) / c``), which is what eNAC's compatible
    features need, ``ψ = (F⁻¹ J)ᵀ F⁻¹ ε / σ²``. Its standard deviation rises from ``c`` at ``t = 0`` to 1
    within a few ``τ`` (no jump at the start), and its acceleration is of order ``σ/τ²`` instead of
    ``σ/dt²``. ``τ = 0`` is independent noise at every step (``F = I``).
    """

    dt: float
    time_constant: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"action noise needs a positive time step, got {self.dt!r}")
        tau = self.time_constant
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"action_time_constant must be a non-negative number of seconds, got {tau!r}")

    @property
    def rho(self) -> float:
        return 0.0 if self.time_constant == 0 else math.exp(-self.dt / self.time_constant)

    @property
    def gain(self) -> float:
        r2 = self.rho**2
        return math.sqrt((1.0 - r2) ** 3 / (1.0 + r2))

    def colour(self, white: ArrayLike, axis: int = 0) -> Array:
        """``F w`` along ``axis`` (time)."""
        rho = self.rho
        if rho == 0.0:
            return np.array(white, dtype=float)
        return lfilter([self.gain], [1.0, -2.0 * rho, rho * rho], np.asarray(white, dtype=float), axis=axis)

    def whiten(self, x: ArrayLike, axis: int = 0) -> Array:
        """``F⁻¹ x`` along ``axis`` (time): the inverse of :meth:`colour`."""
        rho = self.rho
        if rho == 0.0:
            return np.array(x, dtype=float)
        taps = np.array([1.0, -2.0 * rho, rho * rho]) / self.gain
        return lfilter(taps, [1.0], np.asarray(x, dtype=float), axis=axis)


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
    noise: ActionNoise | None = None,
    goal_mask: ArrayLike | None = None,
) -> RollOuts:
    """``n`` action-space roll-outs (eNAC): ``μ_θ(t) + σ ε_t``, ``ε`` coloured by ``noise`` (``None``:
    independent at every step).

    ``goal_mask`` ``(6,)``: the goal dimensions eNAC is to learn; their ``goal_std`` in the roll-outs is
    the action noise's level (the executed end pose wanders by that much around the goal), zero
    elsewhere. The generator advances the same way whatever the colour.
    """
    mu = np.asarray(mean_trajectory, dtype=float)
    if mu.ndim != 2 or mu.shape[1] != N_DIMS:
        raise ValueError(f"mean trajectory must have shape (N, 6), got {mu.shape}")
    std, _, scale = _levels(action_std, np.zeros(N_DIMS), gamma)
    if n < 0:
        raise ValueError(f"number of roll-outs must be non-negative, got {n}")
    mask = np.zeros(N_DIMS, dtype=bool) if goal_mask is None else np.asarray(goal_mask, dtype=bool)
    if mask.shape != (N_DIMS,):
        raise ValueError(f"goal_mask must be six booleans, got shape {mask.shape}")
    white = rng.standard_normal((n, *mu.shape))
    coloured = white if noise is None else noise.colour(white, axis=1)
    level = np.broadcast_to(scale * std, (n, N_DIMS))
    return RollOuts(
        np.broadcast_to(policy.weights, (n, *policy.weights.shape)),
        np.broadcast_to(policy.goal, (n, N_DIMS)),
        np.zeros((n, N_DIMS)),
        np.where(mask[None], level, 0.0),
        mu[None] + coloured * (scale * std)[None, None, :],
        level,
        0.0 if noise is None else noise.time_constant,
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
