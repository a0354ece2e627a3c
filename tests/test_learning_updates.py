"""The pure learner updates against slow, literal references of their equations, their properties, and bad
input. The references loop over roll-outs and time steps with the full matrices (``M_t``, ``W_t``) exactly
as written in ``docs/algorithms.md#policy-search`` and the cited code, so the vectorised updates are checked
term by term."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from avatar_station.learning import (
    ActionNoise,
    Costs,
    EnacSettings,
    ExplorationSettings,
    Pi2Settings,
    PibbSettings,
    Policy,
    PolicyBasis,
    PowerSettings,
    RollOuts,
    cost_weights,
    enac_gradient,
    enac_update,
    goal_response,
    pi2_update,
    pibb_update,
    power_returns,
    power_update,
    power_update_from_returns,
    sample_actions,
    sample_parameters,
    total_costs,
    weight_std,
)
from avatar_station.learning.viapoint import minimum_jerk_demo
from common.dmp import fit

R_WEIGHT = 1e-4


@pytest.fixture(scope="module")
def basis() -> PolicyBasis:
    return PolicyBasis.from_dmp(fit(*minimum_jerk_demo(duration=0.5), n_basis=8))


def _problem(
    basis: PolicyBasis, b: int = 6, seed: int = 0, learn_goal: bool = True
) -> tuple[Policy, RollOuts, Costs]:
    rng = np.random.default_rng(seed)
    policy = Policy.from_dmp(basis.dmp)
    ex = ExplorationSettings(learn_goal=learn_goal)
    ro = sample_parameters(policy, b, weight_std(ex, basis.response), ex.goal_std_vector(), 1.0, rng)
    costs = Costs(rng.uniform(0.0, 1.0, (b, basis.n_steps)), rng.uniform(0.0, 5.0, b), R_WEIGHT)
    return policy, ro, costs


# ---------------------------------------------------------------------- slow references
def _softmax_h(s: np.ndarray, h: float) -> np.ndarray:
    if s.max() == s.min():
        return np.full(s.shape, 1.0 / s.size)
    p = np.exp(-h * (s - s.min()) / (s.max() - s.min()))
    return p / p.sum()


def pi2_reference(
    policy: Policy, ro: RollOuts, costs: Costs, basis: PolicyBasis, h: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    n, k = basis.n_steps, basis.n_basis
    r = costs.control_weight
    big_r = r * np.eye(k)
    r_inv = np.eye(k) / r if r > 0 else np.eye(k)  # M_t does not depend on the scale of R
    m = [r_inv @ np.outer(g, g) / (g @ r_inv @ g) for g in basis.features]
    theta = policy.weights
    eps = [ro.weights[i] - theta for i in range(ro.count)]
    ctrl = np.zeros((n, ro.count))
    for j in range(n):
        for i, e in enumerate(eps):
            ctrl[j, i] = sum(
                0.5 * (theta[d] + m[j] @ e[d]) @ big_r @ (theta[d] + m[j] @ e[d]) * basis.dt for d in range(6)
            )
    d_theta_i = np.zeros((n, 6, k))
    p0 = None
    for t in range(n):
        s = np.array(
            [costs.terminal[i] + costs.state[i, t:].sum() + ctrl[t + 1 :, i].sum() for i in range(ro.count)]
        )
        p = _softmax_h(s, h)
        if t == 0:
            p0 = p
        for i, e in enumerate(eps):
            for d in range(6):
                d_theta_i[t, d] += p[i] * (m[t] @ e[d])
    d_theta = np.zeros((6, k))
    for d in range(6):
        for j in range(k):
            w = np.array([(n - t) * basis.kernels[t, j] for t in range(n)])
            d_theta[d, j] = (w * d_theta_i[:, d, j]).sum() / w.sum()
    assert p0 is not None
    d_goal = sum(p0[i] * (ro.goals[i] - policy.goal) for i in range(ro.count))
    return theta + d_theta, policy.goal + d_goal


def power_per_step_reference(
    policy: Policy, ro: RollOuts, q: np.ndarray, basis: PolicyBasis, n_best: int
) -> np.ndarray:
    """Kober's sample code: the best roll-outs by return, W_t = φ_t² / Σ φ_t² σ² with φ the normalised
    (not phase-gated) basis, nominator Σ W ε Q and denominator Σ W Q, per weight."""
    phi = basis.kernels / basis.kernels.sum(axis=1, keepdims=True)
    order = sorted(range(ro.count), key=lambda i: -q[i, 0])[:n_best]
    new = policy.weights.copy()
    for d in range(6):
        nom = np.zeros(basis.n_basis)
        dnom = np.zeros(basis.n_basis)
        for i in order:
            var = np.full(basis.n_basis, ro.weight_std[i, d] ** 2)
            explore = ro.weights[i, d] - policy.weights[d]
            for t in range(basis.n_steps):
                w = phi[t] ** 2 / np.sum(phi[t] ** 2 * var)
                nom += w * explore * q[i, t]
                dnom += w * q[i, t]
        new[d] = policy.weights[d] + nom / dnom
    return new


# ---------------------------------------------------------------------- PI², PI^BB
def test_pi2_matches_the_literal_equations_with_goal(basis: PolicyBasis) -> None:
    policy, ro, costs = _problem(basis)
    new = pi2_update(policy, ro, costs, basis)
    w_ref, g_ref = pi2_reference(policy, ro, costs, basis)
    np.testing.assert_allclose(new.weights, w_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(new.goal, g_ref, rtol=1e-12, atol=1e-12)
    assert not np.allclose(new.weights, policy.weights)
    assert not np.allclose(new.goal, policy.goal)


def test_pi2_control_cost_changes_the_update(basis: PolicyBasis) -> None:
    """The projected control term enters the cost-to-go: a large ``r`` changes which roll-outs win."""
    policy, ro, costs = _problem(basis)
    heavy = Costs(costs.state, costs.terminal, 1e-2)
    a = pi2_update(policy, ro, costs, basis)
    b = pi2_update(policy, ro, heavy, basis)
    w_ref, _ = pi2_reference(policy, ro, heavy, basis)
    np.testing.assert_allclose(b.weights, w_ref, rtol=1e-9, atol=1e-9)
    assert not np.allclose(a.weights, b.weights)


def test_pi2_with_equal_costs_uses_uniform_weights(basis: PolicyBasis) -> None:
    policy, ro, _ = _problem(basis)
    flat = Costs(np.ones((ro.count, basis.n_steps)), np.ones(ro.count), 0.0)
    new = pi2_update(policy, ro, flat, basis)
    np.testing.assert_allclose(new.goal, ro.goals.mean(axis=0), atol=1e-12)
    w_ref, _ = pi2_reference(policy, ro, flat, basis)
    np.testing.assert_allclose(new.weights, w_ref, rtol=1e-9, atol=1e-9)


def test_pi2_goal_update_equals_pibb_when_only_the_goal_explores(basis: PolicyBasis) -> None:
    """With no shape noise, PI²'s P_0 is PI^BB's episodic weighting: the goals must agree."""
    rng = np.random.default_rng(4)
    policy = Policy.from_dmp(basis.dmp)
    ro = sample_parameters(policy, 7, np.zeros(6), np.array([0.04, 0.04, 0.04, 0, 0, 0]), 1.0, rng)
    costs = Costs(rng.uniform(0, 1, (7, basis.n_steps)), rng.uniform(0, 5, 7), R_WEIGHT)
    a, b = pi2_update(policy, ro, costs, basis), pibb_update(policy, ro, costs, basis)
    np.testing.assert_allclose(a.goal, b.goal, atol=1e-12)
    np.testing.assert_allclose(a.weights, policy.weights, atol=1e-12)


def test_pibb_is_the_softmax_weighted_mean_of_the_samples(basis: PolicyBasis) -> None:
    policy, ro, costs = _problem(basis)
    new = pibb_update(policy, ro, costs, basis, PibbSettings(h=5.0))
    j = (
        costs.terminal
        + costs.state.sum(axis=1)
        + basis.n_steps * 0.5 * R_WEIGHT * basis.dt * np.sum(ro.weights**2, axis=(1, 2))
    )
    np.testing.assert_allclose(total_costs(ro, costs, basis), j)
    p = _softmax_h(j, 5.0)
    np.testing.assert_allclose(new.weights, np.tensordot(p, ro.weights, axes=1), atol=1e-9)
    np.testing.assert_allclose(new.goal, p @ ro.goals, atol=1e-12)


def test_cost_weights_guard_and_elitism() -> None:
    np.testing.assert_array_equal(cost_weights([3.0, 3.0, 3.0], 10.0), [1 / 3, 1 / 3, 1 / 3])
    p = cost_weights([0.0, 1.0, 2.0], 10.0)
    np.testing.assert_allclose(p, np.exp([0, -5, -10]) / np.exp([0, -5, -10]).sum())
    assert p.sum() == pytest.approx(1.0)


# ---------------------------------------------------------------------- PoWER
def test_power_per_step_matches_kobers_code(basis: PolicyBasis) -> None:
    policy, ro, costs = _problem(basis, b=8, learn_goal=False)
    # reused roll-outs were drawn with more noise: they must weigh less
    ro = RollOuts(ro.weights, ro.goals, ro.weight_std * np.linspace(1.0, 2.0, 8)[:, None], ro.goal_std)
    settings = PowerSettings(n_best=5)
    q = power_returns(ro, costs, basis, settings)
    assert q.shape == (8, basis.n_steps) and np.all(q > 0) and np.all(q <= 1)
    new = power_update(policy, ro, costs, basis, settings)
    np.testing.assert_allclose(new.weights, power_per_step_reference(policy, ro, q, basis, 5), rtol=1e-9)


def test_power_returns_are_the_transformed_cost_to_go(basis: PolicyBasis) -> None:
    _, ro, costs = _problem(basis)
    ctrl = 0.5 * R_WEIGHT * basis.dt * np.sum(ro.weights**2, axis=(1, 2))
    to_go = np.array(
        [
            [costs.terminal[i] + (costs.state[i, t:] + ctrl[i]).sum() for t in range(basis.n_steps)]
            for i in range(6)
        ]
    )
    q = power_returns(ro, costs, basis, PowerSettings(transform="exp", beta=0.3))
    np.testing.assert_allclose(q, np.exp(-0.3 * to_go), rtol=1e-12)
    q = power_returns(ro, costs, basis, PowerSettings(beta=10.0))
    for t in (0, 20, basis.n_steps - 1):
        span = to_go[:, t].max() - to_go[:, t].min()
        np.testing.assert_allclose(q[:, t], np.exp(-10.0 * (to_go[:, t] - to_go[:, t].min()) / span))
    episodic = power_returns(ro, costs, basis, PowerSettings(form="episodic"))
    np.testing.assert_allclose(episodic, q[:, 0])


def test_power_episodic_is_the_return_weighted_mean_of_the_best(basis: PolicyBasis) -> None:
    policy, ro, _ = _problem(basis, b=6)
    returns = np.array([0.1, 0.9, 0.0, 0.5, 0.3, 0.2])
    new = power_update_from_returns(policy, ro, returns, basis, PowerSettings(form="episodic", n_best=3))
    best = [1, 3, 4]
    r = returns[best]
    eps = ro.weights[best] - policy.weights
    np.testing.assert_allclose(
        new.weights, policy.weights + np.tensordot(r, eps, axes=1) / r.sum(), atol=1e-12
    )
    eps_g = ro.goals[best] - policy.goal
    np.testing.assert_allclose(new.goal, policy.goal + r @ eps_g / r.sum(), atol=1e-12)


def test_power_rejects_negative_nonfinite_and_zero_returns(basis: PolicyBasis) -> None:
    policy, ro, _ = _problem(basis, b=4)
    episodic = PowerSettings(form="episodic")
    with pytest.raises(ValueError, match="non-negative"):
        power_update_from_returns(policy, ro, np.array([1.0, -0.5, 1.0, 1.0]), basis, episodic)
    with pytest.raises(ValueError, match="NaN"):
        power_update_from_returns(policy, ro, np.array([1.0, np.nan, 1.0, 1.0]), basis, episodic)
    with pytest.raises(ValueError, match="all zero"):
        power_update_from_returns(policy, ro, np.zeros(4), basis, episodic)
    with pytest.raises(ValueError, match="shape"):
        power_update_from_returns(policy, ro, np.ones(4), basis, PowerSettings())  # per-step wants (B, N)
    with pytest.raises(ValueError, match="n_best"):
        PowerSettings(n_best=0)


# ---------------------------------------------------------------------- eNAC
def _enac_problem(
    basis: PolicyBasis, n: int, seed: int, tau: float = 0.0, goal: bool = False
) -> tuple[Policy, RollOuts, np.ndarray]:
    policy = Policy.from_dmp(basis.dmp)
    mu = basis.mean_trajectory(policy)
    std = np.array([0.004, 0.002, 0.003, 0.0, 0.0, 0.0])
    noise = ActionNoise(basis.dt, tau) if tau > 0 else None
    mask = np.array([True, True, False, False, False, False]) if goal else None
    ro = sample_actions(policy, mu, n, std, 1.0, np.random.default_rng(seed), noise, mask)
    return policy, ro, mu


def test_enac_regression_matches_least_squares_with_baseline_and_ridge(basis: PolicyBasis) -> None:
    policy, ro, _ = _enac_problem(basis, 9, 0)
    rng = np.random.default_rng(1)
    costs = Costs(np.zeros((9, basis.n_steps)), rng.uniform(0, 3, 9), R_WEIGHT)
    settings = EnacSettings(ridge=0.3)
    w, w_goal, b = enac_gradient(policy, ro, costs, basis, settings)
    assert np.all(w_goal == 0.0)  # no goal learning marked: the goal is not in the regression

    eps = ro.trajectories - basis.mean_trajectory(policy)
    psi = np.zeros((9, 6 * basis.n_basis))
    for i in range(9):
        for d in range(6):
            if ro.action_std[i, d] > 0:
                psi[i, d * basis.n_basis : (d + 1) * basis.n_basis] = (
                    basis.response.T @ eps[i, :, d] / ro.action_std[i, d] ** 2
                )
    ret = -total_costs(ro, costs, basis)
    pc = psi - psi.mean(axis=0)
    lam = 0.3 * np.trace(pc @ pc.T) / 9
    a = np.block([[psi, np.ones((9, 1))], [np.sqrt(lam) * np.eye(psi.shape[1]), np.zeros((psi.shape[1], 1))]])
    y = np.concatenate([ret, np.zeros(psi.shape[1])])
    sol = np.linalg.lstsq(a, y, rcond=None)[0]
    np.testing.assert_allclose(w.ravel(), sol[:-1], rtol=1e-7, atol=1e-12 * np.abs(sol[:-1]).max())
    assert b == pytest.approx(sol[-1], rel=1e-9)


def test_enac_with_many_rollouts_estimates_the_natural_gradient(basis: PolicyBasis) -> None:
    """Cost ‖p(t_mid) − v‖²: the compatible regression's ``w`` solves ``F w = ∇R`` (``w`` the natural
    gradient), ``F = GᵀG/σ²``, ``∇R = −2 G_midᵀ(μ − v)``. ``F`` is ill-conditioned, so ``w`` itself is
    noisy along its weak directions; ``F w`` is the well-determined quantity to compare."""
    policy, ro, mu = _enac_problem(basis, 8000, 1)
    mid = basis.n_steps // 2
    v = mu[mid, :3] + np.array([0.01, -0.02, 0.015])
    err = ro.trajectories[:, mid, :3] - v
    costs = Costs(np.zeros((ro.count, basis.n_steps)), np.sum(err**2, axis=1), 0.0)
    w = enac_gradient(policy, ro, costs, basis, EnacSettings(ridge=1e-9)).weights
    g = basis.response
    for d in range(3):
        fisher = g.T @ g / ro.action_std[0, d] ** 2
        grad = -2.0 * g[mid] * (mu[mid, d] - v[d])
        fw = fisher @ w[d]
        assert fw @ grad / np.linalg.norm(fw) / np.linalg.norm(grad) > 0.85, d
        assert np.linalg.norm(fw - grad) < 0.5 * np.linalg.norm(grad), d
    assert np.all(w[3:] == 0.0)


def test_enac_with_coloured_noise_and_the_goal_matches_the_dense_likelihood_gradient(
    basis: PolicyBasis,
) -> None:
    """Coloured noise (``τ = 0.1 s``) and goal learning in x and y: the features are the score of the
    dense Gaussian ``N(μ, σ² F Fᵀ)`` over the whole trajectory, ``Jᵀ (σ² F Fᵀ)⁻¹ ε``, with ``F`` built
    from the filter's impulse response and ``J = [G, ∂μ/∂g]`` by finite differences of the roll-out."""
    policy, ro, mu = _enac_problem(basis, 9, 3, tau=0.1, goal=True)
    costs = Costs(np.zeros((9, basis.n_steps)), np.random.default_rng(4).uniform(0, 3, 9), 0.0)
    w, w_goal, b = enac_gradient(policy, ro, costs, basis, EnacSettings(ridge=0.2))

    n, k = basis.n_steps, basis.n_basis
    noise = ActionNoise(basis.dt, 0.1)
    impulse = noise.colour(np.eye(n)[:, 0])
    f = np.array([[impulse[i - j] if i >= j else 0.0 for j in range(n)] for i in range(n)])
    prec = np.linalg.inv(f @ f.T)
    h = np.zeros((n, 6))
    for d in range(6):
        g = policy.goal.copy()
        g[d] += 0.003
        h[:, d] = (basis.trajectories(policy.weights[None], g[None])[0, :, d] - mu[:, d]) / 0.003
    np.testing.assert_allclose(goal_response(policy, basis), h, rtol=1e-6, atol=1e-9)
    eps = ro.trajectories - mu
    rows = []
    for i in range(9):
        feats = [np.zeros(k) for _ in range(6)]
        goal_feats = []
        for d in range(3):
            feats[d] = basis.response.T @ prec @ eps[i, :, d] / ro.action_std[i, d] ** 2
        for d in range(2):  # the goal dimensions marked
            goal_feats.append(h[:, d] @ prec @ eps[i, :, d] / ro.action_std[i, d] ** 2)
        rows.append(np.concatenate([*feats, goal_feats]))
    psi = np.array(rows)
    ret = -costs.terminal
    pc = psi - psi.mean(axis=0)
    lam = 0.2 * np.trace(pc @ pc.T) / 9
    m = psi.shape[1]
    a = np.block([[psi, np.ones((9, 1))], [np.sqrt(lam) * np.eye(m), np.zeros((m, 1))]])
    sol = np.linalg.lstsq(a, np.concatenate([ret, np.zeros(m)]), rcond=None)[0]
    got = np.concatenate([w.ravel(), w_goal[:2]])
    np.testing.assert_allclose(got, sol[:-1], rtol=1e-5, atol=1e-9 * np.abs(sol[:-1]).max())
    assert b == pytest.approx(sol[-1], rel=1e-6)
    assert np.all(w_goal[2:] == 0.0)


