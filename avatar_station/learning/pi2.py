"""PI² per time step (Theodorou, Buchli, Schaal 2010), with goal learning (Stulp et al. 2011).

With ``R = r I_K`` per dimension the projection ``M_t = R⁻¹ g_t g_tᵀ / (g_tᵀ R⁻¹ g_t)`` is
``g_t g_tᵀ / ‖g_t‖²``, so ``M_t ε_{k,d} = a_{t,k,d} g_t`` with the scalar ``a = g_tᵀ ε_{k,d} / ‖g_t‖²``::

    S_{i,k} = φ_k + Σ_{j≥i} q_{j,k} + Σ_{j>i} ½ r dt Σ_d ‖θ_d + M_j ε_{k,d}‖²     cost-to-go
    P_{i,k} = exp(−h (S_{i,k} − min_l S_{i,l})/(max_l S_{i,l} − min_l S_{i,l})), normalised over k
    δθ_i    = Σ_k P_{i,k} M_i ε_k
    [δθ]_j  = Σ_i (N − i) ψ_j(t_i) [δθ_i]_j / Σ_i (N − i) ψ_j(t_i)
    δg      = Σ_k P_{0,k} ε^g_k          (goal learning: whole-trajectory probabilities, no projection)

One probability per step and roll-out is shared by all six dimensions: the state cost is shared and the
control cost is summed over the dimensions, as in ``J`` (the ROS ``policy_improvement`` code instead gives
each dimension probabilities from the state cost plus that dimension's own control cost). All ``P_{i,k}``
are equal when the costs at step ``i`` are all equal. Unexplored dimensions have ``ε = 0`` and do not move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.rollouts import Costs, RollOuts, check_inputs, cost_weights


@dataclass(frozen=True)
class Pi2Settings:
    """``h``: the eliteness of the exponential weighting (10 in the paper)."""

    h: float = 10.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.h) and self.h > 0):
            raise ValueError(f"PI² h must be positive and finite, got {self.h!r}")


def pi2_update(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: Pi2Settings = Pi2Settings(),
) -> Policy:
    """The next policy after one PI² update over ``rollouts`` (new and reused alike)."""
    check_inputs(policy, rollouts, costs, basis)
    g = basis.features  # (N, K)
    gg = np.maximum(np.sum(g**2, axis=1), 1e-300)  # (N,)
    eps = rollouts.weights - policy.weights[None]  # (B, 6, K)
    eps_g = rollouts.goals - policy.goal[None]  # (B, 6)

    # M_t ε_{k,d} = a[t, k, d] g_t
    a = np.einsum("nk,bdk->nbd", g, eps) / gg[:, None, None]
    theta_g = g @ policy.weights.T  # (N, 6): g_tᵀ θ_d
    theta_sq = float(np.sum(policy.weights**2))
    # ‖θ_d + a g_t‖² = ‖θ_d‖² + 2 a g_tᵀθ_d + a² ‖g_t‖², summed over d
    norm_sq = theta_sq + np.sum(2.0 * a * theta_g[:, None, :] + a**2 * gg[:, None, None], axis=2)  # (N, B)
    control = 0.5 * costs.control_weight * basis.dt * norm_sq

    state_to_go = np.cumsum(costs.state.T[::-1], axis=0)[::-1] + costs.terminal[None, :]  # Σ_{j≥i} q_j + φ
    control_after = np.cumsum(control[::-1], axis=0)[::-1] - control  # Σ_{j>i}
    to_go = state_to_go + control_after  # (N, B)
    p = cost_weights(to_go, settings.h, axis=1)  # (N, B)

    v = np.einsum("nb,nbd->nd", p, a)  # δθ_i = v[i, d] g_i
    n = basis.n_steps
    w = (n - np.arange(n))[:, None] * basis.kernels  # (N, K): (N − i) ψ_j(t_i)
    d_theta = np.einsum("nd,nk->dk", v, w * g) / np.maximum(w.sum(axis=0), 1e-300)[None, :]
    d_goal = p[0] @ eps_g
    return Policy(policy.weights + d_theta, policy.goal + d_goal)


# The learner contract (``common.vocabulary``: adding a learner).
SETTINGS = Pi2Settings
UPDATE = pi2_update
