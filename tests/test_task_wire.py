"""Tasks of several steps on the wire: schema version 2, a version-1 grasp still accepted, bad tasks refused
by the message validation (so the avatar refuses what crossed the link) and at the avatar's intake."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from avatar_station.intake import Accepted, parse_job_request
from common import codec, keys
from common import messages as m
from common.scripted_operator import scripted_task_demo
from common.vocabulary import TASKS
from input_station.demo_files import encode_job
from input_station.steps import encode_task

MAX_SIZE = codec.DEFAULT_MAX_SIZE


@pytest.fixture(scope="module")
def tower() -> m.JobRequest:
    demo = scripted_task_demo("tower")
    return encode_task(demo.demo, demo.poses, n_basis=20)


@pytest.fixture(scope="module")
def grasp_v2() -> m.JobRequest:
    demo = scripted_task_demo("grasp", target="box")
    return encode_job(demo.demo, "box", demo.poses["box"])


def _fields(request: m.JobRequest) -> dict[str, Any]:
    return {name: getattr(request, name) for name in type(request).model_fields}


def _with(request: m.JobRequest, **changes: Any) -> m.JobRequest:
    return m.JobRequest.model_validate({**_fields(request), **changes})


def _step(request: m.JobRequest, i: int, **changes: Any) -> m.TaskStep:
    s = request.then[i]
    return m.TaskStep.model_validate({**{n: getattr(s, n) for n in type(s).model_fields}, **changes})


def test_a_tower_round_trips_through_the_codec_at_version_2(tower: m.JobRequest) -> None:
    assert m.SCHEMA_VERSION == 2 and tower.schema_version == 2
    back = codec.decode(codec.encode(tower), expect=m.JobRequest)
    assert back == tower
    steps = back.steps()
    assert [s.kind for s in steps] == list(TASKS["tower"].steps)
    assert [s.reference for s in steps] == ["cube2", "cube1", "cube3", "cube2"]
    assert back.task_kind == "tower" and back.object_name == "cube2" and back.first_object == "cube2"
    np.testing.assert_allclose(
        steps[3].reference_pose, [0.3, 0.0, 0.075, 0.0, 0.0, 0.0], atol=1e-3
    )  # on cube1
    assert len(codec.encode(tower)) < MAX_SIZE


def test_a_version_1_grasp_is_still_accepted(grasp_v2: m.JobRequest) -> None:
    old = grasp_v2.at_version(1)
    assert old.schema_version == 1
    data = codec.encode(old)
    assert msgpack.unpackb(data, ext_hook=lambda c, p: p)["schema_version"] == 1
    back = codec.decode(data, expect=m.JobRequest)
    assert back.schema_version == 1 and back.then == () and back.task_kind == "grasp"
    (step,) = back.steps()
    assert step.kind == "grasp" and step.reference == "box"
    assert step.timing.rise_delay == pytest.approx(back.grasp.close_duration + back.grasp.hold_duration)
    accepted = parse_job_request(keys.job_request(back.job_id), data, max_size=MAX_SIZE)
    assert isinstance(accepted, Accepted) and accepted.request == back


def test_version_1_cannot_carry_a_task_of_steps(tower: m.JobRequest) -> None:
    with pytest.raises(ValueError, match="schema version 1 carries a single grasp"):
        tower.at_version(1)
    raw = msgpack.unpackb(codec.encode(tower), ext_hook=lambda c, p: msgpack.ExtType(c, p), raw=False)
    raw["schema_version"] = 1
    with pytest.raises(codec.WireError) as info:
        codec.decode(msgpack.packb(raw, use_bin_type=True), expect=m.JobRequest)
    assert info.value.reason is codec.Reason.INVALID and "version 2" in info.value.message


@pytest.mark.parametrize("version", [0, 3, 99])
def test_unknown_versions_are_refused(grasp_v2: m.JobRequest, version: int) -> None:
    raw = msgpack.unpackb(codec.encode(grasp_v2), ext_hook=lambda c, p: msgpack.ExtType(c, p), raw=False)
    raw["schema_version"] = version
    with pytest.raises(codec.WireError) as info:
        codec.decode(msgpack.packb(raw, use_bin_type=True))
    assert info.value.reason is codec.Reason.SCHEMA_VERSION


def _bad_tasks(tower: m.JobRequest) -> list[tuple[str, dict[str, Any], str]]:
    t = tower.then
    many = (t[0], t[1], t[2]) * 3  # 1 + 9 steps
    return [
        ("too many steps", {"then": many, "task_kind": "tower"}, f"at most {m.MAX_TASK_STEPS} steps"),
        ("place onto itself", {"then": (_step(tower, 0, reference="cube2"), t[1], t[2])}, "on itself"),
        ("grasp a pad", {"then": (t[0], _step(tower, 1, reference="pad"), t[2])}, "cannot grasp"),
        (
            "grasp the object under another",
            {"then": (t[0], _step(tower, 1, reference="cube1"), _step(tower, 2, reference="cube2"))},
            "another object stands on",
        ),
        ("not a stack", {"then": (t[0], t[1], _step(tower, 2, reference="cube1"))}, "not on 'cube2'"),
        ("steps of another task", {"task_kind": "place"}, "a place task has the steps grasp, place"),
        (
            "the hand opens twice",
            {"then": (t[0], _step(tower, 1, kind="place", reference="cube2"), t[2])},
            "opened at step 2 and never closed again",
        ),
        (
            "the hand closes twice",
            {"then": (_step(tower, 1, reference="cube1"), t[0], t[1], t[2])},
            "still holds what step 1 grasped",
        ),
        ("first object not named", {"object_name": None}, "names its first object"),
        ("first object of another kind", {"object_name": "box"}, "is a box, not a cube"),
    ]


def test_bad_tasks_are_refused_by_the_message_with_a_reason(tower: m.JobRequest) -> None:
    for name, changes, reason in _bad_tasks(tower):
        with pytest.raises(ValidationError, match=reason):
            _with(tower, **changes)
        assert m.task_problem(m.JobRequest.model_construct(**{**_fields(tower), **changes})), name


def test_an_unknown_reference_object_is_refused(tower: m.JobRequest) -> None:
    with pytest.raises(ValidationError, match="reference"):
        _step(tower, 0, reference="cube9")
    raw = msgpack.unpackb(codec.encode(tower), ext_hook=lambda c, p: msgpack.ExtType(c, p), raw=False)
    raw["then"][0]["reference"] = "cube9"
    with pytest.raises(codec.WireError) as info:
        codec.decode(msgpack.packb(raw, use_bin_type=True), expect=m.JobRequest)
    assert info.value.reason is codec.Reason.INVALID and info.value.field == "then.0.reference"


def test_the_avatar_rejects_a_bad_task_that_crossed_the_link(tower: m.JobRequest) -> None:
    raw = msgpack.unpackb(codec.encode(tower), ext_hook=lambda c, p: msgpack.ExtType(c, p), raw=False)
    raw["then"][1]["reference"] = "pad"
    got = parse_job_request(
        keys.job_request(tower.job_id), msgpack.packb(raw, use_bin_type=True), max_size=MAX_SIZE
    )
    assert not isinstance(got, Accepted)
    assert got.job_id == tower.job_id and got.reason == "invalid" and "cannot grasp" in got.message


def test_the_avatar_accepts_a_valid_task_of_several_steps(tower: m.JobRequest) -> None:
    got = parse_job_request(keys.job_request(tower.job_id), codec.encode(tower), max_size=MAX_SIZE)
    assert isinstance(got, Accepted), got
    assert got.request.task_kind == "tower" and len(got.request.then) == 3


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_the_avatar_checks_every_steps_dmp(tower: m.JobRequest) -> None:
    spec = tower.then[2].dmp.to_arrays()
    # The scaled formulation with a demonstrated amplitude just above its floor multiplies the forcing by
    # ~1e5: weights of 1e307 then roll out to infinities.
    spec.update(
        weights=np.full_like(spec["weights"], 1e307), formulation="scaled", demo_amplitude=np.full(6, 1.1e-6)
    )
    bad = _step(tower, 2, dmp=m.DmpSpec.model_validate(spec))
    request = _with(tower, then=(tower.then[0], tower.then[1], bad))
    got = parse_job_request(keys.job_request(request.job_id), codec.encode(request), max_size=MAX_SIZE)
    assert not isinstance(got, Accepted)
    assert got.reason == "bad_dmp" and got.message.startswith("step 4's DMP rolls out to NaN or infinite")


def test_step_timing_converts_to_the_simulation_and_back() -> None:
    wire = m.StepTiming(
        grip_duration=0.8, rise_delay=0.2, rise_height=0.1, rise_duration=0.6, settle_duration=1.0
    )
    sim = wire.to_sim()
    assert m.StepTiming.from_sim(sim) == wire
    with pytest.raises(ValueError, match="during the grip change"):
        sim.to_grasp()


def test_the_avatar_checks_every_steps_poses_against_the_workspace(tower: m.JobRequest) -> None:
    """A later step's reference pose off the table is refused naming that step (the first step's fields
    are checked as a single grasp's are)."""
    far = _step(tower, 1, reference_pose=(2.5, 0.0, 0.035, 0.0, 0.0, 0.0))
    request = _with(tower, then=(tower.then[0], far, tower.then[2]))
    got = parse_job_request(keys.job_request(request.job_id), codec.encode(request), max_size=MAX_SIZE)
    assert not isinstance(got, Accepted)
    assert got.reason == "bad_pose" and got.message.startswith("step 3's reference_pose"), got.message


