"""Learning on the analytic via-point task: every learner lowers the cost, goal learning moves the goal
to where the task needs it, and the goal never leaves its bounds. Seeded, a few seconds in all."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatar_station.learning import (
    ExplorationSettings,
    GoalBounds,
    LearningLoop,
    LoopSettings,
    TaskResult,
)
from avatar_station.learning.viapoint import ViaPointTask, standard_problem
from common.dmp import Dmp

Problem = tuple[Dmp, ViaPointTask]

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def problem() -> tuple[Dmp, ViaPointTask]:
    dmp, task = standard_problem()  # via-point 5 cm off the demo at mid-time
    return dmp, dataclasses.replace(task, tolerance=1e-12)  # never "succeeds": run all updates


def _curve(dmp: Dmp, task: ViaPointTask, settings: LoopSettings, seed: int, updates: int) -> np.ndarray:
    h = LearningLoop(dmp, task, settings, seed=seed).run(max_steps=updates + 1).history
    return np.array([r.mean_cost for r in h])


@pytest.mark.parametrize("learner", ["pi2", "power"])
def test_pi2_and_power_cut_the_cost_by_90_percent_within_30_updates(problem: Problem, learner: str) -> None:
    dmp, task = problem
    for seed in SEEDS:
        c = _curve(dmp, task, LoopSettings(learner=learner), seed, 30)
        assert c[30] <= 0.1 * c[0], (seed, c[30] / c[0])  # measured 0.023–0.058 over 10 seeds


def test_pibb_lowers_the_cost(problem: Problem) -> None:
    dmp, task = problem
    for seed in SEEDS:
        c = _curve(dmp, task, LoopSettings(learner="pibb"), seed, 30)
        assert c[30] <= 0.2 * c[0], (seed, c[30] / c[0])  # measured 0.029–0.063 over 10 seeds


def test_enac_cuts_the_cost_by_90_percent_within_30_updates(problem: Problem) -> None:
    """eNAC learns, with its default exploration (1 cm action noise coloured over 0.1 s, steps of 2 σ):
    measured 0.030–0.059 of the initial cost after 30 updates over seeds 0–9. With independent noise at
    every step and 4 σ steps (before) it was 0.056–0.525, median 0.156. How it compares with PI² (the
    paper finds it the slowest) is a finding to measure, not a contract:
    ``python -m avatar_station.learning.benchmark`` prints it."""
    dmp, task = problem
    for seed in range(5):
        c = _curve(dmp, task, LoopSettings(learner="enac"), seed, 30)
        assert c[30] <= 0.1 * c[0], (seed, c[30] / c[0])


def test_enac_learns_the_goal_to_reach_a_target_off_the_demo_goal(problem: Problem) -> None:
    """eNAC's action noise moves the executed end pose, so with goal learning its regression learns the
    goal (shape alone cannot move the end: see the test below). Measured: 3–37 updates over seeds 0–4."""
    dmp, _ = problem
    offset = np.array([0.03, -0.02, -0.03])
    bounds = GoalBounds(dmp.goal - np.array([0.06, 0.06, 0.06, 0, 0, 0]), dmp.goal + 0.06)
    task = _end_target_task(dmp, offset, bounds)
    settings = LoopSettings(learner="enac", exploration=ExplorationSettings(learn_goal=True))
    for seed in SEEDS:
        result = LearningLoop(dmp, task, settings, seed=seed).run(max_steps=61)
        assert result.succeeded, seed  # within 5 mm of the target
        np.testing.assert_allclose(result.policy.goal[:3] - dmp.goal[:3], offset, atol=0.007)
        assert bounds.contains(result.policy.goal)


def _end_target_task(dmp: Dmp, offset: np.ndarray, bounds: GoalBounds | None) -> ViaPointTask:
    return ViaPointTask(end_target=tuple(dmp.goal[:3] + offset), bounds=bounds)


@pytest.mark.parametrize("learner", ["pi2", "pibb"])
def test_goal_learning_reaches_a_target_off_the_demo_goal(problem: Problem, learner: str) -> None:
    dmp, _ = problem
    offset = np.array([0.03, -0.02, -0.03])
    bounds = GoalBounds(dmp.goal - np.array([0.06, 0.06, 0.06, 0, 0, 0]), dmp.goal + 0.06)
    task = _end_target_task(dmp, offset, bounds)
    ex = ExplorationSettings(learn_goal=True)
    for seed in SEEDS:
        goals: list[np.ndarray] = []
        loop = LearningLoop(dmp, task, LoopSettings(learner=learner, exploration=ex), seed=seed)
        loop.callback = lambda _r, loop=loop, goals=goals: goals.append(loop.policy.goal)
        result = loop.run(max_steps=31)
        assert result.succeeded, seed  # within 5 mm of the target (measured: 8–25 updates)
        np.testing.assert_allclose(result.policy.goal[:3] - dmp.goal[:3], offset, atol=0.006)
        assert all(bounds.contains(g) for g in goals)

    # Shape learning alone does not get there: the forcing fades with the phase, so the end pose barely
    # moves away from the goal (measured: 4.7 cm down to 2.8 cm in 30 updates).
    shape_only = LearningLoop(dmp, task, LoopSettings(learner=learner), seed=SEEDS[0]).run(max_steps=31)
    assert not shape_only.succeeded
    assert shape_only.history[-1].metrics["end_error"] > 0.02


class EndRecorder:
    """Records where every trajectory of every batch ends (≈ its goal: the DMP has converged by then)."""

    def __init__(self, inner: ViaPointTask) -> None:
        self.inner = inner
        self.ends: list[np.ndarray] = []

    def evaluate(self, times: np.ndarray, trajectories: np.ndarray, seeds: np.ndarray) -> TaskResult:
        self.ends.append(trajectories[:, -1].copy())
        return self.inner.evaluate(times, trajectories, seeds)

    def goal_bounds(self) -> GoalBounds | None:
        return self.inner.goal_bounds()


@pytest.mark.parametrize("learner", ["pi2", "pibb", "power"])
def test_goal_stays_within_bounds_when_the_target_lies_outside(problem: Problem, learner: str) -> None:
    """The target is 3 cm below the demo goal, the bound 1 cm: sampled and learned goals stop at it."""
    dmp, _ = problem
    lower = dmp.goal - np.array([0.05, 0.05, 0.01, 0, 0, 0])
    upper = dmp.goal + np.array([0.05, 0.05, 0.05, 0, 0, 0])
    bounds = GoalBounds(lower, upper)
    rec = EndRecorder(_end_target_task(dmp, np.array([0.03, -0.02, -0.03]), bounds))
    ex = ExplorationSettings(learn_goal=True, shape_mask=(False,) * 6)
    loop = LearningLoop(dmp, rec, LoopSettings(learner=learner, exploration=ex), seed=3)
    result = loop.run(max_steps=40)
    ends = np.concatenate(rec.ends)
    assert np.all(ends[:, :3] >= lower[:3] - 1e-4) and np.all(ends[:, :3] <= upper[:3] + 1e-4)
    assert ends[:, 2].min() < lower[2] + 1e-4  # exploration did press against the bound
    assert bounds.contains(result.policy.goal)
    assert result.policy.goal[2] == pytest.approx(lower[2], abs=0.002)
    np.testing.assert_allclose(result.policy.goal[:2] - dmp.goal[:2], [0.03, -0.02], atol=0.01)


def test_benchmark_rows() -> None:
    from avatar_station.learning.benchmark import run_viapoint_benchmark

    (row,) = run_viapoint_benchmark(learners=["pi2"], seeds=[0], updates=5)
    assert row.learner == "pi2" and row.seed == 0 and 0 < row.cost_ratio < 1
    # The via-point is met within 5 mm, after some learning and well within the budget (seed 0: 12).
    assert row.updates_to_success is not None and 1 <= row.updates_to_success <= 40
