"""What the avatar puts on the downlink (docs/wire.md): a result carries the DMP its last deployment
executed, a rejection its machine-readable reason in the status and the result, and what the avatar drops
from the uplink is logged with its reason. An avatar daemon that is not started (no link), with its real
pipeline and robot driver child, publishing on a real Zenoh session that a probe session hears; samples go
through its intake as they would from Zenoh."""

from __future__ import annotations

import logging
import queue
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest

from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from common import codec, keys
from common.dmp import Dmp
from common.messages import (
    REJECT_REASONS,
    DmpSpec,
    JobAck,
    JobCancel,
    JobRequest,
    JobResult,
    JobStatus,
    ResultAck,
    WireMessage,
)
from common.scripted_operator import scripted_demo
from common.transport import Received, Transport
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, wait_matching
from input_station.demo_files import encode_job


@pytest.fixture(scope="module")
def avatar(tmp_path_factory: pytest.TempPathFactory) -> Iterator[AvatarDaemon]:
    folder = tmp_path_factory.mktemp("avatar")
    config = AvatarConfig.model_validate({"store": folder / "avatar.sqlite", "farm": {"workers": 0}})
    daemon = AvatarDaemon(config)  # not started: no intake thread, no HTTP server, no timers ...
    daemon.pipeline = daemon.new_pipeline().start()
    daemon._open_robot()  # ... but its robot driver child, which executes the job
    endpoint = free_loopback_endpoint()
    daemon.transport = Transport(ZenohSettings(listen=[endpoint]))  # ... and a session it publishes on
    try:
        yield daemon
    finally:
        daemon.transport.close()
        daemon.pipeline.close()
        daemon.robot.close()
        if daemon.robot_child is not None:
            daemon.robot_child.stop()
        daemon.store.close()
        daemon.store_lock.release()


@pytest.fixture()
def downlink(avatar: AvatarDaemon) -> Iterator[Transport]:
    """A session that hears everything the avatar publishes."""
    assert avatar.transport is not None
    endpoint = avatar.transport.settings.listen[0]
    probe = Transport(ZenohSettings(mode="client", connect=[endpoint]))
    probe.subscribe(keys.DOWN_ALL)
    pub = avatar.transport.publisher(keys.job_ack(keys.new_job_id()))
    assert wait_matching(pub, 10.0), "the probe's subscription is not visible to the avatar's session"
    try:
        yield probe
    finally:
        probe.close()


def _heard(probe: Transport, job_id: str, wait: float = 5.0) -> list[WireMessage]:
    """What the probe heard about ``job_id`` within ``wait`` seconds of silence."""
    out: list[WireMessage] = []
    while True:
        try:
            item = probe.inbox.get(timeout=wait)
        except queue.Empty:
            return out
        if item is None:
            return out
        message = codec.decode(item.payload)
        if getattr(message, "job_id", None) == job_id:
            out.append(message)
            wait = 1.0


def _feed(daemon: AvatarDaemon, key: str, payload: bytes) -> None:
    daemon._handle(Received(key, payload, len(payload)))


def test_a_result_carries_the_dmp_its_last_deployment_executed(avatar: AvatarDaemon) -> None:
    request = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])
    _feed(avatar, keys.job_request(request.job_id), codec.encode(request))
    assert avatar.pipeline is not None
    avatar.pipeline.run(request.job_id)
    rec = avatar.store.get(request.job_id)
    assert rec is not None and rec.state.final and rec.summary.attempts
    last = [a.attempt for a in rec.summary.attempts if a.deployment is not None][-1]
    policy = Dmp.from_arrays(avatar.store.artifact(request.job_id, f"policy-{last}"))  # type: ignore[arg-type]
    result = avatar._result(rec)
    assert result.dmp is not None and result.dmp == DmpSpec.from_dmp(policy)
    assert result.dmp.n_basis == request.dmp.n_basis
    # ... and it crosses the wire whole
    back = codec.decode(codec.encode(result))
    assert back == result and back.reason is None


