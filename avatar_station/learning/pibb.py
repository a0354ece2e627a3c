"""PI^BB (Stulp & Sigaud 2013): PI²'s weighting applied once per episode, a black-box update::

    P_k = exp(−h (J_k − min J)/(max J − min J)) / Σ_l (same)
    θ'  = Σ_k P_k θ_k,    g' = Σ_k P_k g_k          (g moves only if it was explored)

with ``J_k`` the total cost (:func:`~avatar_station.learning.rollouts.total_costs`). Equivalent to
``θ + Σ_k P_k ε_k`` with ``ε`` against the current mean, which is what makes reused roll-outs count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.rollouts import Costs, RollOuts, check_inputs, cost_weights, total_costs


@dataclass(frozen=True)
class PibbSettings:
    """``h``: the eliteness of the exponential weighting (10, as PI²)."""

    h: float = 10.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.h) and self.h > 0):
            raise ValueError(f"PI^BB h must be positive and finite, got {self.h!r}")


def pibb_update(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: PibbSettings = PibbSettings(),
) -> Policy:
    """The next policy after one PI^BB update."""
    check_inputs(policy, rollouts, costs, basis)
    p = cost_weights(total_costs(rollouts, costs, basis), settings.h)
    d_theta = (p[:, None, None] * (rollouts.weights - policy.weights[None])).sum(axis=0)
    d_goal = p @ (rollouts.goals - policy.goal[None])
    return Policy(policy.weights + d_theta, policy.goal + d_goal)


# The learner contract (``common.vocabulary``: adding a learner).
SETTINGS = PibbSettings
UPDATE = pibb_update
