"""The ``belief`` learning world: every roll-out's object pose is a belief draw (never the truth), and the
noise-free policy's check is robust (at least a share of several draws)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from numpy.typing import ArrayLike

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.farm import FarmHealth, InProcessEvaluator
from avatar_station.grasp_task import (
    GraspLearning,
    GraspSetup,
    LearningWorld,
    belief_setup,
    decode,
    grasp_problem,
    learn_grasp,
)
from common import dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspResult, GraspTiming

BOX = OBJECTS["box"].default_pose


class RecordingEvaluator:
    """The in-process farm, remembering the object pose of every roll-out it was asked to simulate."""

    def __init__(self) -> None:
        self.inner = InProcessEvaluator()
        self.poses: list[np.ndarray] = []

    def evaluate(
        self, target: str, trajectories: ArrayLike, dt: float, timing: GraspTiming, object_poses: ArrayLike
    ) -> GraspResult:
        self.poses.append(np.array(object_poses))
        return self.inner.evaluate(target, trajectories, dt, timing, object_poses)

    def health(self) -> FarmHealth:
        return self.inner.health()

    def close(self) -> None:
        self.inner.close()


@pytest.fixture(scope="module")
def evaluator() -> Iterator[RecordingEvaluator]:
    e = RecordingEvaluator()
    yield e
    e.close()


@pytest.fixture(scope="module")
def demo() -> tuple[dmp.Dmp, GraspTiming]:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return dmp.fit(reach.times, reach.poses), timing


def _belief(centre: np.ndarray, std: float = 0.01, m: int = 32, seed: int = 0) -> Belief:
    return Belief.from_perception(centre, std, 0.0, np.random.default_rng(seed), BeliefSettings(particles=m))


def test_the_belief_world_draws_each_rollouts_pose_from_the_belief() -> None:
    b = _belief(BOX)
    world = LearningWorld("belief", BOX, belief=b)
    seeds = np.arange(100, 120, dtype=np.int64)
    assert np.array_equal(world.object_poses(seeds), b.poses(seeds))
    with pytest.raises(ValueError, match="needs the avatar's belief"):
        LearningWorld("belief", BOX)
    with pytest.raises(ValueError, match="must be a Belief"):
        LearningWorld("belief", BOX, belief="somewhere")  # type: ignore[arg-type]


def test_a_belief_setup_plans_for_the_beliefs_mean_and_spread(demo: tuple[dmp.Dmp, GraspTiming]) -> None:
    policy, timing = demo
    seen = BOX + np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    b = _belief(BOX + np.array([0.01, -0.01, 0.0, 0.0, 0.0, 0.0]), std=0.015, m=2000)
    setup = belief_setup(GraspSetup("box", DEFAULT_HAND_POSE, BOX, seen, timing, true_pose=BOX), b)
    assert setup.true_pose is None and setup.belief is b
    assert setup.perceived_pose == pytest.approx(b.mean_pose())
    assert setup.uncertainty.position == pytest.approx(max(b.std[:2]))
    problem = grasp_problem(policy, setup, InProcessEvaluator(), GraspLearning(world="belief"))
    assert problem.task.world.kind == "belief" and problem.task.check_draws == 8
    at_mean = decode(policy, GraspSetup("box", DEFAULT_HAND_POSE, BOX, b.mean_pose(), timing))
    assert np.array_equal(problem.dmp.goal, at_mean.goal)  # decoded for the belief's mean
    half = problem.bounds.upper[:2] - problem.dmp.goal[:2]
    assert half == pytest.approx([3 * setup.uncertainty.position] * 2)  # ±3 σ of the belief
    with pytest.raises(ValueError, match="must be a Belief"):
        belief_setup(setup, None)  # type: ignore[arg-type]


def test_learning_in_the_belief_world_simulates_only_belief_draws_and_checks_robustly(
    evaluator: RecordingEvaluator, demo: tuple[dmp.Dmp, GraspTiming]
) -> None:
    """A belief 4 cm beside where the operator's grasp is decoded for: the farm is only ever asked about
    hypotheses of the belief, and the noise-free policy's check runs on 8 draws."""
    policy, timing = demo
    b = _belief(BOX + np.array([0.0, -0.04, 0.0, 0.0, 0.0, 0.0]), std=0.005, m=16, seed=3)
    setup = belief_setup(GraspSetup("box", DEFAULT_HAND_POSE, BOX, BOX, timing), b)
    evaluator.poses.clear()
    learning = GraspLearning(world="belief", max_updates=3, check_draws=8, check_success=0.75)
    plan = learn_grasp(policy, setup, evaluator, learning, seed=1)  # type: ignore[arg-type]
    hypotheses = b.particle_poses()
    asked = np.concatenate(evaluator.poses)
    assert asked.shape[0] == sum(8 + len(h.rollout_costs) for h in plan.result.history)
    for pose in asked:
        assert np.any(np.all(hypotheses == pose, axis=1)), pose  # a hypothesis, exactly
    assert len({tuple(p) for p in evaluator.poses[0][:8]}) > 1  # row 0's check: several draws
    first = plan.result.history[0]
    assert first.metrics["success_rate"] in {k / 8 for k in range(9)}
    assert first.success == (first.metrics["success_rate"] >= 0.75)
