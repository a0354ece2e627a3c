"""The grasp task on the farm: costs, metrics, goal bounds and learning worlds on known cases; the
learn-a-grasp entry (decoding, stopping, resuming) and its settings."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from avatar_station.farm import InProcessEvaluator
from avatar_station.grasp_task import (
    GraspLearning,
    GraspSetup,
    GraspTask,
    LearningWorld,
    PerceptionUncertainty,
    decode,
    grasp_goal_bounds,
    grasp_problem,
    learn_grasp,
)
from avatar_station.learning import (
    LearningLoop,
    Policy,
    PolicyBasis,
    UpdateReport,
    sample_parameters,
    weight_std,
)
from avatar_station.safety import check_deployment
from common import dmp
from common.cost import ACCEL_WEIGHT, TABLE_FORCE_LIMIT, acceleration_steps
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspTiming

BOX = OBJECTS["box"].default_pose


@dataclasses.dataclass(frozen=True)
class Demo:
    policy: dmp.Dmp
    timing: GraspTiming


@pytest.fixture(scope="module")
def demo() -> Demo:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return Demo(dmp.fit(reach.times, reach.poses), timing)


@pytest.fixture(scope="module")
def evaluator() -> Iterator[InProcessEvaluator]:
    with InProcessEvaluator() as e:
        yield e


def _setup(demo: Demo, error: tuple[float, float] = (0.0, 0.0), sigma: float = 0.01) -> GraspSetup:
    """The box where it was demonstrated, perceived there, truly ``error`` (x, y metres) off."""
    true = BOX + np.array([error[0], error[1], 0.0, 0.0, 0.0, 0.0])
    return GraspSetup("box", DEFAULT_HAND_POSE, BOX, BOX, demo.timing, true, PerceptionUncertainty(sigma))


def _task(demo: Demo, evaluator: InProcessEvaluator, world: str = "perceived") -> tuple[dmp.Dmp, GraspTask]:
    problem = grasp_problem(demo.policy, _setup(demo), evaluator, GraspLearning(world=world))  # type: ignore[arg-type]
    return problem.dmp, problem.task


def test_the_demonstration_at_its_own_pose_grasps_cheaply(demo: Demo, evaluator: InProcessEvaluator) -> None:
    decoded, task = _task(demo, evaluator)
    times, reach = decoded.rollout()
    result = task.evaluate(times, reach[None], np.zeros(1, dtype=np.int64))
    m = {k: float(v[0]) for k, v in result.metrics.items()}
    assert result.success[0] and m["fingers"] >= 4 and m["fingers_end"] >= 4 and m["lift"] > 0.05
    assert result.state_costs.shape == (1, times.size)  # on the DMP's own grid, already times dt
    assert result.terminal_costs[0] <= 0.2 and result.state_costs.sum() < 0.02
    assert m["accel"] == pytest.approx(result.state_costs.sum())
    assert m["max_table_force"] == 0.0 and m["table_penalty"] == 0.0


def test_a_goal_8_cm_off_fails_with_a_high_terminal_cost(demo: Demo, evaluator: InProcessEvaluator) -> None:
    decoded, task = _task(demo, evaluator)
    goals = np.repeat(decoded.goal[None], 2, axis=0)
    goals[1, 1] += 0.08  # towards the fingers: at best a fingertip touches the box
    reach = decoded.rollout_batch(np.repeat(decoded.weights[None], 2, axis=0), goals)
    result = task.evaluate(decoded.times(), reach, np.arange(2, dtype=np.int64))
    assert result.success.tolist() == [True, False]
    assert result.terminal_costs[1] >= 0.6 > 0.2 >= result.terminal_costs[0]
    assert result.metrics["fingers"][1] <= 2


def test_bounds_keep_a_goal_out_of_the_table(demo: Demo, evaluator: InProcessEvaluator) -> None:
    decoded, task = _task(demo, evaluator)
    bounds = task.goal_bounds()
    assert bounds is not None and bounds.contains(decoded.goal)
    sunk = decoded.goal.copy()
    sunk[2] -= 0.05  # 2.8 cm into the table
    clipped = bounds.clip(sunk)
    assert clipped[2] == pytest.approx(0.01)  # the safety envelope's clearance above the table
    goals = np.stack([sunk, clipped])
    reach = decoded.rollout_batch(np.repeat(decoded.weights[None], 2, axis=0), goals)
    result = task.evaluate(decoded.times(), reach, np.arange(2, dtype=np.int64))
    assert result.metrics["max_table_force"][0] > TABLE_FORCE_LIMIT and not result.success[0]
    assert result.terminal_costs[0] >= 2.0  # the table penalty saturates above any Φ
    # At the floor the hand grasps without pressing on the table, but the reach ends 0.02 mm below the
    # envelope's clearance (the DMP does not quite converge): the envelope would refuse it, so it is no
    # success, and its cost says why. Without the envelope as a constraint it was one.
    assert result.metrics["max_table_force"][1] <= TABLE_FORCE_LIMIT and result.metrics["fingers"][1] == 5
    assert not result.success[1] and result.metrics["deployable"][1] == 0.0
    assert result.metrics["envelope_penalty"][1] == pytest.approx(0.5, abs=0.01)
    assert not check_deployment(reach[1], decoded.dt, task.timing).ok
    unjudged = GraspTask(task.evaluator, "box", task.timing, task.world, bounds=bounds, envelope=False)
    assert unjudged.evaluate(decoded.times(), reach, np.arange(2, dtype=np.int64)).success[1]


def test_goal_bounds_follow_the_uncertainty_and_the_object() -> None:
    goal = np.array([0.2, 0.1, 0.022, 0.0, 0.0, 0.3])
    box = np.array([0.2, 0.1, OBJECTS["box"].rest_height, 0.0, 0.0, 0.3])
    b = grasp_goal_bounds("box", goal, box, PerceptionUncertainty(position=0.03, yaw=0.2))
    assert np.allclose(b.upper[:2] - goal[:2], 0.09) and np.allclose(goal[:2] - b.lower[:2], 0.09)
    assert b.lower[2] == pytest.approx(0.01) and b.upper[2] == pytest.approx(0.022 + 0.035)
    assert b.upper[5] - goal[5] == pytest.approx(0.6)
    tight = grasp_goal_bounds("box", goal, box)  # no uncertainty: still room to move a little
    assert np.allclose(tight.upper[:2] - goal[:2], 0.02) and tight.upper[5] - goal[5] == pytest.approx(0.15)
    up = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])  # the object on a shelf 30 cm up: so is the floor
    assert grasp_goal_bounds("box", goal + up, box + up).lower[2] == pytest.approx(0.31)


def test_learning_worlds_place_the_object() -> None:
    perceived, true = BOX.copy(), BOX + np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    seeds = np.arange(4000, dtype=np.int64)
    u = PerceptionUncertainty(position=0.02, yaw=0.1)
    assert np.array_equal(LearningWorld("perceived", perceived, true, u).object_poses(seeds[:3]), [BOX] * 3)
    assert np.array_equal(LearningWorld("true", perceived, true, u).object_poses(seeds[:3]), [true] * 3)
    world = LearningWorld("randomized", perceived, None, u)
    drawn = world.object_poses(seeds)
    assert np.array_equal(drawn, world.object_poses(seeds))  # deterministic per seed …
    assert np.array_equal(drawn[7], world.object_poses(seeds[7:8])[0])  # … whatever the batch
    offsets = drawn - BOX
    assert np.all(offsets[:, 2:5] == 0.0)
    assert np.allclose(offsets[:, [0, 1, 5]].std(axis=0), [0.02, 0.02, 0.1], rtol=0.05)
    assert np.allclose(offsets[:, [0, 1, 5]].mean(axis=0), 0.0, atol=0.005)
    with pytest.raises(ValueError, match="true pose"):
        LearningWorld("true", perceived)
    with pytest.raises(ValueError, match="learning world"):
        LearningWorld("dream", perceived)  # type: ignore[arg-type]


def test_the_task_refuses_bad_batches(demo: Demo, evaluator: InProcessEvaluator) -> None:
    decoded, task = _task(demo, evaluator)
    times, reach = decoded.rollout()
    seeds = np.zeros(1, dtype=np.int64)
    nan = reach.copy()
    nan[5, 0] = np.nan
    cases: list[tuple[Any, Any, Any, str]] = [
        (times, reach, seeds, "shape"),  # not batched
        (times[:-1], reach[None], seeds, "shape"),
        (times, reach[None], np.zeros(2, dtype=np.int64), "seeds"),
        (times, reach[None], np.zeros(1), "integer"),
        (times**2, reach[None], seeds, "uniform"),
        (times, nan[None], seeds, "NaN"),
    ]
    for t, y, s, message in cases:
        with pytest.raises(ValueError, match=message):
            task.evaluate(t, y, s)


def test_learn_grasp_decodes_and_stops_at_once_when_the_dmp_alone_grasps(
    demo: Demo, evaluator: InProcessEvaluator
) -> None:
    hand = DEFAULT_HAND_POSE + np.array([0.05, -0.02, 0.0, 0.0, 0.0, 0.1])
    moved = BOX + np.array([0.15, 0.1, 0.0, 0.0, 0.0, 0.4])
    setup = GraspSetup("box", hand, BOX, moved, demo.timing, moved)
    plan = learn_grasp(demo.policy, setup, evaluator, GraspLearning(world="true"))
    start, goal = demo.policy.retarget(BOX, moved, start=hand)
    assert np.array_equal(plan.dmp.start, start) and np.array_equal(plan.dmp.goal, goal)
    assert np.array_equal(plan.dmp.weights, demo.policy.weights) and plan.dmp.dt == demo.policy.dt
    assert plan.succeeded and plan.updates == 0 and len(plan.result.history) == 1
    assert np.array_equal(plan.trajectory, plan.dmp.rollout()[1])
    assert np.array_equal(plan.policy_dmp.goal, goal) and plan.world == "true"
    assert np.array_equal(decode(demo.policy, setup).goal, goal)


def test_a_resumed_learning_run_equals_an_uninterrupted_one(
    demo: Demo, evaluator: InProcessEvaluator
) -> None:
    setup = _setup(demo, error=(0.0, 0.05), sigma=0.05)  # the DMP alone fails: 5 cm across the grasp
    learning = GraspLearning(world="true", max_updates=3, n_rollouts=3, goal_std=0.01)
    whole = learn_grasp(demo.policy, setup, evaluator, learning, seed=11)
    checkpoints: list[dict[str, Any]] = []

    def progress(report: UpdateReport, loop: LearningLoop) -> None:
        checkpoints.append(loop.state())
        if report.update == 1:
            raise KeyboardInterrupt  # the daemon stops after update 1 was checkpointed

    with pytest.raises(KeyboardInterrupt):
        learn_grasp(demo.policy, setup, evaluator, learning, seed=11, progress=progress)
    resumed = learn_grasp(demo.policy, setup, evaluator, learning, seed=999, state=checkpoints[-1])
    assert not whole.result.history[0].success and len(whole.result.history) == 4  # never succeeds here
    assert len(checkpoints) == 2 and checkpoints[-1]["update"] == 2
    assert [r.mean_cost for r in resumed.result.history] == [r.mean_cost for r in whole.result.history]
    assert resumed.result.policy == whole.result.policy
    assert np.array_equal(resumed.trajectory, whole.trajectory)


def test_learning_settings_map_to_the_loop_and_refuse_nonsense() -> None:
    s = GraspLearning(goal_std=0.02, goal_z_std=0.005, shape_std=0.01, shape_angle_std=0.02).loop_settings()
    assert s.learner == "pi2" and s.n_rollouts == 7 and s.n_reuse == 2 and s.max_updates == 100
    assert s.exploration.learn_goal and s.exploration.goal_std == (0.02, 0.02, 0.005, 0.0, 0.0, 0.0)
    assert s.exploration.shape_std == (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)
    assert GraspLearning(learner="enac", learn_goal=False).loop_settings().learner == "enac"
    enac = GraspLearning(learner="enac").loop_settings().exploration  # eNAC learns the goal too
    assert enac.learn_goal and enac.action_time_constant == 0.1 and enac.action_std[:3] == (0.01,) * 3
    for bad in (
        {"world": "dream"},
        {"goal_std": -0.01},
        {"action_time_constant": -1.0},
        {"max_updates": -1},
        {"learner": "sgd"},
    ):
        with pytest.raises(ValueError):
            GraspLearning(**bad)  # type: ignore[arg-type]


def test_the_control_cost_breaks_ties_and_never_hides_a_finger(demo: Demo) -> None:
    """The default ``control_cost`` against the box DMP's weights under the default exploration."""
    learning = GraspLearning()
    settings = learning.loop_settings()
    basis = PolicyBasis.from_dmp(demo.policy)
    policy = Policy.from_dmp(demo.policy)
    rollouts = sample_parameters(
        policy,
        500,
        weight_std(settings.exploration, basis.response),
        np.zeros(6),
        1.0,
        np.random.default_rng(0),
    )
    control = (
        basis.n_steps * basis.dt * 0.5 * learning.control_cost * np.sum(rollouts.weights**2, axis=(1, 2))
    )
    trajectories = basis.trajectories(rollouts.weights, rollouts.goals)
    accel = ACCEL_WEIGHT * acceleration_steps(trajectories, basis.dt).sum(axis=1)
    assert 0.002 < control.mean() < 0.05  # present …
    assert control.max() - control.min() < 0.2 / 10  # … its spread well under one finger of Φ …
    assert control.std() < accel.std()  # … and under the acceleration term's


