"""The version policy (docs/wire.md#versions): major.minor; a newer minor's unknown optional fields are
accepted, ignored and logged once; a major this build does not read is refused with the reason; version 1
(a single grasp) is read as 1.0, and 1.0 and 2.0 messages are byte for byte what older builds wrote."""

from __future__ import annotations

import logging
import uuid
from typing import Any

import msgpack
import numpy as np
import pytest

from common import codec, keys
from common import messages as m
from common.scripted_operator import scripted_task_demo
from input_station.demo_files import encode_job
from input_station.steps import encode_task


@pytest.fixture(scope="module")
def request_v2() -> m.JobRequest:
    demo = scripted_task_demo("grasp", target="box")
    return encode_job(demo.demo, "box", demo.poses["box"], n_basis=10)


@pytest.fixture(scope="module")
def tower() -> m.JobRequest:
    demo = scripted_task_demo("tower")
    return encode_task(demo.demo, demo.poses, n_basis=10)


def _raw(message: m.WireMessage) -> dict[str, Any]:
    return msgpack.unpackb(codec.encode(message), ext_hook=lambda c, p: msgpack.ExtType(c, p), raw=False)


def _pack(tree: dict[str, Any]) -> bytes:
    return msgpack.packb(tree, use_bin_type=True)


def test_this_build_writes_2_1() -> None:
    status = m.JobStatus(job_id=keys.new_job_id(), seq=1, state="received")
    assert (status.schema_version, status.schema_minor) == (m.SCHEMA_VERSION, m.SCHEMA_MINOR) == (2, 1)
    tree = _raw(status)
    assert tree["schema_version"] == 2 and tree["schema_minor"] == 1


def test_a_message_that_states_no_minor_is_minor_0_and_is_written_back_without_one(
    request_v2: m.JobRequest,
) -> None:
    tree = _raw(request_v2)
    del tree["schema_minor"]
    back = codec.decode(_pack(tree), expect=m.JobRequest)
    assert (back.schema_version, back.schema_minor) == (2, 0)
    assert "schema_minor" not in _raw(back)  # 2.0 bytes are what a 2.0 writer sends


def test_version_1_is_1_0_and_its_bytes_are_what_a_version_1_writer_sends(request_v2: m.JobRequest) -> None:
    old = request_v2.at_version(1)
    assert (old.schema_version, old.schema_minor) == (1, 0)
    tree = _raw(old)
    assert tree["schema_version"] == 1 and "schema_minor" not in tree
    assert codec.decode(codec.encode(old), expect=m.JobRequest) == old


def test_a_newer_minor_is_accepted_its_unknown_fields_ignored_and_each_logged_once(
    request_v2: m.JobRequest, tower: m.JobRequest, caplog: pytest.LogCaptureFixture
) -> None:
    tree = _raw(tower)
    tree["schema_minor"] = 7
    tag = uuid.uuid4().hex[:8]  # names no other test in this process has logged (each is logged once)
    tree[f"priority_{tag}"] = "high"  # a 2.7 field at the top
    tree["dmp"][f"stiffness_{tag}"] = 1.0  # ... inside a nested model
    tree["then"][1][f"approach_{tag}"] = {"speed": 0.1}  # ... inside a step of the task
    tree["task"][f"budget_{tag}"] = 30
    with caplog.at_level(logging.WARNING, logger="common.codec"):
        got = codec.decode(_pack(tree), expect=m.JobRequest)
        again = codec.decode(_pack(tree), expect=m.JobRequest)
    assert got == again
    assert got.schema_minor == 7 and got.then == tower.then and got.dmp == tower.dmp
    logged = [r.getMessage() for r in caplog.records if "ignored field" in r.getMessage()]
    fields = {
        f"JobRequest.priority_{tag}",
        f"JobRequest.dmp.stiffness_{tag}",
        f"JobRequest.then.approach_{tag}",
        f"JobRequest.task.budget_{tag}",
    }
    assert len(logged) == len(fields), logged  # once each, not once per message
    assert all(any(f in line for line in logged) for f in fields), logged
    assert all("2.7" in line for line in logged)


