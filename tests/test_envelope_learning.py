"""A plan the safety envelope would refuse is no success: its limits are constraints inside the simulation
check and the learning, so what learning returns is deployable (issue: a learned grasp refused for a table
clearance of 9.93 mm against 10 mm)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from avatar_station.farm import InProcessEvaluator
from avatar_station.grasp_task import (
    GraspLearning,
    GraspSetup,
    GraspTask,
    PerceptionUncertainty,
    grasp_problem,
)
from avatar_station.learning import LearningLoop, Policy
from avatar_station.safety import SafetyLimits, check_deployment, check_deployments
from common import dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo

BOX = OBJECTS["box"].default_pose


@pytest.fixture(scope="module")
def evaluator() -> Iterator[InProcessEvaluator]:
    with InProcessEvaluator() as e:
        yield e


def test_the_batch_envelope_agrees_with_the_deployment_check_row_by_row() -> None:
    """check_deployments on a batch says what check_deployment says of each row, for random policies
    from gentle (deployable) to wild (too fast, into the table, out of the workspace)."""
    reach, timing = split_demo(scripted_demo("box", BOX))
    policy = dmp.fit(reach.times, reach.poses)
    rng = np.random.default_rng(5)
    gain = float(np.linalg.norm(policy.weight_response(), axis=1).max())
    levels = np.linspace(0.0, 0.15, 48)
    weights = (
        policy.weights[None]
        + rng.normal(0.0, 1.0, (48, *policy.weights.shape)) * (levels / gain)[:, None, None]
    )
    goals = policy.goal[None] + np.c_[rng.normal(0, 0.01, (48, 3)) * [1, 1, 2], np.zeros((48, 3))]
    goals[::7, 0] += 0.9  # some leave the workspace
    trajectories = policy.rollout_batch(weights, goals)
    for limits in (SafetyLimits(), SafetyLimits(max_speed=0.4, min_height=0.02)):
        batch = check_deployments(trajectories, policy.dt, timing, limits)
        one_by_one = [check_deployment(t, policy.dt, timing, limits) for t in trajectories]
        assert batch.ok.tolist() == [r.ok for r in one_by_one]
        assert 0 < batch.ok.sum() < 48  # both verdicts occur
        for i, report in enumerate(one_by_one):
            named = {v.limit.replace(" min", "").replace(" max", "") for v in report.violations}
            named = {"workspace" if n.startswith("workspace") else n for n in named}
            assert set(batch.violated(i)) == named, i
            assert batch.peaks["min_height"][i] == report.peaks["min_height"]
        assert np.all((batch.total_excess > 0) == ~batch.ok)
    with pytest.raises(ValueError, match=r"\(B, N, 6\)"):
        check_deployments(trajectories[0], policy.dt, timing)


def test_learning_returns_a_deployable_plan_where_it_used_to_return_a_refused_one(
    evaluator: InProcessEvaluator,
) -> None:
    """A re-plan starts from a policy whose goal sits on the learned goal's floor (10 mm above the table,
    where an earlier update left it). The hand grasps there in simulation, but the reach ends at 9.98 mm
    and the envelope refuses it for table clearance. Without the envelope as a constraint learning stops at
    once with that plan; with it, update 0 is no success, its cost carries the penalty, and learning goes on
    until it returns a plan the envelope passes."""
    reach, timing = split_demo(scripted_demo("box", BOX))
    received = dmp.fit(reach.times, reach.poses)
    setup = GraspSetup("box", DEFAULT_HAND_POSE, BOX, BOX, timing, None, PerceptionUncertainty(0.01))
    problem = grasp_problem(received, setup, evaluator, GraspLearning(world="perceived", max_updates=30))
    floor = problem.bounds.clip(problem.dmp.goal - np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0]))
    assert floor[2] == pytest.approx(SafetyLimits().min_height)
    start = Policy(problem.dmp.weights.copy(), floor)
    task = problem.task
    unjudged = GraspTask(evaluator, "box", timing, task.world, bounds=problem.bounds, envelope=False)

    def learn(t: GraspTask) -> tuple[LearningLoop, np.ndarray]:
        loop = LearningLoop(problem.dmp, t, problem.settings, seed=4, initial_policy=start)
        loop.run()
        return loop, loop.basis.mean_trajectory(loop.policy)

    before, refused = learn(unjudged)
    assert before.succeeded and before.update == 0  # "learned" at once ...
    report = check_deployment(refused, problem.dmp.dt, timing)
    assert not report.ok and [v.limit for v in report.violations] == ["table clearance"]  # ... and refused
    assert report.peaks["min_height"] == pytest.approx(0.00998, abs=5e-5)

    after, plan = learn(task)
    first = after.history[0]
    assert not first.success and first.metrics["deployable"] == 0.0 and first.metrics["fingers"] == 5
    assert first.metrics["envelope_penalty"] == pytest.approx(0.5, abs=0.01)
    assert first.mean_cost > before.history[0].mean_cost + 0.45  # the cost says why
    assert after.succeeded and after.update >= 1
    final = check_deployment(plan, problem.dmp.dt, timing)
    assert final.ok, final.reason
    result = evaluator.evaluate("box", plan[None], problem.dmp.dt, timing, BOX[None])
    assert result.success[0]  # and it still grasps
    print(
        f"\nfrom the goal floor: without the envelope 'learned' in 0 updates, refused "
        f"(min height {report.peaks['min_height'] * 1000:.2f} mm); with it {after.update} updates, "
        f"min height {final.peaks['min_height'] * 1000:.2f} mm, deployable"
    )