def test_a_status_names_the_step_within_version_2_and_without_it_still_decodes() -> None:
    job_id = keys.new_job_id()
    status = m.JobStatus(
        job_id=job_id,
        seq=3,
        state="deploying",
        step=2,
        steps=4,
        step_kind="place",
        step_object="cube2",
        step_status="deploying",
    )
    back = codec.decode(codec.encode(status), expect=m.JobStatus)
    assert (back.step, back.steps, back.step_kind, back.step_object, back.step_status) == (
        2,
        4,
        "place",
        "cube2",
        "deploying",
    )
    # What an avatar of before the step fields sent (version 2, none of them) decodes, with no step.
    older = msgpack.unpackb(codec.encode(status), raw=False)
    for name in ("step", "steps", "step_kind", "step_object", "step_status"):
        older.pop(name)
    plain = codec.decode(msgpack.packb(older, use_bin_type=True), expect=m.JobStatus)
    assert plain.step is None and plain.steps is None and plain.state == "deploying"
    with pytest.raises(ValueError, match="schema version 1 carries no step"):
        status.at_version(1)
    assert m.JobStatus(job_id=job_id, seq=1, state="learning").at_version(1).schema_version == 1
    for bad in ({"step": 5, "steps": 4}, {"step": 0}, {"step_kind": "throw"}, {"step_status": "Deploying!"}):
        with pytest.raises(ValidationError):
            m.JobStatus(job_id=job_id, seq=1, state="learning", **bad)
