"""Message models: validation of ids, arrays, ranges and types; the DMP round trip."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from common import dmp as dmp_mod
from common import keys
from common import messages as m


def demo_dmp(n_basis: int = 50) -> dmp_mod.Dmp:
    t = np.linspace(0.0, 2.0, 201)
    poses = np.stack([0.1 * np.sin((i + 1) * t) for i in range(6)], axis=1)
    return dmp_mod.fit(t, poses, n_basis=n_basis)


def request(**changes: object) -> m.JobRequest:
    fields: dict[str, object] = dict(
        job_id=keys.new_job_id(),
        dmp=m.DmpSpec.from_dmp(demo_dmp()),
        object_kind="box",
        object_pose=np.array([0.5, 0.0, 0.05, 0.0, 0.0, 0.3]),
    )
    fields.update(changes)
    return m.JobRequest.model_validate(fields)


def test_dmp_spec_round_trips_through_dmp_arrays() -> None:
    d = demo_dmp()
    spec = m.DmpSpec.from_dmp(d)
    back = spec.to_dmp()
    np.testing.assert_array_equal(back.weights, d.weights)
    np.testing.assert_array_equal(back.goal, d.goal)
    assert back.params == d.params and back.dt == d.dt and back.duration == d.duration
    assert set(spec.to_arrays()) == set(d.to_arrays())


def test_arrays_are_read_only_float64_copies() -> None:
    pose = np.arange(6)  # ints are accepted and converted
    r = request(object_pose=pose)
    assert r.object_pose.dtype == np.float64 and not r.object_pose.flags.writeable
    pose[0] = 99
    assert r.object_pose[0] == 0.0


def test_defaults_are_the_paper_settings() -> None:
    r = request()
    assert r.schema_version == m.SCHEMA_VERSION and r.type == "JobRequest"
    assert r.task.learner == "pi2" and r.task.rollouts_per_update == 7 and r.task.max_updates == 100
    assert r.grasp.lift_height > 0 and r.created_at > 0


@pytest.mark.parametrize(
    ("changes", "error_type"),
    [
        ({"job_id": "job-1"}, "job_id"),
        ({"object_pose": [0.0] * 5}, "array_shape"),
        ({"object_pose": ["a"] * 6}, "array_dtype"),
        ({"object_pose": [0.0, float("nan"), 0, 0, 0, 0]}, "non_finite"),
        ({"object_kind": "sphere"}, "literal_error"),
        ({"grasp": {"lift_height": -0.1}}, "greater_than_equal"),
        ({"grasp": {"close_duration": 0.0}}, "greater_than"),
        ({"grasp": {"close_duration": 100.0}}, "less_than_equal"),
        ({"task": {"learner": "sgd"}}, "literal_error"),
        ({"task": {"max_updates": "10"}}, "int_type"),
        ({"task": {"goal_learning": "yes"}}, "bool_type"),
        ({"task": {"learning_world": "imagined"}}, "literal_error"),
        ({"extra": 1}, "extra_forbidden"),
    ],
)
def test_job_request_refuses_bad_fields(changes: dict[str, object], error_type: str) -> None:
    with pytest.raises(ValidationError) as info:
        request(**changes)
    assert error_type in {e["type"] for e in info.value.errors()}


def test_dmp_spec_limits() -> None:
    good = m.DmpSpec.from_dmp(demo_dmp()).to_arrays()
    cases: list[tuple[dict[str, object], str]] = [
        ({"weights": np.full((6, 50), np.inf)}, "non_finite"),
        ({"weights": np.zeros((6, m.MAX_BASIS + 1))}, "array_shape"),
        ({"weights": np.zeros((7, 50))}, "array_shape"),
        ({"dt": 1e-6}, "value_error"),  # far too many roll-out steps
        ({"dt": 3.0}, "value_error"),  # longer than the movement
        ({"s_end": 1.5}, "less_than"),
        ({"formulation": "other"}, "literal_error"),
    ]
    for change, error in cases:
        with pytest.raises(ValidationError) as info:
            m.DmpSpec.model_validate(good | change)
        assert error in {e["type"] for e in info.value.errors()}, change


def test_status_result_world_heartbeat_validate() -> None:
    job = keys.new_job_id()
    s = m.JobStatus(job_id=job, seq=3, state=m.JobState.LEARNING, update_count=12, best_cost=0.4, fingers=4)
    assert not s.state.final and m.JobState("succeeded").final
    with pytest.raises(ValidationError):
        m.JobStatus(job_id=job, seq=-1, state=m.JobState.LEARNING)
    with pytest.raises(ValidationError):
        m.JobStatus(job_id=job, seq=0, state="thinking")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        m.JobStatus(job_id=job, seq=0, state=m.JobState.LEARNING, fingers=6)
    with pytest.raises(ValidationError):
        m.JobResult(job_id=job, seq=1, state="learning")  # type: ignore[arg-type]  # not final
    with pytest.raises(ValidationError):
        m.WorldState(seq=0, objects={"Box!": np.zeros(6)})
    with pytest.raises(ValidationError):
        m.Heartbeat(sender="input", seq=0, expected_delay=-1.0)
    with pytest.raises(ValidationError):
        m.Heartbeat(sender="input", seq=0, expected_delay=1.0, status_seqs={"not-a-job": 1})


def test_equality_compares_arrays_by_value() -> None:
    r = request()
    same = m.JobRequest.model_validate(r.model_dump())
    assert r == same
    other = m.JobRequest.model_validate(r.model_dump() | {"object_pose": np.ones(6)})
    assert r != other


def test_json_mode_gives_lists() -> None:
    r = request()
    again = m.JobRequest.model_validate_json(r.model_dump_json())
    assert again == r
    schema = m.JobRequest.model_json_schema()
    assert schema["$defs"]["DmpSpec"]["properties"]["weights"]["type"] == "array"


def test_grasp_timing_matches_the_simulator() -> None:
    from common.messages import GraspTiming
    from common.sim import GraspTiming as SimGraspTiming

    assert GraspTiming().to_sim() == SimGraspTiming()
    custom = SimGraspTiming(close_duration=0.8, hold_duration=0.0, lift_height=0.05)
    assert GraspTiming.from_sim(custom).to_sim() == custom