def test_a_newer_minor_still_meets_every_rule_of_the_fields_this_build_knows(
    request_v2: m.JobRequest,
) -> None:
    tree = _raw(request_v2)
    tree["schema_minor"] = 3
    tree["extra"] = 1
    tree["dmp"]["duration"] = -1.0
    with pytest.raises(codec.WireError) as info:
        codec.decode(_pack(tree))
    assert info.value.reason is codec.Reason.INVALID and info.value.field == "dmp.duration"


def test_an_unknown_field_in_a_minor_this_build_knows_is_refused(request_v2: m.JobRequest) -> None:
    for minor in (0, 1):
        tree = _raw(request_v2) | {"schema_minor": minor, "priority": "high"}
        with pytest.raises(codec.WireError) as info:
            codec.decode(_pack(tree))
        assert info.value.reason is codec.Reason.INVALID and "priority" in info.value.message


@pytest.mark.parametrize("major", [3, 0, 17])
def test_a_major_this_build_does_not_read_is_refused_with_the_reason(
    request_v2: m.JobRequest, major: int
) -> None:
    tree = _raw(request_v2) | {"schema_version": major, "schema_minor": 0}
    with pytest.raises(codec.WireError) as info:
        codec.decode(_pack(tree))
    assert info.value.reason is codec.Reason.SCHEMA_VERSION and info.value.field == "schema_version"
    assert f"schema_version {major}" in info.value.message and "1, 2" in info.value.message


@pytest.mark.parametrize("minor", [-1, 1.0, "1", True, 2**40])
def test_a_minor_that_is_not_a_small_non_negative_integer_is_refused(
    request_v2: m.JobRequest, minor: object
) -> None:
    tree = _raw(request_v2) | {"schema_minor": minor}
    with pytest.raises(codec.WireError) as info:
        codec.decode(_pack(tree))
    assert info.value.reason is codec.Reason.SCHEMA_VERSION and info.value.field == "schema_minor"


def test_a_newer_minor_of_version_1_is_still_a_single_grasp(
    request_v2: m.JobRequest, tower: m.JobRequest
) -> None:
    tree = _raw(request_v2.at_version(1)) | {"schema_minor": 2, "colour": "red"}
    got = codec.decode(_pack(tree), expect=m.JobRequest)
    assert (got.schema_version, got.schema_minor) == (1, 2) and got.then == ()
    tower_tree = _raw(tower) | {"schema_version": 1, "schema_minor": 2}
    with pytest.raises(codec.WireError) as info:  # a field version 2 added is known, so it is not ignored
        codec.decode(_pack(tower_tree))
    assert "schema version 1 carries a single grasp" in info.value.message


def test_map_keys_sent_as_msgpack_bin_are_named_not_mistaken_for_a_missing_version(
    request_v2: m.JobRequest,
) -> None:
    tree = _raw(request_v2)
    as_bin = {k.encode(): v for k, v in tree.items()}
    with pytest.raises(codec.WireError) as info:
        codec.decode(_pack(as_bin))
    assert info.value.reason is codec.Reason.MALFORMED and "msgpack bin" in info.value.message
    tree["dmp"] = {(k.encode() if k == "goal" else k): v for k, v in tree["dmp"].items()}
    with pytest.raises(codec.WireError) as nested:
        codec.decode(_pack(tree))
    assert nested.value.reason is codec.Reason.MALFORMED and "goal" in nested.value.message
    assert nested.value.field == "dmp"


def test_a_type_sent_as_bin_says_so(request_v2: m.JobRequest) -> None:
    tree = _raw(request_v2) | {"type": b"JobRequest"}
    with pytest.raises(codec.WireError) as info:
        codec.decode(_pack(tree))
    assert info.value.reason is codec.Reason.UNKNOWN_TYPE and "bin" in info.value.message


def test_the_decoded_demo_amplitude_is_what_fit_set(request_v2: m.JobRequest) -> None:
    dmp = request_v2.dmp
    assert np.allclose(dmp.demo_amplitude, dmp.goal - dmp.start)