def test_a_rejection_says_its_reason_code_in_the_status_and_the_result(
    avatar: AvatarDaemon, downlink: Transport
) -> None:
    request = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])
    tree = msgpack.unpackb(codec.encode(request), raw=False, ext_hook=lambda c, p: msgpack.ExtType(c, p))
    tree["object_pose"] = [5.0, 0.0, 0.035, 0.0, 0.0, 0.0]  # 5 m off the table
    bad = msgpack.packb(tree)
    _feed(avatar, keys.job_request(request.job_id), bad)
    rec = avatar.store.get(request.job_id)
    assert rec is not None and rec.state == "rejected" and rec.summary.reason == "bad_pose"
    heard = _heard(downlink, request.job_id)
    acks = [m for m in heard if isinstance(m, JobAck)]
    status = [m for m in heard if isinstance(m, JobStatus)]
    result = [m for m in heard if isinstance(m, JobResult)]
    assert len(acks) == 1 and not acks[0].duplicate, heard
    assert [s.reason for s in status] == ["bad_pose"] and status[0].state == "rejected"
    assert status[0].error is not None and status[0].error.startswith("bad_pose: object_pose")
    assert [r.reason for r in result] == ["bad_pose"] and result[0].dmp is None
    assert result[0].reason in REJECT_REASONS
    # The same bad copy again (its ack was lost, say): answered as a duplicate, still rejected.
    _feed(avatar, keys.job_request(request.job_id), bad)
    again = _heard(downlink, request.job_id)
    assert any(isinstance(m, JobAck) and m.duplicate for m in again), again
    assert any(isinstance(m, JobStatus) and m.state == "rejected" and m.reason == "bad_pose" for m in again)
    # A corrected re-send under the same id stays rejected (the id is sticky).
    _feed(avatar, keys.job_request(request.job_id), codec.encode(request))
    sticky = _heard(downlink, request.job_id)
    assert any(isinstance(m, JobAck) and m.duplicate for m in sticky), sticky
    stored = avatar.store.get(request.job_id)
    assert stored is not None and stored.state == "rejected"


def test_a_job_from_a_newer_minor_is_taken_and_its_unknown_fields_ignored(
    avatar: AvatarDaemon, downlink: Transport
) -> None:
    """A pretend 2.9 station's request, with a field this avatar does not know: taken into custody (a
    first, not a duplicate, JobAck), the field dropped; then the job is cancelled over the link."""
    request = _any_request()
    tree = msgpack.unpackb(codec.encode(request), raw=False, ext_hook=lambda c, p: msgpack.ExtType(c, p))
    tree |= {"schema_minor": 9, "priority": "urgent"}
    _feed(avatar, keys.job_request(request.job_id), msgpack.packb(tree))
    heard = _heard(downlink, request.job_id)
    assert any(isinstance(m, JobAck) and not m.duplicate for m in heard), heard
    rec = avatar.store.get(request.job_id)
    assert rec is not None and rec.state == "received"
    _feed(
        avatar, keys.job_cancel(request.job_id), codec.encode(JobCancel(job_id=request.job_id, reason="test"))
    )
    rec = avatar.store.get(request.job_id)
    assert rec is not None and rec.state == "cancelled"
    final = _heard(downlink, request.job_id)
    assert any(isinstance(m, JobResult) and m.state == "cancelled" and m.reason is None for m in final), final


def test_what_the_avatar_drops_from_the_uplink_is_logged_with_its_reason(
    avatar: AvatarDaemon, caplog: pytest.LogCaptureFixture
) -> None:
    stranger = keys.new_job_id()
    with caplog.at_level(logging.INFO, logger="avatar_station.daemon"):
        _feed(avatar, keys.job_cancel(stranger), b"\xc1")
        _feed(avatar, keys.result_ack(stranger), msgpack.packb([1, 2]))
        _feed(avatar, keys.heartbeat_up("input"), msgpack.packb({"schema_version": 2, "type": "Heartbeat"}))
        _feed(avatar, f"mmt/up/jobs/{stranger.upper()}", codec.encode(_any_request()))
        _feed(avatar, keys.job_cancel(stranger), codec.encode(JobCancel(job_id=stranger)))
        _feed(avatar, keys.result_ack(stranger), codec.encode(ResultAck(job_id=stranger)))
    text = caplog.text
    assert text.count("refused an uplink sample") == 4, text
    for reason in ("malformed", "not_a_message", "invalid", "bad_key"):
        assert f": {reason}: " in text, reason
    assert "canonical UUID" in text
    assert (
        f"ignored a JobCancel for job {stranger}" in text
        and f"ignored a ResultAck for job {stranger}" in text
    )
    assert avatar.store.get(stranger) is None


def _any_request() -> JobRequest:
    return encode_job(scripted_demo("box"), "box", np.array([0.0, 0.0, 0.035, 0.0, 0.0, 0.0]))
