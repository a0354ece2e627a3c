"""The simulated robot executes on the scene the avatar is configured with (``world.scene``)."""

from __future__ import annotations

import numpy as np

from avatar_station.config import WorldSettings
from avatar_station.robot import SimulatedRobot
from common import dmp
from common.scene import OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from input_station.scenario import RunOptions, Stack


def test_the_robot_executes_on_the_configured_scene() -> None:
    """A box moved 40 cm along the line to the arm's base is grasped by the floating hand and out of the
    arm's reach: the same checked trajectory must fail on a robot configured as the arm."""
    pose0 = OBJECTS["box"].default_pose
    reach, timing = split_demo(scripted_demo("box", pose0))
    policy = dmp.fit(reach.times, reach.poses)
    outcomes = {}
    for scene in ("floating", "arm"):
        robot = SimulatedRobot(WorldSettings(scene=scene, shift=(0.4, 0.0)))
        try:
            robot.begin_job("box", pose0)
            moved = robot.true_pose("box")
            trajectory = policy.rollout(goal=policy.retarget(pose0, moved)[1])[1]
            outcomes[scene] = robot.execute(trajectory, policy.dt, timing, "box")
        finally:
            robot.close()
    assert outcomes["floating"].success and outcomes["floating"].fingers >= 4
    assert not outcomes["arm"].success
    assert np.isfinite(outcomes["arm"].lift)


def test_a_scenario_on_the_arm_fails_a_grasp_that_the_floating_hand_makes() -> None:
    """``mmt-scenario --scene arm`` reaches the avatar's world: the same job (the box moved 30 cm along the
    line to the arm's base, perceived exactly) succeeds with the DMP alone on the floating hand and fails
    on the arm, where the grasp is out of reach."""
    task = {"max_updates": 1, "max_attempts": 1}
    summaries = {}
    for scene in ("floating", "arm"):
        stack = Stack(RunOptions("lan", scene=scene, shift=(0.3, 0.0), workers=0, quiet=True))
        try:
            with stack:
                job_id = stack.submit("box", seed=0, **task)["job_id"]
                view = stack.follow(job_id, timeout=180)
                summaries[scene] = (view["result"]["state"], stack.avatar_job(job_id)["summary"])
        finally:
            stack.cleanup()
    state, summary = summaries["floating"]
    assert state == "succeeded" and summary["dmp_only_success"] is True, summary.get("error")
    state, summary = summaries["arm"]
    # refused before the first check: nothing was simulated, so the farm has no verdict on the DMP alone
    assert state == "failed" and summary.get("dmp_only_success") is None, summary.get("error")
    # out of the arm's reach: refused before any learning, with the IK residual (avatar_station.reach)
    assert summary["reason"] == "out of reach" and summary["ik_grasp_error"] > 0.05, summary.get("error")
    assert summary.get("updates", 0) == 0


def test_a_box_moved_40_cm_is_deployed_through_the_safety_envelope() -> None:
    """Regression: the decoded DMP used to start with an acceleration step of α β Δg / τ² (13.5 m/s² for a
    40 cm move, refused by the envelope's 10 m/s²); with the goal filter the job deploys and grasps."""
    stack = Stack(RunOptions("lan", shift=(0.4, 0.0), workers=0, quiet=True))
    try:
        with stack:
            job_id = stack.submit("box", seed=0, max_attempts=1)["job_id"]
            view = stack.follow(job_id, timeout=180)
            summary = stack.avatar_job(job_id)["summary"]
    finally:
        stack.cleanup()
    assert view["result"]["state"] == "succeeded", summary.get("error")
    safety = summary["attempts"][0]["safety"]
    assert safety["ok"] and safety["peaks"]["acceleration"] < 10.0


def test_a_jobs_claimed_pose_never_moves_the_world_and_shifts_do_not_add_up() -> None:
    """Found: the simulated world moved the object relative to the pose each job *claimed*, so a job with
    an object at 1e300 put the box there for every later job, and the same job's shift compounded job
    after job. Now each job's object moves from its resting pose, and goes back when the job ends."""
    rest = OBJECTS["box"].default_pose
    moved = rest + np.array([0.10, 0.05, 0.0, 0.0, 0.0, 0.2])
    robot = SimulatedRobot(WorldSettings(shift=(0.10, 0.05), shift_yaw=0.2))
    try:
        for claimed in (rest, np.array([1e300, -7.0, 3.0, 0.0, 0.0, 9.0]), rest, moved, rest):
            robot.begin_job("box", claimed)
            np.testing.assert_allclose(robot.true_pose("box"), moved)
            np.testing.assert_allclose(robot.true_pose("cylinder"), OBJECTS["cylinder"].default_pose)
            robot.end_job()
            np.testing.assert_allclose(robot.true_pose("box"), rest)
        robot.begin_job("cylinder", rest)  # another object's job: the box stays at rest
        np.testing.assert_allclose(robot.true_pose("box"), rest)
        robot.end_job()
    finally:
        robot.close()


def test_every_job_through_the_daemons_meets_the_same_world() -> None:
    """The same demonstration three times, with an odd (but valid) one in between, through the real
    daemons with ``world.shift`` set: every job's object is in the same place and the first and last
    jobs end the same way."""
    rest = [float(v) for v in OBJECTS["box"].default_pose]
    odd = [0.6, -0.6, rest[2], 0.0, 0.0, 0.5]
    summaries = []
    stack = Stack(RunOptions("lan", shift=(0.10, 0.05), workers=0, quiet=True))
    try:
        with stack:
            for pose in (rest, odd, rest):
                job_id = stack.submit("box", seed=0, object_pose=pose, max_attempts=1)["job_id"]
                stack.follow(job_id, timeout=180)
                summaries.append(stack.avatar_job(job_id)["summary"])
    finally:
        stack.cleanup()
    expected = np.array(rest) + np.array([0.10, 0.05, 0.0, 0.0, 0.0, 0.0])
    for s in summaries:
        assert "true_pose" not in s  # the avatar never learns where the object truly is
        np.testing.assert_allclose(s["perceived_pose"], expected, atol=1e-12)  # perceived exactly
    first, last = summaries[0], summaries[2]
    assert first["dmp_only_success"] is last["dmp_only_success"] is True
    assert (first["updates"], first["success"], first["fingers"]) == (
        last["updates"],
        last["success"],
        last["fingers"],
    )