def test_the_randomized_world_checks_the_noise_free_policy_on_several_draws(
    demo: Demo, evaluator: InProcessEvaluator
) -> None:
    """Row 0 (the loop's stopping test) against ``check_draws`` object poses; the others against one."""
    learning = GraspLearning(world="randomized", check_draws=6, check_success=0.5)
    problem = grasp_problem(demo.policy, _setup(demo, sigma=0.03), evaluator, learning)
    times, reach = problem.dmp.rollout()
    seeds = np.array([123, 456], dtype=np.int64)
    result = problem.task.evaluate(times, np.stack([reach, reach]), seeds)
    assert result.state_costs.shape == (2, times.size) and result.terminal_costs.shape == (2,)
    draws = np.random.default_rng(123).integers(0, 2**32, size=6, dtype=np.int64)
    alone, terms = problem.task.simulate(times, np.repeat(reach[None], 6, axis=0), draws)
    rate = alone.success.mean()
    assert 0.0 < rate < 1.0  # a 3 cm uncertainty: some draws grasp, some do not
    assert result.metrics["success_rate"][0] == rate and result.success[0] == (rate >= 0.5)
    assert result.terminal_costs[0] == pytest.approx(terms.terminal.mean())
    assert result.metrics["fingers"][0] == pytest.approx(alone.fingers.mean())
    single, _ = problem.task.simulate(times, reach[None], seeds[1:])
    assert result.success[1] == single.success[0] and result.metrics["success_rate"][1] in (0.0, 1.0)
