"""Exploration: the metres-to-weights conversion (checked statistically), decay, masks, goal bounds."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_station.learning import (
    ActionNoise,
    ExplorationSettings,
    GoalBounds,
    Policy,
    PolicyBasis,
    decay,
    peak_deviation_std,
    sample_actions,
    sample_parameters,
    weight_std,
)
from avatar_station.learning.viapoint import minimum_jerk_demo
from common.dmp import fit


@pytest.fixture(scope="module")
def basis() -> PolicyBasis:
    return PolicyBasis.from_dmp(fit(*minimum_jerk_demo(duration=1.0), n_basis=30))


def _deviation_peak_std(basis: PolicyBasis, ex: ExplorationSettings, gamma: float, n: int) -> np.ndarray:
    policy = Policy.from_dmp(basis.dmp)
    ro = sample_parameters(
        policy, n, weight_std(ex, basis.response), ex.goal_std_vector(), gamma, np.random.default_rng(5)
    )
    dev = basis.trajectories(ro.weights, ro.goals) - basis.mean_trajectory(policy)[None]
    return dev.std(axis=0).max(axis=0)  # (6,): peak over time of the per-step std


def test_sampled_weight_noise_deviates_the_trajectory_by_the_stated_peak_std(basis: PolicyBasis) -> None:
    ex = ExplorationSettings(shape_std=(0.02, 0.01, 0.03, 0.1, 0.05, 0.2))
    peak = _deviation_peak_std(basis, ex, 1.0, 4000)
    # 4000 samples: the std estimate is within a few percent.
    np.testing.assert_allclose(peak, ex.shape_std, rtol=0.06)


def test_decay_scales_the_variance_so_the_deviation_shrinks_with_sqrt_gamma(basis: PolicyBasis) -> None:
    ex = ExplorationSettings(shape_std=(0.02,) * 6)
    peak = _deviation_peak_std(basis, ex, 0.25, 4000)
    np.testing.assert_allclose(peak, 0.01, rtol=0.06)


def test_masked_dimensions_do_not_move_at_all(basis: PolicyBasis) -> None:
    mask = (True, True, True, False, False, True)  # x, y, z, yaw
    ex = ExplorationSettings(shape_mask=mask)
    peak = _deviation_peak_std(basis, ex, 1.0, 50)
    assert np.all(peak[[3, 4]] == 0.0)
    assert np.all(peak[[0, 1, 2, 5]] > 0.0)
    assert np.all(weight_std(ex, basis.response)[[3, 4]] == 0.0)


def test_conversion_formula_and_its_inverse(basis: PolicyBasis) -> None:
    ex = ExplorationSettings()
    ws = weight_std(ex, basis.response)
    gain = np.linalg.norm(basis.response, axis=1).max()
    np.testing.assert_allclose(ws, np.asarray(ex.shape_std) / gain)
    np.testing.assert_allclose(peak_deviation_std(ws, basis.response), ex.shape_std)


def test_linear_decay_schedule_with_floor() -> None:
    assert decay(0, 100) == 1.0
    assert decay(25, 100) == 0.75
    assert decay(50, 100) == 0.5
    assert decay(89, 100) == pytest.approx(0.11)
    assert decay(90, 100) == pytest.approx(0.1)
    assert decay(95, 100) == 0.1
    assert decay(100, 100) == 0.1
    assert decay(3, 4, floor=0.5) == 0.5
    assert decay(0, 0) == 1.0
    with pytest.raises(ValueError, match="non-negative"):
        decay(-1, 100)


def test_goal_exploration_is_off_unless_learning_the_goal_and_follows_its_masks() -> None:
    assert np.all(ExplorationSettings().goal_std_vector() == 0.0)
    ex = ExplorationSettings(
        learn_goal=True,
        goal_std=(0.04, 0.04, 0.02, 0.0, 0.0, 0.1),
        goal_mask=(True, False, True, True, True, True),
    )
    np.testing.assert_array_equal(ex.goal_std_vector(), [0.04, 0.0, 0.02, 0.0, 0.0, 0.1])


def test_sampled_goals_have_the_stated_std_and_respect_the_bounds(basis: PolicyBasis) -> None:
    policy = Policy.from_dmp(basis.dmp)
    ex = ExplorationSettings(learn_goal=True)
    free = sample_parameters(policy, 4000, np.zeros(6), ex.goal_std_vector(), 1.0, np.random.default_rng(1))
    np.testing.assert_allclose((free.goals - policy.goal).std(axis=0)[:3], 0.04, rtol=0.06)
    assert np.all(free.goals[:, 3:] == policy.goal[3:])

    lower = policy.goal - np.array([0.01, 0.05, 0.0, 0.0, 0.0, 0.0])
    upper = policy.goal + np.array([0.05, 0.02, np.inf, 0.0, 0.0, 0.0])
    bounds = GoalBounds(lower, upper)
    ro = sample_parameters(
        policy, 500, np.zeros(6), ex.goal_std_vector(), 1.0, np.random.default_rng(1), bounds
    )
    assert bounds.contains(ro.goals)
    assert np.isclose(ro.goals[:, 0].min(), lower[0])  # the 4 cm noise reaches a 1 cm bound: clipped onto it
    np.testing.assert_array_equal(ro.goal_std, np.broadcast_to(ex.goal_std_vector(), (500, 6)))


def test_action_noise_is_independent_per_step_with_the_stated_std(basis: PolicyBasis) -> None:
    policy = Policy.from_dmp(basis.dmp)
    mu = basis.mean_trajectory(policy)
    ex = ExplorationSettings(shape_mask=(True, True, True, False, False, False))
    ro = sample_actions(policy, mu, 3000, ex.action_std_vector(), 0.5, np.random.default_rng(2))
    noise = ro.trajectories - mu[None]
    np.testing.assert_allclose(noise[..., :3].std(), 0.01 * np.sqrt(0.5), rtol=0.02)
    assert np.all(noise[..., 3:] == 0.0)
    lag1 = np.mean(noise[:, 1:, 0] * noise[:, :-1, 0]) / noise[..., 0].var()
    assert abs(lag1) < 0.02  # white: no correlation between successive steps


def test_coloured_action_noise_has_the_stated_std_starts_at_rest_and_whitens_back(
    basis: PolicyBasis,
) -> None:
    """``τ = 0.1 s``: the noise is smooth (successive steps correlated by ≈ 1), starts near zero, reaches
    the stated standard deviation within a few ``τ``, and ``whiten`` recovers the white draws exactly."""
    policy = Policy.from_dmp(basis.dmp)
    mu = basis.mean_trajectory(policy)
    ex = ExplorationSettings(shape_mask=(True, True, True, False, False, False))
    noise_model = ActionNoise(basis.dt, ex.action_time_constant)
    ro = sample_actions(policy, mu, 3000, ex.action_std_vector(), 1.0, np.random.default_rng(2), noise_model)
    noise = ro.trajectories - mu[None]
    std = noise[..., 0].std(axis=0)
    assert std[0] < 0.1 * 0.01  # at rest at the start: no jump away from the hand
    np.testing.assert_allclose(std[60:].mean(), 0.01, rtol=0.03)  # 0.6 s = 6 τ in: stationary
    late = noise[:, 60:, 0]
    lag1 = np.mean(late[:, 1:] * late[:, :-1]) / late.var()
    assert lag1 > 0.98  # smooth: consecutive 10 ms steps nearly equal
    assert ro.action_time_constant == 0.1 and np.all(ro.goal_std == 0.0)
    white = noise_model.whiten(noise[..., :3] / 0.01, axis=1)
    again = np.random.default_rng(2).standard_normal(noise.shape)[..., :3]
    np.testing.assert_allclose(white, again, atol=1e-9)
    # The same generator state gives the same draws whatever the colour (τ = 0: the white draws).
    plain = sample_actions(policy, mu, 3, ex.action_std_vector(), 1.0, np.random.default_rng(2))
    np.testing.assert_allclose((plain.trajectories - mu[None])[..., :3], 0.01 * again[:3], atol=1e-15)


def test_action_noise_marks_the_goal_dimensions_eNAC_learns(basis: PolicyBasis) -> None:
    policy = Policy.from_dmp(basis.dmp)
    mu = basis.mean_trajectory(policy)
    ex = ExplorationSettings(learn_goal=True, goal_std=(0.04, 0.04, 0.01, 0.0, 0.0, 0.0))
    mask = ex.action_goal_mask()
    np.testing.assert_array_equal(mask, [True, True, True, False, False, False])
    ro = sample_actions(policy, mu, 4, ex.action_std_vector(), 0.25, np.random.default_rng(0), goal_mask=mask)
    np.testing.assert_allclose(ro.goal_std[:, :3], 0.5 * 0.01)
    assert np.all(ro.goal_std[:, 3:] == 0.0)
    assert not ExplorationSettings().action_goal_mask().any()  # no goal learning, no goal dimensions
    with pytest.raises(ValueError, match="action_time_constant"):
        ExplorationSettings(action_time_constant=-0.1)
    with pytest.raises(ValueError, match="time step"):
        ActionNoise(0.0, 0.1)


def test_bad_exploration_settings_raise() -> None:
    with pytest.raises(ValueError, match="shape_std"):
        ExplorationSettings(shape_std=(0.01, 0.01, 0.01))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="goal_std"):
        ExplorationSettings(goal_std=(0.04, 0.04, -0.04, 0, 0, 0))
    with pytest.raises(ValueError, match="shape_mask"):
        ExplorationSettings(shape_mask=(1, 1, 1, 1, 1, 1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="decay_floor"):
        ExplorationSettings(decay_floor=0.0)
    with pytest.raises(ValueError, match="gamma"):
        sample_parameters(
            Policy(np.zeros((6, 3)), np.zeros(6)), 2, np.ones(6), np.zeros(6), 1.5, np.random.default_rng(0)
        )
    with pytest.raises(ValueError, match="lower bound exceeds"):
        GoalBounds(np.ones(6), np.zeros(6))
