"""Key expressions: builders, parser, validation, and the wildcard matcher against Zenoh's own."""

from __future__ import annotations

import pytest
import zenoh

from common import keys

JOB = "0b6c1f9e-3c52-4c1e-9a57-6a7c2a9d5e10"


def test_builders_give_the_documented_layout() -> None:
    assert keys.job_request(JOB) == f"mmt/up/jobs/{JOB}"
    assert keys.job_cancel(JOB) == f"mmt/up/cancel/{JOB}"
    assert keys.result_ack(JOB) == f"mmt/up/acks/{JOB}"
    assert keys.job_ack(JOB) == f"mmt/down/acks/{JOB}"
    assert keys.job_status(JOB) == f"mmt/down/jobs/{JOB}/status"
    assert keys.job_result(JOB) == f"mmt/down/jobs/{JOB}/result"
    assert keys.world() == "mmt/down/world"
    assert keys.heartbeat_up() == "mmt/up/heartbeat/input"
    assert keys.heartbeat_down() == "mmt/down/heartbeat/avatar"
    assert keys.local("input", "device", "pose") == keys.DEVICE_POSE


@pytest.mark.parametrize(
    ("key", "kind"),
    [
        (f"mmt/up/jobs/{JOB}", keys.Kind.JOB_REQUEST),
        (f"mmt/up/cancel/{JOB}", keys.Kind.JOB_CANCEL),
        (f"mmt/up/acks/{JOB}", keys.Kind.RESULT_ACK),
        ("mmt/up/heartbeat/input", keys.Kind.HEARTBEAT_UP),
        (f"mmt/down/acks/{JOB}", keys.Kind.JOB_ACK),
        (f"mmt/down/jobs/{JOB}/status", keys.Kind.JOB_STATUS),
        (f"mmt/down/jobs/{JOB}/result", keys.Kind.JOB_RESULT),
        ("mmt/down/world", keys.Kind.WORLD),
        ("mmt/down/heartbeat/avatar", keys.Kind.HEARTBEAT_DOWN),
    ],
)
def test_parse_inverts_the_builders(key: str, kind: keys.Kind) -> None:
    parsed = keys.parse(key)
    assert parsed.kind is kind
    assert parsed.kind.uplink == key.startswith("mmt/up/")
    assert parsed.kind.message_type in {
        "JobRequest", "JobCancel", "ResultAck", "Heartbeat", "JobAck", "JobStatus", "JobResult", "WorldState"
    }  # fmt: skip
    if "jobs/" in key or "acks/" in key or "cancel/" in key:
        assert parsed.job_id == JOB


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "mmt/up/jobs/not-a-uuid",
        f"mmt/up/jobs/{JOB.upper()}",  # not canonical
        f"mmt/up/jobs/{JOB}/",  # trailing slash
        f"/mmt/up/jobs/{JOB}",
        f"mmt//up/jobs/{JOB}",
        f"mmt/up/jobs/{JOB}/extra",
        "mmt/up/@/x",
        "mmt/up/jobs/*",  # wildcard is not a concrete key
        "mmt/sideways/world",
        "mmt/input/device/pose",  # a local key is not a link key
        "mmt/down/heartbeat/Avatar!",
    ],
)
def test_parse_refuses_what_is_not_ours(bad: str) -> None:
    with pytest.raises(keys.BadKey):
        keys.parse(bad)


def test_builders_validate_ids_and_sites() -> None:
    with pytest.raises(keys.BadKey):
        keys.job_status("../../etc")
    with pytest.raises(keys.BadKey):
        keys.job_request(JOB + "x")
    with pytest.raises(keys.BadKey):
        keys.heartbeat_up("in put")
    with pytest.raises(keys.BadKey):
        keys.local("avatar", "farm/*")
    assert keys.validate_job_id(keys.new_job_id())


def test_link_direction_helpers() -> None:
    assert keys.is_uplink(keys.job_request(JOB)) and not keys.is_downlink(keys.job_request(JOB))
    assert keys.is_downlink(keys.world()) and not keys.is_uplink(keys.world())
    assert not keys.is_uplink("mmt/upstairs/x") and not keys.is_uplink(keys.DEVICE_POSE)


@pytest.mark.parametrize(
    ("pattern", "key"),
    [
        ("mmt/up/**", f"mmt/up/jobs/{JOB}"),
        ("mmt/up/**", "mmt/up"),
        ("mmt/down/jobs/*/status", f"mmt/down/jobs/{JOB}/status"),
        ("mmt/down/jobs/*/status", f"mmt/down/jobs/{JOB}/result"),
        ("mmt/**/status", f"mmt/down/jobs/{JOB}/status"),
        ("mmt/*", "mmt/down/world"),
        ("**", "mmt/down/world"),
        ("mmt/down/world", "mmt/down/world"),
        ("mmt/down/world", "mmt/down/worlds"),
        ("mmt/**/world/**", "mmt/down/world"),
    ],
)
def test_key_matches_agrees_with_zenoh(pattern: str, key: str) -> None:
    assert keys.key_matches(pattern, key) == zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key))


def test_subscription_patterns_cover_their_keys() -> None:
    assert keys.key_matches(keys.JOB_REQUESTS, keys.job_request(JOB))
    assert keys.key_matches(keys.JOB_STATUSES, keys.job_status(JOB))
    assert keys.key_matches(keys.JOB_RESULTS, keys.job_result(JOB))
    assert keys.key_matches(keys.job_down_all(JOB), keys.job_result(JOB))
    assert keys.key_matches(keys.UP_ALL, keys.heartbeat_up())
    assert not keys.key_matches(keys.UP_ALL, keys.heartbeat_down())
    for pattern in (keys.JOB_REQUESTS, keys.JOBS_DOWN, keys.UP_ALL, keys.DOWN_ALL, keys.NETEM_STATS):
        keys.check_key(pattern, wildcards=True)
        zenoh.KeyExpr(pattern)  # Zenoh accepts it as canonical
