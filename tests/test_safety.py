"""The safety envelope: demonstrated grasps pass, anything outside a limit is rejected with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_station.safety import SafetyLimits, check_deployment, check_trajectory
from common import dmp
from common.scene import TIMESTEP
from common.scripted_operator import scripted_demo, split_demo


@pytest.fixture(scope="module")
def reach() -> tuple[np.ndarray, float]:
    part, _timing = split_demo(scripted_demo("box"))
    d = dmp.fit(part.times, part.poses)
    return d.rollout()[1], d.dt


@pytest.mark.parametrize("target", ["box", "cylinder", "cube"])
def test_demonstrated_grasps_are_inside_the_envelope(target: str) -> None:
    part, timing = split_demo(scripted_demo(target))
    report = check_deployment(part.poses, float(part.times[1] - part.times[0]), timing)
    assert report.ok, report.reason
    assert report.peaks["min_height"] > SafetyLimits().min_height


def test_pressing_into_the_table_is_rejected(reach: tuple[np.ndarray, float]) -> None:
    poses, dt = reach
    low = poses.copy()
    low[:, 2] -= np.linspace(0.0, 0.03, len(low))  # the goal driven 3 cm down
    report = check_deployment(low, dt)
    assert not report.ok
    assert any(v.limit == "table clearance" for v in report.violations)
    assert "table clearance" in report.reason


def test_leaving_the_workspace_is_rejected(reach: tuple[np.ndarray, float]) -> None:
    poses, dt = reach
    far = poses.copy()
    far[:, 0] += np.linspace(0.0, 1.0, len(far))
    report = check_deployment(far, dt)
    assert [v.limit for v in report.violations if v.limit.startswith("workspace")] == ["workspace x max"]


def test_speed_and_acceleration_limits(reach: tuple[np.ndarray, float]) -> None:
    poses, dt = reach
    jerky = poses.copy()
    jerky[::2, 1] += 0.02  # a 2 cm zig-zag every step: action-space noise sent straight to the robot
    report = check_trajectory(jerky, dt)
    assert {"speed", "acceleration"} <= {v.limit for v in report.violations}
    fast = check_trajectory(poses, dt, SafetyLimits(max_speed=0.05))
    assert [v.limit for v in fast.violations] == ["speed"]
    spin = poses.copy()
    spin[:, 5] += np.linspace(0.0, 20.0, len(spin))
    assert "angular speed" in {v.limit for v in check_trajectory(spin, dt).violations}


def test_non_finite_poses_are_rejected(reach: tuple[np.ndarray, float]) -> None:
    poses, dt = reach
    bad = poses.copy()
    bad[10, 3] = np.nan
    report = check_trajectory(bad, dt)
    assert not report.ok and report.violations[0].limit == "finite"


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="shape"):
        check_trajectory(np.zeros((10, 3)), TIMESTEP)
    with pytest.raises(ValueError, match="dt"):
        check_trajectory(np.zeros((10, 6)), 0.0)
    with pytest.raises(ValueError, match="workspace_low"):
        SafetyLimits(workspace_low=(0, 0, 1), workspace_high=(1, 1, 0.5))
    with pytest.raises(ValueError, match="max_speed"):
        SafetyLimits(max_speed=-1.0)
