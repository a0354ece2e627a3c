"""eNAC (Peters & Schaal 2008), episodic natural actor-critic, with action-space exploration.

Each roll-out executes the mean trajectory plus independent Gaussian noise at every step,
``a_{t,k} = μ_θ(t) + ε_{t,k}``, ``ε ~ N(0, σ_k²)`` per dimension (``σ`` in metres/radians). With
``∂μ_{θ,d}(t)/∂θ_d = G_t`` (the DMP's weight response)::

    ψ_{k,d} = Σ_t ε_{t,k,d} G_t / σ_{k,d}²         (compatible features, ε against the *current* mean)
    R_k     = −J_k
    [w; b]  = argmin Σ_k (ψ_kᵀ w + b − R_k)² + λ ‖w‖²      b the baseline, not penalised

Solved by centring ``ψ`` and ``R`` (which fits ``b``) and the dual ridge form
``w = Ψ_cᵀ (Ψ_c Ψ_cᵀ + λ I)⁻¹ R_c`` (the primal form when roll-outs outnumber parameters), with
``λ = ridge · trace(Ψ_c Ψ_cᵀ)/B``: with 7–9 roll-outs and ``6 K`` parameters the regression is
under-determined, and the ridge makes it the minimum-norm fit (a large ``ridge`` tends to the plain
likelihood-ratio gradient).

Step-size rule: ``θ ← θ + α w`` with ``α`` such that the mean trajectory moves by at most ``step`` times
the current action noise ``σ_d`` (the smallest among the roll-outs, i.e. the newest) in any explored
dimension at any instant: ``α = step / max_d max_t |G w_d|_t / σ_d``. It is unit-free and decays with the
exploration (the default, 4 σ, moves the mean by up to 2 cm per update at the default 5 mm noise).

The control cost is the same for every roll-out (the weights are not perturbed), so it does not enter
the regression. eNAC here learns the shape only: its goal stays fixed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.rollouts import Costs, RollOuts, check_inputs, total_costs

Array = NDArray[np.float64]


@dataclass(frozen=True)
class EnacSettings:
    """``ridge``: relative ridge ``λ``; ``step``: the trajectory step in units of the action noise."""

    ridge: float = 0.1
    step: float = 4.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ridge) and self.ridge > 0):
            raise ValueError(f"eNAC ridge must be positive and finite, got {self.ridge!r}")
        if not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"eNAC step must be positive and finite, got {self.step!r}")


def enac_gradient(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: EnacSettings = EnacSettings(),
) -> tuple[Array, float]:
    """The natural-gradient estimate ``w`` ``(6, K)`` (ascent direction of ``−J``) and the baseline ``b``."""
    check_inputs(policy, rollouts, costs, basis)
    if rollouts.trajectories is None or rollouts.action_std is None:
        raise ValueError("eNAC needs action-space roll-outs (trajectories and action_std)")
    if rollouts.count < 2:
        raise ValueError(
            f"eNAC's regression with a baseline needs at least 2 roll-outs, got {rollouts.count}"
        )
    eps = rollouts.trajectories - basis.mean_trajectory(policy)[None]  # (B, N, 6)
    var = rollouts.action_std**2
    inv_var = np.where(var > 0, 1.0 / np.where(var > 0, var, 1.0), 0.0)  # (B, 6)
    psi = np.einsum("nk,bnd->bdk", basis.response, eps) * inv_var[:, :, None]  # (B, 6, K)
    x = psi.reshape(rollouts.count, -1)
    y = -total_costs(rollouts, costs, basis)
    x_mean, y_mean = x.mean(axis=0), float(y.mean())
    xc, yc = x - x_mean, y - y_mean
    scale = float(np.sum(xc**2)) / rollouts.count  # trace(Ψ_c Ψ_cᵀ) / B
    if not scale > 0:
        return np.zeros_like(policy.weights), y_mean
    lam = settings.ridge * scale
    if x.shape[0] <= x.shape[1]:  # dual form: a B × B system (the usual case, B ≪ 6K)
        w = xc.T @ np.linalg.solve(xc @ xc.T + lam * np.eye(x.shape[0]), yc)
    else:
        w = np.linalg.solve(xc.T @ xc + lam * np.eye(x.shape[1]), xc.T @ yc)
    return w.reshape(policy.weights.shape), y_mean - float(x_mean @ w)


def enac_update(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: EnacSettings = EnacSettings(),
) -> Policy:
    """The next policy after one eNAC step (shape only)."""
    w, _ = enac_gradient(policy, rollouts, costs, basis, settings)
    sigma = rollouts.action_std.min(axis=0)  # type: ignore[union-attr]
    explored = sigma > 0
    if not np.any(explored):
        return policy
    move = np.abs(basis.response @ w.T).max(axis=0)  # (6,): peak trajectory change per unit step
    ratio = np.where(explored, move / np.where(explored, sigma, 1.0), 0.0)
    peak = float(ratio.max())
    if not peak > 0:
        return policy
    w = np.where(explored[:, None], w, 0.0)
    return Policy(policy.weights + (settings.step / peak) * w, policy.goal)


# The learner contract (``common.vocabulary``: adding a learner).
SETTINGS = EnacSettings
UPDATE = enac_update