def test_enac_step_with_the_goal_moves_the_mean_by_step_sigma_at_most(basis: PolicyBasis) -> None:
    policy, ro, mu = _enac_problem(basis, 9, 6, tau=0.1, goal=True)
    costs = Costs(np.zeros((9, basis.n_steps)), np.random.default_rng(2).uniform(0, 1, 9), 0.0)
    new = enac_update(policy, ro, costs, basis, EnacSettings(step=2.0))
    moved = np.abs(basis.mean_trajectory(new) - mu).max(axis=0)
    assert (moved[:3] / ro.action_std[0, :3]).max() == pytest.approx(2.0, rel=1e-6)
    assert np.all(new.goal[:2] != policy.goal[:2])  # the goal is learned where marked …
    np.testing.assert_array_equal(new.goal[2:], policy.goal[2:])  # … and nowhere else


def test_enac_step_moves_the_mean_trajectory_by_step_sigma_at_most(basis: PolicyBasis) -> None:
    policy, ro, mu = _enac_problem(basis, 9, 5)
    costs = Costs(np.zeros((9, basis.n_steps)), np.random.default_rng(0).uniform(0, 1, 9), 0.0)
    new = enac_update(policy, ro, costs, basis, EnacSettings(step=2.0))
    moved = np.abs(basis.mean_trajectory(new) - mu).max(axis=0)
    ratio = moved[:3] / ro.action_std[0, :3]
    assert ratio.max() == pytest.approx(2.0, rel=1e-6)
    assert np.all(moved[3:] == 0.0)
    np.testing.assert_array_equal(new.goal, policy.goal)


