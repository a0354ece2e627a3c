"""eNAC (Peters & Schaal 2008), episodic natural actor-critic, with action-space exploration.

Each roll-out executes the mean trajectory plus Gaussian noise at every step,
``a_{t,k} = μ_θ,g(t) + σ_k ε_{t,k}``, per dimension (``σ`` in metres/radians), the noise coloured in time
(``exploration.ActionNoise``: ``ε = F w``, ``w`` white, so the roll-out's covariance is ``σ² F Fᵀ``). With
``J_d(t) = [∂μ_d(t)/∂θ_d, ∂μ_d(t)/∂g_d] = [G_t, h_d(t)]`` (the DMP's weight and goal responses)::

    ψ_{k,d} = (F⁻¹ J_d)ᵀ F⁻¹ ε_{k,d} / σ_{k,d}²    compatible features, ε = a − μ against the *current* mean
    R_k     = −J_k
    [w; b]  = argmin Σ_k (ψ_kᵀ w + b − R_k)² + λ ‖w‖²      b the baseline, not penalised

With independent noise (``F = I``) this is the textbook ``ψ = Σ_t ε_t J_t / σ²``. The goal enters only in
the dimensions the roll-outs mark (``RollOuts.goal_std > 0``: goal learning on); there the executed end
pose wanders around the goal with the noise, so the regression sees how the cost depends on it. Shape
alone cannot move the end pose (the forcing term fades with the phase).

Solved by centring ``ψ`` and ``R`` (which fits ``b``) and the dual ridge form
``w = Ψ_cᵀ (Ψ_c Ψ_cᵀ + λ I)⁻¹ R_c`` (the primal form when roll-outs outnumber parameters), with
``λ = ridge · trace(Ψ_c Ψ_cᵀ)/B``: with 7–9 roll-outs and ``6 K`` parameters the regression is
under-determined, and the ridge makes it the minimum-norm fit (a large ``ridge`` tends to the plain
likelihood-ratio gradient).

Step-size rule: ``θ ← θ + α w_θ``, ``g ← g + α w_g`` with ``α`` such that the mean trajectory moves by at
most ``step`` times the current action noise ``σ_d`` (the smallest among the roll-outs, i.e. the newest)
in any explored dimension at any instant: ``α = step / max_d max_t |J_d w_d|_t / σ_d``. It is unit-free
and decays with the exploration (the default, 2 σ, moves the mean by up to 1 cm per update at the
default 5 mm noise).

The control cost is the same for every roll-out (the weights are not perturbed), so it does not enter
the regression.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from avatar_station.learning.exploration import ActionNoise
from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.rollouts import Costs, RollOuts, check_inputs, total_costs
from common.dmp import N_DIMS

Array = NDArray[np.float64]
GOAL_PROBE = 0.01  # m or rad: the goal step of the finite difference (the roll-out is affine in the goal)


@dataclass(frozen=True)
class EnacSettings:
    """``ridge``: relative ridge ``λ``; ``step``: the trajectory step in units of the action noise."""

    ridge: float = 0.1
    step: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ridge) and self.ridge > 0):
            raise ValueError(f"eNAC ridge must be positive and finite, got {self.ridge!r}")
        if not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"eNAC step must be positive and finite, got {self.step!r}")


class EnacGradient(NamedTuple):
    """The natural-gradient estimate (ascent direction of ``−J``): ``weights`` ``(6, K)``, ``goal`` ``(6,)``
    (zero where the goal is not learned), and the fitted baseline ``b``."""

    weights: Array
    goal: Array
    baseline: float


def goal_response(policy: Policy, basis: PolicyBasis) -> Array:
    """``h_d(t) = ∂μ_d(t)/∂g_d`` ``(N, 6)``: how the mean trajectory moves per unit of goal, per dimension
    (the DMP's dimensions are independent and its roll-out affine in the goal)."""
    mu = basis.mean_trajectory(policy)
    goals = policy.goal[None] + GOAL_PROBE * np.eye(N_DIMS)
    weights = np.broadcast_to(policy.weights, (N_DIMS, *policy.weights.shape))
    moved = basis.trajectories(weights, goals)  # (6, N, 6): row e moves goal e
    return np.stack([(moved[e, :, e] - mu[:, e]) / GOAL_PROBE for e in range(N_DIMS)], axis=1)


def enac_gradient(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: EnacSettings = EnacSettings(),
) -> EnacGradient:
    """The natural-gradient estimate and the baseline (module docstring)."""
    check_inputs(policy, rollouts, costs, basis)
    if rollouts.trajectories is None or rollouts.action_std is None:
        raise ValueError("eNAC needs action-space roll-outs (trajectories and action_std)")
    if rollouts.count < 2:
        raise ValueError(
            f"eNAC's regression with a baseline needs at least 2 roll-outs, got {rollouts.count}"
        )
    noise = ActionNoise(basis.dt, rollouts.action_time_constant)
    eps = noise.whiten(rollouts.trajectories - basis.mean_trajectory(policy)[None], axis=1)  # (B, N, 6)
    var = rollouts.action_std**2
    inv_var = np.where(var > 0, 1.0 / np.where(var > 0, var, 1.0), 0.0)  # (B, 6)
    psi = np.einsum("nk,bnd->bdk", noise.whiten(basis.response), eps) * inv_var[:, :, None]  # (B, 6, K)
    goals = _goal_dims(rollouts)
    parts = [psi.reshape(rollouts.count, -1)]
    if goals.any():
        h = noise.whiten(goal_response(policy, basis))  # (N, 6)
        psi_g = np.einsum("nd,bnd->bd", h, eps) * inv_var  # (B, 6)
        parts.append(psi_g[:, goals])
    x = np.concatenate(parts, axis=1)
    y = -total_costs(rollouts, costs, basis)
    x_mean, y_mean = x.mean(axis=0), float(y.mean())
    xc, yc = x - x_mean, y - y_mean
    scale = float(np.sum(xc**2)) / rollouts.count  # trace(Ψ_c Ψ_cᵀ) / B
    n_w = policy.weights.size
    if not scale > 0:
        return EnacGradient(np.zeros_like(policy.weights), np.zeros(N_DIMS), y_mean)
    lam = settings.ridge * scale
    if x.shape[0] <= x.shape[1]:  # dual form: a B × B system (the usual case, B ≪ 6K)
        w = xc.T @ np.linalg.solve(xc @ xc.T + lam * np.eye(x.shape[0]), yc)
    else:
        w = np.linalg.solve(xc.T @ xc + lam * np.eye(x.shape[1]), xc.T @ yc)
    w_goal = np.zeros(N_DIMS)
    w_goal[goals] = w[n_w:]
    return EnacGradient(w[:n_w].reshape(policy.weights.shape), w_goal, y_mean - float(x_mean @ w))


def _goal_dims(rollouts: RollOuts) -> NDArray[np.bool_]:
    """The goal dimensions the roll-outs explore (goal learning on there), ``(6,)``."""
    assert rollouts.action_std is not None  # checked by the caller: action-space roll-outs
    return np.asarray((rollouts.goal_std > 0).any(axis=0) & (rollouts.action_std > 0).any(axis=0))


def enac_update(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: EnacSettings = EnacSettings(),
) -> Policy:
    """The next policy after one eNAC step (the shape, and the goal where the roll-outs explore it)."""
    grad = enac_gradient(policy, rollouts, costs, basis, settings)
    sigma = rollouts.action_std.min(axis=0)  # type: ignore[union-attr]
    explored = sigma > 0
    if not np.any(explored):
        return policy
    w = np.where(explored[:, None], grad.weights, 0.0)
    w_goal = np.where(explored, grad.goal, 0.0)
    change = basis.response @ w.T  # (N, 6): the mean trajectory's change per unit step
    if np.any(w_goal != 0):
        change = change + goal_response(policy, basis) * w_goal[None, :]
    move = np.abs(change).max(axis=0)
    ratio = np.where(explored, move / np.where(explored, sigma, 1.0), 0.0)
    peak = float(ratio.max())
    if not peak > 0:
        return policy
    alpha = settings.step / peak
    return Policy(policy.weights + alpha * w, policy.goal + alpha * w_goal)


# The learner contract (``common.vocabulary``: adding a learner).
SETTINGS = EnacSettings
UPDATE = enac_update
