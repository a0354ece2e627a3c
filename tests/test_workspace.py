"""The one pose check (common.workspace), and both stations refusing poses outside the workspace."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from avatar_station.intake import Accepted, Rejected, parse_job_request
from common import codec, keys
from common.messages import DmpSpec, JobRequest, WorldState
from common.scripted_operator import scripted_demo
from common.workspace import (
    MAX_ANGLE,
    RECORDING_SLACK,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    PoseError,
    check_pose,
    check_poses,
    in_workspace,
)
from input_station.demo_files import encode_job
from input_station.local_model import LocalModel

BOX = [0.0, 0.0, 0.035, 0.0, 0.0, 0.0]


def test_check_pose_names_the_field_and_the_axis() -> None:
    assert check_pose("p", BOX, workspace=True).tolist() == BOX
    with pytest.raises(PoseError, match=r"p must be a 6-D pose .* got shape \(5,\)"):
        check_pose("p", BOX[:5])
    with pytest.raises(PoseError, match="p contains NaN"):
        check_pose("p", [math.nan, 0, 0, 0, 0, 0])
    with pytest.raises(PoseError, match="p is not numeric"):
        check_pose("p", ["a", 0, 0, 0, 0, 0])
    check_pose("p", [-2500.0, 0, 0, 0, 0, 0])  # finite is all that is asked without workspace=True
    for axis, value, match in (
        (0, -2500.0, r"x = -2500 m lies outside the workspace \(x in \[-0.8, 0.8\] m\)"),
        (1, 1e300, r"y = 1e\+300 m"),
        (2, -0.01, r"z = -0.01 m"),
        (2, 0.81, r"z = 0.81 m"),
        (5, MAX_ANGLE + 0.1, r"yaw = 12.6\d* rad is beyond"),
    ):
        pose = list(BOX)
        pose[axis] = value
        with pytest.raises(PoseError, match=match):
            check_pose("object_pose", pose, workspace=True)
        assert not in_workspace(pose)
    assert check_pose("q", [*WORKSPACE_LOW, 0, 0, 0], workspace=True) is not None
    assert check_pose("q", [*WORKSPACE_HIGH, 0, 0, MAX_ANGLE], workspace=True) is not None
    dipped = [0.0, 0.0, -RECORDING_SLACK / 2, 0, 0, 0]
    assert in_workspace(dipped, slack=RECORDING_SLACK) and not in_workspace(dipped)


def test_check_poses_names_the_first_bad_row() -> None:
    poses = np.tile(BOX, (5, 1))
    poses[3, 1] = 0.9
    with pytest.raises(PoseError, match=r"demo row 3: y = 0.9 m"):
        check_poses("demo", poses, workspace=True)
    with pytest.raises(PoseError, match="must have 4 rows"):
        check_poses("demo", poses, 4)


def _payload(
    job_id: str, object_pose: list[float], offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> bytes:
    request = encode_job(scripted_demo("box"), "box", BOX, job_id=job_id)
    if any(offset):  # a DMP moved by hand after encoding: what a hostile sender can do
        d = request.dmp.to_dmp()
        moved = replace(d, start=d.start + np.array([*offset, 0.0, 0.0, 0.0]))
        request = request.model_copy(update={"dmp": DmpSpec.from_dmp(moved)})
    fields = {**dict(request), "object_pose": np.asarray(object_pose, dtype=float)}
    return codec.encode(JobRequest.model_construct(**fields))


def test_the_avatar_refuses_a_job_whose_object_or_dmp_leaves_the_workspace() -> None:
    """Found: a demonstration starting at x = -2500 m, or an object_pose of 1e300, was accepted and then
    failed as an 'internal error' with a traceback (and moved the simulated world)."""
    job_id = keys.new_job_id()
    good = parse_job_request(keys.job_request(job_id), _payload(job_id, BOX), max_size=1 << 20)
    assert isinstance(good, Accepted)
    far = parse_job_request(
        keys.job_request(job_id), _payload(job_id, [1e300, 0, 0.035, 0, 0, 0]), max_size=1 << 20
    )
    assert isinstance(far, Rejected) and far.reason == "bad_pose"
    assert far.message.startswith("object_pose: x = 1e+300 m lies outside the workspace"), far.message
    away = _payload(job_id, BOX, offset=(-2500.0, 0.0, 0.0))
    start = parse_job_request(keys.job_request(job_id), away, max_size=1 << 20)
    assert isinstance(start, Rejected) and start.reason == "bad_pose"
    assert start.message.startswith("dmp.start: x = -2500.25 m"), start.message


def test_the_operators_model_ignores_reported_poses_off_the_table() -> None:
    model = LocalModel()
    before = model.pose("box")
    moved = np.array([0.1, 0.05, 0.035, 0, 0, 0])
    assert model.apply(
        WorldState(seq=1, objects={"box": np.array([1e300, 0, 0.035, 0, 0, 0]), "cube1": moved})
    )
    np.testing.assert_array_equal(model.pose("box"), before)
    np.testing.assert_array_equal(model.pose("cube1"), moved)
    assert model.snapshot()["refused_poses"] == 1
