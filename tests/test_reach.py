"""A grasp out of the arm's reach fails at once, with the IK residual, instead of learning in vain."""

from __future__ import annotations

import time

import numpy as np
import pytest

from avatar_station.grasp_task import GraspSetup, PerceptionUncertainty
from avatar_station.reach import OUT_OF_REACH, check_job
from common import dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from input_station.scenario import RunOptions, Stack


def _setup(shift: tuple[float, float]) -> tuple[dmp.Dmp, GraspSetup]:
    rest = OBJECTS["box"].default_pose
    reach, timing = split_demo(scripted_demo("box", rest))
    moved = rest.copy()
    moved[:2] += shift
    setup = GraspSetup(
        target="box",
        hand_start=DEFAULT_HAND_POSE.copy(),
        demo_object_pose=rest,
        perceived_pose=moved,
        timing=timing,
        uncertainty=PerceptionUncertainty(position=0.02),
    )
    return dmp.fit(reach.times, reach.poses), setup


def test_the_arms_ik_tells_reachable_from_unreachable_grasps() -> None:
    """The box moved 35 cm along the line to the arm's base is ~15 cm beyond the stretched elbow; 10 cm
    and 5 cm away it is grasped (docs/results: the DMP alone grasps there); the floating hand reaches all."""
    received, far = _setup((0.35, 0.0))
    report = check_job("arm", received, far)
    assert not report.ok and report.residual is not None and report.residual > 0.1 > OUT_OF_REACH
    assert report.reason.startswith("out of reach: the arm's inverse kinematics misses the grasp by")
    assert check_job("floating", received, far).ok and check_job("floating", received, far).residual is None
    received, near = _setup((0.10, 0.05))
    near_report = check_job("arm", received, near)
    assert near_report.ok and near_report.residual is not None and near_report.residual < 0.005


@pytest.mark.slow  # the default suite has the arm case in tests/test_robot.py (30 cm, one update allowed)
def test_an_out_of_reach_job_fails_at_once_with_the_residual() -> None:
    """Found: ``--object box --shift 0.35 0 --learner power --scene arm`` spent 100 updates (801 roll-outs,
    104 s) before failing with 'no successful grasp in simulation'."""
    stack = Stack(RunOptions("lan", scene="arm", shift=(0.35, 0.0), learner="power", workers=0, quiet=True))
    try:
        with stack:
            t0 = time.monotonic()
            job_id = stack.submit("box", seed=0, learner="power")["job_id"]
            view = stack.follow(job_id, timeout=180)
            took = time.monotonic() - t0
            summary = stack.avatar_job(job_id)["summary"]
    finally:
        stack.cleanup()
    assert view["result"]["state"] == "failed"
    assert summary["reason"] == "out of reach"
    assert summary["error"].startswith("out of reach") and "residual" in summary["error"]
    assert np.isfinite(summary["ik_grasp_error"]) and summary["ik_grasp_error"] > 0.1
    assert summary.get("updates", 0) == 0 and summary.get("attempts", []) == []
    print(f"\nout-of-reach job answered in {took:.1f} s (residual {summary['ik_grasp_error']:.3f} m)")
