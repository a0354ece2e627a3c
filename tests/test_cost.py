"""The roll-out cost: its terms, their per-step split, and that no smoothness term hides a finger."""

from __future__ import annotations

import numpy as np
import pytest

from common import cost, dmp
from common.cost import CostWeights, rollout_cost
from common.scene import OBJECTS
from common.scripted_operator import scripted_demo, split_demo


def _line(b: int = 2, n: int = 101, dt: float = 0.01, speed: float = 0.1) -> tuple[np.ndarray, float]:
    t = np.arange(n) * dt
    poses = np.zeros((b, n, 6))
    poses[:, :, 0] = speed * t
    return poses, dt


def test_finger_term_is_one_minus_fingers_over_five() -> None:
    assert cost.finger_cost([0, 1, 4, 5]) == pytest.approx([1.0, 0.8, 0.2, 0.0])
    with pytest.raises(ValueError, match="between 0 and 5"):
        cost.finger_cost([6])
    with pytest.raises(ValueError, match="1-D"):
        cost.finger_cost(3)


def test_acceleration_of_a_constant_velocity_line_is_only_its_start_and_stop() -> None:
    poses, dt = _line()
    steps = cost.acceleration_steps(poses, dt)
    assert steps.shape == (2, 101)
    assert np.allclose(steps[:, 1:-1], 0.0, atol=1e-9)
    # starting from rest into 0.1 m/s within one step: (0.1 / dt)² dt
    assert steps[0, 0] == pytest.approx((0.1 / dt) ** 2 * dt)
    assert np.allclose(cost.acceleration_steps(np.zeros((1, 5, 6)), dt), 0.0)


def test_terms_add_up_and_per_step_costs_sum_to_the_totals() -> None:
    poses, dt = _line()
    w = np.random.default_rng(0).normal(size=(2, 6, 7))
    g = np.abs(np.random.default_rng(1).normal(size=(101, 7)))
    c = CostWeights(accel=0.01, control=0.002)
    terms = rollout_cost(poses, dt, [5, 3], [0.0, 10.0], weights=w, features=g, cost=c)
    assert terms.fingers == pytest.approx([0.0, 0.4])
    assert terms.table == pytest.approx([0.0, c.table * (10.0 / c.force_limit) ** 2])
    assert terms.terminal == pytest.approx(terms.fingers + terms.table)
    assert terms.accel == pytest.approx(terms.accel_steps.sum(axis=1))
    assert terms.state_steps.shape == (2, 101)
    assert terms.total == pytest.approx(terms.terminal + terms.state_steps.sum(axis=1))
    # the unprojected control term: ½ θᵀRθ dt at every step, what the learners add themselves
    assert terms.control_steps[:, 0] == pytest.approx(0.5 * 0.002 * np.sum(w**2, axis=(1, 2)) * dt)
    assert np.allclose(terms.control_steps, terms.control_steps[:, :1])
    assert set(terms.row(1)) == {"total", "fingers", "table", "accel", "control"}


def test_projected_control_term_prices_the_forcing_of_each_step() -> None:
    w = np.random.default_rng(2).normal(size=(1, 6, 5))
    g = np.abs(np.random.default_rng(3).normal(size=(4, 5)))
    r = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    c = CostWeights(control=tuple(r), projected=True)
    steps = cost.control_steps(w, g, 0.1, c)
    t = 2
    m = (g[t] / r)[:, None] * g[t][None, :] / np.sum(g[t] ** 2 / r)  # M_t = R⁻¹ g gᵀ / (gᵀ R⁻¹ g)
    expected = sum(0.5 * (m @ w[0, d]) @ np.diag(r) @ (m @ w[0, d]) for d in range(6)) * 0.1
    assert steps[0, t] == pytest.approx(expected)
    with pytest.raises(ValueError, match="positive R"):
        CostWeights(control=0.0, projected=True)


def test_table_penalty_grows_with_force_and_saturates() -> None:
    p = cost.table_penalty([0.0, 5.0, 25.0, 50.0, 800.0])
    assert p[0] == 0.0 and p[1] < 0.05
    assert np.all(np.diff(p) >= 0)
    assert p[2] > 2 * 0.2  # a force at the limit costs more than two fingers
    assert p[3] == p[4] == pytest.approx(cost.TABLE_WEIGHT * cost.TABLE_RATIO_CAP**2)
    with pytest.raises(ValueError, match="non-negative"):
        cost.table_penalty([-1.0])


@pytest.mark.parametrize("target", ["box", "cylinder", "cube1"])
def test_smoothness_never_outweighs_a_finger_on_real_demonstrations(target: str) -> None:
    """With w_a as chosen, the demonstrated reach (with or without tremor) costs well under a finger (0.2)."""
    pose = OBJECTS[target].default_pose
    for tremor, rng in ((0.0, None), (0.001, np.random.default_rng(4))):
        reach, _ = split_demo(scripted_demo(target, pose, tremor=tremor, rng=rng))
        policy = dmp.fit(reach.times, reach.poses)
        trajectory = policy.rollout()[1][None]
        terms = rollout_cost(trajectory, policy.dt, [5], [0.0])
        assert 0.002 < terms.accel[0] < 0.05, (target, tremor, terms.accel[0])


def test_bad_inputs_are_refused() -> None:
    poses, dt = _line()
    with pytest.raises(ValueError, match=r"\(B, N, 6\)"):
        rollout_cost(poses[0], dt, [5], [0.0])
    with pytest.raises(ValueError, match="NaN"):
        rollout_cost(np.full_like(poses, np.nan), dt, [5, 5], [0.0, 0.0])
    with pytest.raises(ValueError, match="dt must be"):
        rollout_cost(poses, 0.0, [5, 5], [0.0, 0.0])
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        rollout_cost(poses, dt, [5], [0.0])
    with pytest.raises(ValueError, match="both the DMP weights and the basis"):
        rollout_cost(poses, dt, [5, 5], [0.0, 0.0], weights=np.zeros((2, 6, 3)))
    with pytest.raises(ValueError, match=r"features must have shape \(N, 3\)"):
        cost.control_steps(np.zeros((2, 6, 3)), np.zeros((101, 4)), dt)
    with pytest.raises(ValueError, match="accel must be finite and non-negative"):
        CostWeights(accel=-1.0)
    with pytest.raises(ValueError, match="force_limit"):
        CostWeights(force_limit=0.0)
