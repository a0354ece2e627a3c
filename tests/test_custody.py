"""The custody protocol's pure parts, on a fake clock."""

from __future__ import annotations

import pytest

from common.custody import (
    Backoff,
    Liveness,
    Outbox,
    first_retry_after,
    heartbeat_interval,
    liveness_timeout,
)


def test_backoff_starts_at_twice_the_round_trip_and_doubles_to_a_cap() -> None:
    b = Backoff.for_delay(1.3)
    assert b.first == first_retry_after(1.3) > 4 * 1.3
    waits = []
    now = 0.0
    for _ in range(10):
        b.sent(now)
        waits.append(b.next_at - now)
        now = b.next_at
    assert waits[1] == pytest.approx(2 * waits[0]) and waits[2] == pytest.approx(4 * waits[0])
    assert max(waits) == b.cap
    assert not b.due(now - 1e-9) and b.due(now)


def test_timeouts_scale_with_the_expected_delay() -> None:
    assert first_retry_after(0.001) == 0.5 + 0.004
    assert first_retry_after(1.3) > first_retry_after(0.1)
    assert heartbeat_interval(0.001) == 0.5 and heartbeat_interval(1.3) == 0.65
    assert liveness_timeout(1.3) > 1.3 + 3 * heartbeat_interval(1.3)


def test_outbox_resends_until_acknowledged() -> None:
    box: Outbox[str] = Outbox(expected_delay=0.1)
    box.add("a", "req-a", now=0.0)
    box.add("b", "req-b", now=0.0)
    assert box.due(0.1) == []
    first = box.next_due()
    assert sorted(k for k, _ in box.due(first)) == ["a", "b"]
    assert box.attempts("a") == 2
    assert box.acknowledge("a") and not box.acknowledge("a")
    assert [k for k, _ in box.due(1000.0)] == ["b"]
    assert "a" not in box and len(box) == 1


def test_liveness_from_heartbeats() -> None:
    live = Liveness(expected_delay=1.3)
    assert not live.reachable(0.0) and live.age(0.0) is None
    live.heard(now=10.0, seq=1, sent_at=8.7)
    assert live.reachable(10.0 + live.timeout)
    assert not live.reachable(10.0 + live.timeout + 0.01)
    assert live.peer_clock_offset == pytest.approx(-1.3)
    assert live.as_dict(11.0)["reachable"] is True
