"""Planning a task offline: decode each step against its reference, check the whole sequence, learn only
the failing steps from where they begin, each step through the safety envelope."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest

from avatar_station.grasp_task import GraspLearning, PerceptionUncertainty
from avatar_station.safety import SafetyLimits
from avatar_station.task_plan import (
    PlaceCostWeights,
    StepTask,
    StepWorld,
    TaskLearning,
    gaussian_draws,
    perceived_poses,
    place_cost,
    place_goal_bounds,
    plan_request,
    plan_task,
    task_steps,
    task_world,
)
from common.messages import JobRequest
from common.scripted_operator import TaskDemo, scripted_task_demo
from common.sequence import PLACE_TOLERANCE, TOWER_DWELL
from input_station.steps import encode_task

Poses = Mapping[str, np.ndarray]


@pytest.fixture(scope="module")
def tower() -> tuple[TaskDemo, JobRequest]:
    demo = scripted_task_demo("tower")
    return demo, encode_task(demo.demo, demo.poses)


@pytest.fixture(scope="module")
def place() -> tuple[TaskDemo, JobRequest]:
    demo = scripted_task_demo("place")
    return demo, encode_task(demo.demo, demo.poses)


def _off(poses: Poses, name: str, dx: float, dy: float) -> dict[str, np.ndarray]:
    out = {n: np.array(p, dtype=float) for n, p in poses.items()}
    out[name] = out[name] + np.array([dx, dy, 0.0, 0.0, 0.0, 0.0])
    return out


def test_the_tower_is_built_at_the_demonstrated_poses(tower: tuple[TaskDemo, JobRequest]) -> None:
    demo, request = tower
    plan = plan_request(request, demo.poses, settings=TaskLearning(learn=False))
    assert plan.success and plan.dmp_alone_success and plan.updates == 0
    assert [(s.step.kind, s.step.obj, s.succeeded) for s in plan.steps] == [
        ("grasp", "cube2", True),
        ("place", "cube2", True),
        ("grasp", "cube3", True),
        ("place", "cube3", True),
    ]
    end = plan.end_poses
    for top, below in (("cube2", "cube1"), ("cube3", "cube2")):  # stacked in order, centred, standing
        assert np.linalg.norm(end[top][:2] - end[below][:2]) < PLACE_TOLERANCE
        assert end[top][2] == pytest.approx(end[below][2] + 0.05, abs=2e-3)
    assert all(p["holds"] for p in plan.placements)
    assert plan.steps[3].result["drift"] < 1e-3  # still standing after the last release's wait
    assert all(s.safety.ok for s in plan.steps)
    js = plan.to_json()
    assert [s["kind"] for s in js["steps"]] == ["grasp", "place", "grasp", "place"] and js["success"] is True


def test_later_steps_are_decoded_against_where_the_simulation_put_an_object(
    tower: tuple[TaskDemo, JobRequest],
) -> None:
    demo, request = tower
    steps = task_steps(request)
    perceived = _off(demo.poses, "cube2", 0.05, 0.0)  # cube2 perceived 5 cm off where it stood at first
    source = perceived_poses(perceived, steps)
    simulated = _off(demo.poses, "cube2", 0.0, -0.3)  # … and the simulation has put it on cube1
    np.testing.assert_array_equal(source(steps[0], simulated), perceived["cube2"])  # grasp it: as perceived
    np.testing.assert_array_equal(source(steps[1], simulated), perceived["cube1"])
    np.testing.assert_array_equal(source(steps[3], simulated), simulated["cube2"])  # put C on it: simulated


def test_only_the_failing_step_is_learned_from_where_it_begins(place: tuple[TaskDemo, JobRequest]) -> None:
    demo, request = place
    perceived = _off(demo.poses, "pad", 0.0, 0.03)  # the pad is seen 3 cm off: the DMP alone misses it
    settings = TaskLearning(
        GraspLearning(world="perceived", max_updates=20), uncertainty=PerceptionUncertainty(position=0.03)
    )
    alone = plan_request(request, perceived, world_poses=demo.poses, settings=TaskLearning(learn=False))
    assert not alone.success and alone.steps[0].succeeded and not alone.steps[1].succeeded
    assert alone.steps[1].result["placement_error"] == pytest.approx(0.03, abs=0.008)
    plan = plan_request(request, perceived, world_poses=demo.poses, settings=settings, seed=1)
    grasp, put = plan.steps
    assert grasp.loop is None and grasp.updates == 0 and grasp.succeeded  # not learned: it passed
    assert put.loop is not None and put.updates >= 1 and put.succeeded
    assert not put.alone["success"] and put.result["placement_error"] < PLACE_TOLERANCE
    assert plan.success and not plan.dmp_alone_success
    moved = put.policy_dmp.goal - put.decoded.goal
    assert moved[1] < -0.01  # the goal moved back towards where the pad really is
    lifted = grasp.trajectory[-1] + np.array([0, 0, grasp.step.timing.rise_height, 0, 0, 0])
    np.testing.assert_allclose(put.decoded.start, lifted, atol=1e-12)  # it starts where the grasp ended


def test_without_learning_a_failing_step_stays_failed(place: tuple[TaskDemo, JobRequest]) -> None:
    demo, request = place
    plan = plan_request(
        request,
        _off(demo.poses, "pad", 0.04, 0.0),
        world_poses=demo.poses,
        settings=TaskLearning(learn=False),
    )
    assert not plan.success and all(s.loop is None for s in plan.steps)
    assert [s.succeeded for s in plan.steps] == [True, False]


def test_a_step_the_envelope_refuses_fails(place: tuple[TaskDemo, JobRequest]) -> None:
    demo, request = place
    strict = SafetyLimits(max_speed=0.05)  # slower than the demonstration moves
    plan = plan_request(request, demo.poses, settings=TaskLearning(learn=False, limits=strict))
    assert not plan.success and not plan.steps[0].safety.ok and plan.steps[0].result["success"]
    assert "speed" in plan.steps[0].safety.reason


def test_the_place_cost_orders_failures_by_how_bad_they_are() -> None:
    base = {
        "placement_error": np.array([0.0, 0.01, 0.01, 0.03, 0.03, 0.03]),
        "tilt": np.zeros(6),
        "dropped": np.array([0, 0, 0, 0, 0, 1.0]),
        "on_support": np.array([1, 1, 1, 1, 0, 0.0]),
        "knocked": np.array([0, 0, 1, 0, 0, 0.0]),
        "max_table_force": np.zeros(6),
    }
    cost = place_cost(base)
    assert cost[0] == 0.0 and cost[1] == pytest.approx(0.25 * (0.01 / PLACE_TOLERANCE) ** 2)
    assert cost[2] == pytest.approx(cost[1] + 1.0)  # knocked the support
    assert cost[1] < cost[3] < cost[4] < cost[5]  # off centre < fell off < dropped on the way
    capped = place_cost({**base, "placement_error": np.full(6, 1.0)}, PlaceCostWeights())
    assert capped.max() <= 0.25 * 9 + 2.0 + 1e-12


def test_place_goal_bounds_follow_the_uncertainty() -> None:
    goal = np.array([0.1, -0.3, 0.012, 0.0, 0.0, 0.2])
    tight = place_goal_bounds(goal)
    assert tight.upper[0] - goal[0] == pytest.approx(0.02) and tight.lower[2] == pytest.approx(0.010)
    wide = place_goal_bounds(goal, PerceptionUncertainty(position=0.03), sigmas=3.0)
    assert wide.upper[1] - goal[1] == pytest.approx(0.09) and wide.upper[2] == pytest.approx(goal[2] + 0.03)


def test_randomized_roll_outs_move_the_reference_per_seed(place: tuple[TaskDemo, JobRequest]) -> None:
    demo, request = place
    steps = task_steps(request)
    with task_world(steps, demo.poses) as world:
        state = world.initial_state(None, demo.poses)
        draws = gaussian_draws(demo.poses["pad"], PerceptionUncertainty(position=0.02))
        seeds = np.array([3, 4, 3], dtype=np.int64)
        states = StepWorld(state, "pad", draws).states(world, seeds)
        pads = [world.body_poses(s)["pad"] for s in states]
        np.testing.assert_array_equal(pads[0], pads[2])
        assert 0.0 < np.linalg.norm(pads[0][:2] - demo.poses["pad"][:2]) < 0.1
        assert not np.allclose(pads[0], pads[1])
        task = StepTask(world, steps[1].step(), StepWorld(state, "pad", draws), check_draws=4)
        assert task.check_draws == 4
        assert StepTask(world, steps[1].step(), StepWorld(state, "pad")).check_draws == 1


def test_plan_task_refuses_an_empty_task() -> None:
    with pytest.raises(ValueError, match="at least one step"):
        plan_task([], {}, lambda s, p: np.zeros(6))


@pytest.mark.slow
def test_a_tower_with_its_base_seen_off_learns_the_failing_place(tower: tuple[TaskDemo, JobRequest]) -> None:
    demo, request = tower
    perceived = _off(demo.poses, "cube1", 0.0, 0.03)
    settings = TaskLearning(
        GraspLearning(world="perceived", max_updates=30), uncertainty=PerceptionUncertainty(position=0.03)
    )
    plan = plan_request(request, perceived, world_poses=demo.poses, settings=settings)
    assert plan.success and not plan.dmp_alone_success
    assert plan.steps[0].loop is None and plan.steps[2].loop is None  # the grasps were not learned
    assert plan.steps[1].loop is not None and plan.steps[1].updates >= 1
    assert plan.steps[3].result["drift"] < 1e-3 and TOWER_DWELL == 2.0