# ---------------------------------------------------------------------- purity and bad input
@pytest.mark.parametrize("update", [pi2_update, pibb_update, power_update])
def test_updates_are_pure_and_deterministic(basis: PolicyBasis, update: Callable[..., Policy]) -> None:
    policy, ro, costs = _problem(basis)
    before = (policy.weights.copy(), ro.weights.copy(), costs.state.copy())
    a, b = update(policy, ro, costs, basis), update(policy, ro, costs, basis)
    assert a == b and a is not policy
    np.testing.assert_array_equal(policy.weights, before[0])
    np.testing.assert_array_equal(ro.weights, before[1])
    np.testing.assert_array_equal(costs.state, before[2])
    with pytest.raises(ValueError):
        policy.weights[0, 0] = 1.0  # read-only: nobody can mutate a policy in place


@pytest.mark.parametrize("update", [pi2_update, pibb_update, power_update, enac_update])
def test_bad_inputs_raise_clear_errors(basis: PolicyBasis, update: Callable[..., Policy]) -> None:
    if update is enac_update:
        policy, ro, _ = _enac_problem(basis, 5, 0)
    else:
        policy, ro, _ = _problem(basis, b=5)
    n = basis.n_steps
    with pytest.raises(ValueError, match="4 cost rows for 5 roll-outs"):
        update(policy, ro, Costs(np.zeros((4, n)), np.zeros(4)), basis)
    with pytest.raises(ValueError, match="steps"):
        update(policy, ro, Costs(np.zeros((5, n - 1)), np.zeros(5)), basis)
    with pytest.raises(ValueError, match="basis functions"):
        update(Policy(np.zeros((6, 3)), policy.goal), ro, Costs(np.zeros((5, n)), np.zeros(5)), basis)


