"""The robot process runs tasks of several steps: its protocol's task commands are validated on both sides,
and over real Zenoh its world persists from one step to the next exactly as the in-process simulated robot's
does (the carried object stays in the hand, a placed cube stays where it was put, the hand starts each step
where the last one ended); a step outside a task is refused and the driver keeps serving."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from avatar_station.config import RobotDriverConfig, RobotSettings, WorldSettings
from avatar_station.robot import SimulatedRobot, StepCommand
from avatar_station.robot_client import RobotClient, RobotError, driver_zenoh, robot_zenoh
from avatar_station.robot_driver import RobotDriver
from avatar_station.robot_protocol import (
    ProtocolError,
    Request,
    decode_request,
    request,
    step_deployment_from_plain,
    step_timing_to_plain,
    step_to_plain,
)
from avatar_station.task_plan import perceived_poses, plan_task, task_steps
from common.scene import OBJECTS, body_spec
from common.scripted_operator import scripted_task_demo
from common.sequence import StepTiming
from input_station.scenario import wait_until
from input_station.steps import encode_task

WORLD = WorldSettings(shift=(0.05, 0.0), perception_error=0.01, perception_seed=3, uncertainty=0.02)
TOWER = ["cube2", "cube1", "cube3"]


def _step_args(**change: Any) -> dict[str, Any]:
    rest = OBJECTS["cube2"].default_pose
    trajectory = np.repeat(np.array([[*rest[:3], 0.0, 0.0, 0.0]]), 5, axis=0)
    command = StepCommand("place", "cube2", "cube1", trajectory, 0.01, StepTiming(), 1.0)
    return {**step_to_plain(command), "request": "s1", **change}


@pytest.mark.parametrize(
    ("change", "reason", "words"),
    [
        ({"trajectory": [[0.0, 0.0, math.nan, 0.0, 0.0, 0.0]] * 3}, "not_finite", "trajectory holds NaN"),
        ({"trajectory": [[0.0] * 5] * 3}, "bad_shape", "trajectory must have shape"),
        ({"trajectory": [[0.0] * 6]}, "bad_shape", "at least 2 poses"),
        ({"kind": "throw"}, "bad_payload", "step kind must be one of"),
        ({"object": "teapot"}, "unknown_object", "'teapot' is not an object"),
        ({"support": "shelf"}, "unknown_object", "'shelf' is not a body"),
        ({"support": "cube2"}, "bad_payload", "is the object it carries"),
        ({"kind": "grasp"}, "bad_payload", "a grasp step has no support"),
        ({"timing": {"grip_duration": 0.6}}, "bad_payload", "step timing must be a map of exactly"),
        ({"timing": {**step_timing_to_plain(StepTiming()), "rise_duration": 0.0}}, "bad_payload", "positive"),
        ({"dwell": 100.0}, "bad_payload", "dwell must be in"),
        ({"dt": 0.0}, "bad_payload", "dt must be in"),
        ({"request": ""}, "bad_payload", "request id"),
    ],
)
def test_the_driver_side_refuses_a_bad_step_with_a_reason(
    change: dict[str, Any], reason: str, words: str
) -> None:
    good = decode_request("execute_step", request("execute_step", **_step_args()))
    assert isinstance(good, Request) and good.step is not None and good.step.trajectory.shape == (5, 6)
    assert good.step.support == "cube1" and good.step.timing == StepTiming()
    with pytest.raises(ProtocolError) as caught:
        decode_request("execute_step", request("execute_step", **_step_args(**change)))
    assert caught.value.reason == reason and words in caught.value.message, caught.value


@pytest.mark.parametrize(
    ("bodies", "support", "reason"),
    [
        (["cube2", "cube9"], "cube2", "unknown_object"),
        (["cube2", "cube1"], "pad", "unknown_object"),
        (["cube2", "cube2"], "cube2", "bad_payload"),
        (["pad"], "pad", "bad_payload"),
        ("cube1", "cube1", "bad_payload"),
        ([f"cube{i}" for i in range(12)], "cube1", "bad_payload"),
    ],
)
def test_the_driver_side_refuses_a_bad_task(bodies: Any, support: str, reason: str) -> None:
    good = decode_request("begin_task", request("begin_task", bodies=["cube1", "pad"], support="pad"))
    assert good.bodies == ("cube1", "pad") and good.support == "pad"
    with pytest.raises(ProtocolError) as caught:
        decode_request("begin_task", request("begin_task", bodies=bodies, support=support))
    assert caught.value.reason == reason, caught.value


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"metrics": {"placement_error": math.nan}}, "not_finite"),
        ({"metrics": {"placement_error": "far"}}, "bad_payload"),
        ({"metrics": [1.0]}, "bad_record"),
        ({"hand": [0.0] * 4}, "bad_pose"),
        ({"success": 1}, "bad_record"),
    ],
)
def test_the_avatar_side_refuses_a_bad_step_reply(change: dict[str, Any], reason: str) -> None:
    good = {"success": True, "metrics": {"placement_error": 0.004}, "hand": [0.0] * 6}
    assert step_deployment_from_plain(good).metrics == {"placement_error": 0.004}
    with pytest.raises(ProtocolError) as caught:
        step_deployment_from_plain({**good, **change})
    assert caught.value.reason == reason, caught.value


# ---------------------------------------------------------------------------------------------- over Zenoh
@pytest.fixture
def link(tmp_path: Path) -> Iterator[tuple[RobotClient, Callable[[], RobotDriver]]]:
    settings = RobotSettings(timeout=5.0, retry=0.05, world=WORLD)
    client = RobotClient(settings, robot_zenoh(settings, tmp_path, "avatar"), scene="floating").open()
    drivers: list[RobotDriver] = []

    def start() -> RobotDriver:
        driver = RobotDriver(
            RobotDriverConfig(zenoh=driver_zenoh(client.zenoh_settings), world=WORLD)
        ).start()
        drivers.append(driver)
        wait_until(client.ping, 20, "the driver to answer", poll=0.02)
        return driver

    try:
        yield client, start
    finally:
        for driver in drivers:
            driver.close()
        client.close()


def _commands() -> list[StepCommand]:
    """The tower's four steps planned (the DMP alone) where the driver's world has moved cube1."""
    demo = scripted_task_demo("tower")
    steps = task_steps(encode_task(demo.demo, demo.poses))
    poses = {n: np.array(p, dtype=float) for n, p in demo.poses.items()}
    poses["cube1"][0] += WORLD.shift[0]
    plan = plan_task(steps, poses, perceived_poses(poses, steps), task_kind="tower", settings=None)
    return [
        StepCommand(
            s.step.kind, s.step.obj, s.run.support, s.trajectory, s.policy_dmp.dt, s.run.timing, s.run.dwell
        )
        for s in plan.steps
    ]


def test_a_task_through_the_driver_persists_between_steps_as_in_process(link: Any) -> None:
    client, start = link
    driver = start()
    local = SimulatedRobot(WORLD)
    try:
        for robot in (client, local):
            robot.begin_job("cube2", OBJECTS["cube2"].default_pose)
            robot.begin_task(TOWER, "cube1")
        for body in TOWER:
            assert np.array_equal(client.perceive(body).pose, local.perceive(body).pose), body
        cube1 = client.perceive("cube1").pose
        assert cube1[0] == pytest.approx(OBJECTS["cube1"].default_pose[0] + 0.05 + driver.robot._error[0])
        commands = _commands()
        for k, command in enumerate(commands):
            got, want = client.execute_step(command), local.execute_step(command)
            assert got.success == want.success and got.metrics == want.metrics, k
            assert np.array_equal(got.hand, want.hand) and np.array_equal(client.hand_pose(), got.hand)
            world = client.world_state()
            if k == 0:  # the carried cube is in the hand, above its resting height, between the steps
                assert world["cube2"][2] > body_spec("cube2").default_pose[2] + 0.05
            if k == 1:  # cube2 stays on cube1 while the hand fetches cube3
                assert world["cube2"][2] == pytest.approx(0.075, abs=0.005)
        assert [c.kind for c in commands] == ["grasp", "place", "grasp", "place"]
        world = client.world_state()
        assert world["cube3"][2] == pytest.approx(0.125, abs=0.006)  # the tower stands
        assert client.state().executions == 4
        client.end_job()
        client.begin_job("box", OBJECTS["box"].default_pose)
        with pytest.raises(RobotError) as caught:  # no task begun in this job: refused, not run
            client.execute_step(commands[0])
        assert caught.value.reason == "refused" and "no task has begun" in str(caught.value)
        assert client.state().executions == 4 and client.perceive("box").pose.shape == (6,)
    finally:
        local.close()


def test_a_driver_restarted_in_a_task_begins_its_world_afresh(link: Any) -> None:
    client, start = link
    first = start()
    client.begin_job("cube2", OBJECTS["cube2"].default_pose)
    client.begin_task(TOWER, "cube1")
    client.execute_step(_commands()[0])
    assert client.world_state()["cube2"][2] > 0.08
    first.close()
    second = start()
    assert second.state().job is None
    seen = client.perceive("cube2")  # the job context names the task: the new driver begins it again
    assert second.robot.task_bodies == ("cube2", "cube1", "cube3")
    assert seen.pose[2] == pytest.approx(body_spec("cube2").default_pose[2], abs=1e-6)


@pytest.mark.parametrize(
    "rpy", [(math.pi / 2, 0.0, 0.5), (0.0, -math.pi / 2, -2.0), (math.pi, 0.0, 1.0), (0.0, 0.0, 0.3)]
)
def test_a_cube_seen_on_a_side_is_the_same_cube_upright(rpy: tuple[float, float, float]) -> None:
    """A cube fallen on a side is decoded against an upright pose with the same faces (every axis of the
    upright cube is one of the fallen cube's axes, up to sign); a pad is left as it is."""
    from avatar_station.task_deploy import upright
    from common import frames

    pose = np.array([0.3, 0.1, 0.025, *rpy])
    up = upright("cube3", pose)
    assert np.array_equal(up[:3], pose[:3]) and up[3] == up[4] == 0.0
    fallen, standing = frames.euler_to_matrix(pose[3:]), frames.euler_to_matrix(up[3:])
    dots = np.abs(standing.T @ fallen)
    assert np.allclose(np.sort(dots, axis=1)[:, -1], 1.0, atol=1e-9), dots
    tilted_pad = np.array([0.0, -0.3, 0.002, 0.1, 0.0, 0.2])
    assert np.array_equal(upright("pad", tilted_pad), tilted_pad)
