"""PoWER (Kober & Peters 2009, 2011): policy learning by weighting exploration with the returns.

PoWER needs positive returns. The cost-to-go of roll-out ``k`` from step ``t`` (with its own, unprojected
control cost) is ``S_{t,k} = φ_k + Σ_{j≥t} (q_{j,k} + ½ r ‖θ_k‖² dt)``; the return-to-go is a monotone
positive transform of it (``transform``):

- ``"exp_range"`` (default): ``Q_{t,k} = exp(−β (S_{t,k} − min_l S_{t,l})/(max_l S_{t,l} − min_l S_{t,l}))``,
  all ones where the costs at ``t`` are equal. Unit-free, like PI²'s weighting, so one ``β`` serves any task.
- ``"exp"``: ``Q_{t,k} = exp(−β S_{t,k})``, Kober's form; its behaviour depends on the cost's scale.

Importance sampling keeps the ``n_best`` roll-outs with the highest total return ``Q_{0,k}`` (Kober's
code uses the best 10 of its history; our history is this update's new roll-outs plus the reused ones).

``form="per_step"`` (default) follows Kober's code with exploration constant during a roll-out: the
diagonal weighting ``W_t = diag(g_t²) / (Σ_j g_{t,j}² σ_k²)`` (``σ_k`` the roll-out's weight std in that
dimension, so reused roll-outs drawn with more noise weigh less), per weight ``j`` of dimension ``d``::

    θ' = θ + [Σ_k Σ_t W_t Q_{t,k}]⁻¹ Σ_k Σ_t W_t ε_k Q_{t,k}

``form="episodic"``: ``θ' = θ + Σ_k Q_{0,k} ε_k / σ_k² / Σ_k Q_{0,k} / σ_k²`` (``W = σ⁻²``, Kober's
first sample code). The goal, when explored, is always updated episodically the same way
(``W = σ_g⁻²``, returns ``Q_{0,k}``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.rollouts import Costs, RollOuts, check_inputs, control_costs

Array = NDArray[np.float64]
Form = Literal["per_step", "episodic"]
Transform = Literal["exp_range", "exp"]


@dataclass(frozen=True)
class PowerSettings:
    """``form`` per-step or episodic; ``transform`` and ``beta`` of the returns; ``n_best`` roll-outs kept
    by importance sampling (``None``: all)."""

    form: Form = "per_step"
    transform: Transform = "exp_range"
    beta: float = 10.0
    n_best: int | None = 5

    def __post_init__(self) -> None:
        if self.form not in ("per_step", "episodic"):
            raise ValueError(f"PoWER form must be 'per_step' or 'episodic', got {self.form!r}")
        if self.transform not in ("exp_range", "exp"):
            raise ValueError(f"PoWER transform must be 'exp_range' or 'exp', got {self.transform!r}")
        if not (math.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"PoWER beta must be positive and finite, got {self.beta!r}")
        if self.n_best is not None and (not isinstance(self.n_best, int) or self.n_best < 1):
            raise ValueError(f"PoWER n_best must be a positive integer or None, got {self.n_best!r}")


def power_returns(
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: PowerSettings = PowerSettings(),
) -> Array:
    """Positive returns-to-go ``Q`` ``(B, N)`` (per step) or returns ``Q_0`` ``(B,)`` (episodic)."""
    ctrl = control_costs(rollouts.weights, costs.control_weight, basis.dt)  # (B,)
    per_step = costs.state + ctrl[:, None]
    to_go = np.cumsum(per_step[:, ::-1], axis=1)[:, ::-1] + costs.terminal[:, None]  # (B, N)
    if settings.form == "episodic":
        to_go = to_go[:, :1]
    if settings.transform == "exp":
        q = np.exp(-settings.beta * to_go)
    else:
        lo = to_go.min(axis=0, keepdims=True)
        span = to_go.max(axis=0, keepdims=True) - lo
        flat = span <= 1e-12 * np.maximum(1.0, np.abs(lo))
        q = np.exp(np.where(flat, 0.0, -settings.beta * (to_go - lo) / np.where(flat, 1.0, span)))
    return q[:, 0] if settings.form == "episodic" else q


def power_update(
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: PowerSettings = PowerSettings(),
) -> Policy:
    """The next policy after one PoWER update, with returns from :func:`power_returns`."""
    check_inputs(policy, rollouts, costs, basis)
    returns = power_returns(rollouts, costs, basis, settings)
    return power_update_from_returns(policy, rollouts, returns, basis, settings)


def power_update_from_returns(
    policy: Policy,
    rollouts: RollOuts,
    returns: ArrayLike,
    basis: PolicyBasis,
    settings: PowerSettings = PowerSettings(),
) -> Policy:
    """PoWER from given returns: ``(B, N)`` returns-to-go for ``"per_step"``, ``(B,)`` for ``"episodic"``.

    ``ValueError`` for negative, non-finite or all-zero returns (PoWER is an EM step: its weights must be
    a distribution).
    """
    q = np.asarray(returns, dtype=float)
    b = rollouts.count
    want = (b, basis.n_steps) if settings.form == "per_step" else (b,)
    if q.shape != want:
        raise ValueError(f"PoWER {settings.form} returns must have shape {want}, got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("PoWER returns contain NaN or infinite values")
    if np.any(q < 0):
        raise ValueError(f"PoWER returns must be non-negative (got a minimum of {float(q.min())!r})")
    if policy.n_basis != basis.n_basis or rollouts.weights.shape[2] != basis.n_basis:
        raise ValueError("policy, roll-outs and basis disagree on the number of basis functions")
    q0 = q[:, 0] if q.ndim == 2 else q
    keep = np.argsort(-q0, kind="stable")[: settings.n_best or b]
    q, q0 = q[keep], q0[keep]
    if not np.any(q0 > 0):
        raise ValueError("PoWER returns of the best roll-outs are all zero: nothing to weight by")
    sel = rollouts.select(keep)
    eps = sel.weights - policy.weights[None]  # (n, 6, K)
    inv_var = _inverse(sel.weight_std**2)  # (n, 6)

    if settings.form == "per_step":
        g2 = basis.features**2
        share = g2 / np.maximum(g2.sum(axis=1, keepdims=True), 1e-300)  # (N, K): g_{t,j}² / Σ_i g_{t,i}²
        qw = q @ share  # (n, K): Σ_t share_{t,j} Q_{t,k}
        num = np.einsum("bdk,bk,bd->dk", eps, qw, inv_var)
        den = np.einsum("bk,bd->dk", qw, inv_var)
    else:
        num = np.einsum("bdk,b,bd->dk", eps, q0, inv_var)
        den = np.einsum("b,bd->d", q0, inv_var)[:, None] * np.ones_like(num)
    d_theta = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)

    inv_gvar = _inverse(sel.goal_std**2)
    num_g = np.einsum("bd,b,bd->d", sel.goals - policy.goal[None], q0, inv_gvar)
    den_g = np.einsum("b,bd->d", q0, inv_gvar)
    d_goal = np.where(den_g > 0, num_g / np.where(den_g > 0, den_g, 1.0), 0.0)
    return Policy(policy.weights + d_theta, policy.goal + d_goal)


def _inverse(var: Array) -> Array:
    """``1/var`` where explored, 0 where not (an unexplored dimension has no exploration to weight)."""
    return np.where(var > 0, 1.0 / np.where(var > 0, var, 1.0), 0.0)


# The learner contract (``common.vocabulary``: adding a learner).
SETTINGS = PowerSettings
UPDATE = power_update