def test_costs_and_rollouts_reject_nonfinite_and_misshapen_values() -> None:
    with pytest.raises(ValueError, match="state costs contains NaN"):
        Costs(np.array([[0.0, np.nan]]), np.zeros(1))
    with pytest.raises(ValueError, match="terminal costs contains NaN"):
        Costs(np.zeros((1, 2)), np.array([np.inf]))
    with pytest.raises(ValueError, match="terminal costs must have shape"):
        Costs(np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="control_weight"):
        Costs(np.zeros((1, 2)), np.zeros(1), -1.0)
    with pytest.raises(ValueError, match=r"\(B, 6, K\)"):
        RollOuts(np.zeros((2, 5, 3)), np.zeros((2, 6)), np.zeros((2, 6)), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="weight_std must be non-negative"):
        RollOuts(np.zeros((2, 6, 3)), np.zeros((2, 6)), -np.ones((2, 6)), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="go together"):
        RollOuts(
            np.zeros((2, 6, 3)), np.zeros((2, 6)), np.zeros((2, 6)), np.zeros((2, 6)), np.zeros((2, 4, 6))
        )
    with pytest.raises(ValueError, match="h must be positive"):
        Pi2Settings(h=0.0)


def test_enac_needs_action_space_rollouts(basis: PolicyBasis) -> None:
    policy, ro, costs = _problem(basis)
    with pytest.raises(ValueError, match="action-space"):
        enac_update(policy, ro, costs, basis)
