"""The input station's downlink handling, on a daemon that is not started (no sessions needed)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from common import codec, keys
from common.messages import Heartbeat, JobResult, JobStatus
from common.transport import Received
from input_station.config import InputConfig
from input_station.daemon import InputDaemon


def _sample(key: str, message: object) -> Received:
    data = codec.encode(message)  # type: ignore[arg-type]
    return Received(key, data, len(data))


def test_a_payload_cannot_redirect_itself_to_another_jobs_key(tmp_path: Path) -> None:
    daemon = InputDaemon(InputConfig(store=tmp_path / "input.sqlite"))
    try:
        mine, other = keys.new_job_id(), keys.new_job_id()
        daemon.store.add(mine, b"request", {"object_kind": "box"}, 0.0)
        forged = JobStatus(job_id=mine, seq=7, state="failed", error="not from the avatar")
        daemon._handle(_sample(keys.job_status(other), forged))
        job = daemon.store.get(mine)
        assert job is not None and job.status is None, "a status on another job's key changed this job"
        assert daemon.counters["bad_downlink"] == 1
        daemon._handle(
            _sample(keys.heartbeat_down("avatar"), Heartbeat(sender="mars", seq=1, expected_delay=0.0))
        )
        assert daemon.counters["bad_downlink"] == 2 and daemon.peer.last_heard is None
        genuine = JobStatus(job_id=mine, seq=3, state="planning")
        daemon._handle(_sample(keys.job_status(mine), genuine))
        job = daemon.store.get(mine)
        assert job is not None and job.status is not None and job.status["state"] == "planning"
    finally:
        daemon.store.close()


def test_the_store_keeps_the_highest_status_sequence_number(tmp_path: Path) -> None:
    """Statuses are whole snapshots (docs/architecture.md#delivery-over-a-lossy-link): a reordered or
    duplicated older one must not replace a
    newer one, neither in the job's status nor in its timeline of views; a newer one always does."""
    from input_station.store import InputStore

    store = InputStore(tmp_path / "input.sqlite")
    try:
        store.add("a", b"request", {}, 0.0)
        assert store.offer_status("a", 5, {"state": "learning", "seq": 5})
        assert not store.offer_status("a", 3, {"state": "planning", "seq": 3})  # reordered: older
        assert not store.offer_status("a", 5, {"state": "learning", "seq": 5})  # duplicated
        job = store.get("a")
        assert job is not None and job.status_seq == 5 and job.status == {"state": "learning", "seq": 5}
        assert store.offer_status("a", 6, {"state": "deploying", "seq": 6})
        job = store.get("a")
        assert job is not None and job.status_seq == 6 and job.state == "deploying"
        assert [v["seq"] for v in store.views("a")] == [5, 6]
        assert not store.offer_status("unknown", 9, {"state": "learning"})
    finally:
        store.close()


def test_the_daemon_counts_stale_statuses_and_keeps_the_newest(tmp_path: Path) -> None:
    """The same through the daemon's downlink handler: an older status arriving late is counted stale."""
    daemon = InputDaemon(InputConfig(store=tmp_path / "input.sqlite"))
    try:
        job_id = keys.new_job_id()
        daemon.store.add(job_id, b"request", {"object_kind": "box"}, 0.0)
        for seq, state in ((4, "learning"), (2, "planning"), (4, "learning")):
            daemon._handle(_sample(keys.job_status(job_id), JobStatus(job_id=job_id, seq=seq, state=state)))
        job = daemon.store.get(job_id)
        assert job is not None and job.status_seq == 4 and job.state == "learning"
        assert daemon.counters["statuses"] == 1 and daemon.counters["stale_statuses"] == 2
    finally:
        daemon.store.close()


@pytest.mark.parametrize("order", ["status first", "result first"])
def test_a_tasks_final_view_names_its_last_step_whichever_of_status_and_result_arrives_first(
    tmp_path: Path, order: str
) -> None:
    """The final status and the result both carry the job's final seq and the first one in is kept: the
    view must say the same (the attempt, its story, the step of the task, that step ended as the job did)
    either way. It lost the step when the result came first."""
    daemon = InputDaemon(InputConfig(store=tmp_path / "input.sqlite"))
    try:
        job_id = keys.new_job_id()
        daemon.store.add(job_id, b"request", {"object_kind": "cube"}, 0.0)
        steps = {"step": 4, "steps": 4, "step_kind": "place", "step_object": "cube3"}
        common = {"job_id": job_id, "attempt": 1, **steps}
        before = JobStatus(seq=8, state="deploying", step_status="deploying", **common)
        final = JobStatus(seq=9, state="succeeded", step_status="succeeded", **common)
        result = JobResult(job_id=job_id, seq=9, state="succeeded", success=True)
        daemon._handle(_sample(keys.job_status(job_id), before))
        last = [(keys.job_status(job_id), final), (keys.job_result(job_id), result)]
        for key, message in last if order == "status first" else last[::-1]:
            daemon._handle(_sample(key, message))
        job = daemon.store.get(job_id)
        assert job is not None and job.status is not None and job.status_seq == 9
        assert {k: job.status.get(k) for k in steps} == steps
        assert job.status["step_status"] == "succeeded" and job.status["state"] == "succeeded"
        assert job.status["attempt"] == 1
    finally:
        daemon.store.close()


def test_a_peer_that_states_a_longer_delay_is_given_that_much_longer_before_it_counts_as_gone(
    tmp_path: Path,
) -> None:
    """``Heartbeat.expected_delay`` sets how often the peer beats: a station whose own configured delay is
    short times the peer's liveness from the peer's longer one (and never below its own)."""
    from common.custody import liveness_timeout

    daemon = InputDaemon(InputConfig(store=tmp_path / "input.sqlite", expected_delay=0.05))
    try:
        assert daemon.peer.timeout == liveness_timeout(0.05)
        beat = Heartbeat(sender="avatar", seq=1, expected_delay=40.0)
        daemon._handle(_sample(keys.heartbeat_down("avatar"), beat))
        assert daemon.peer.timeout == liveness_timeout(40.0)
        assert daemon.peer.reachable(
            daemon.clock() + liveness_timeout(0.05) + 1.0
        )  # a 40 s peer beats every 20 s
        daemon._handle(
            _sample(keys.heartbeat_down("avatar"), Heartbeat(sender="avatar", seq=2, expected_delay=0.0))
        )
        assert daemon.peer.timeout == liveness_timeout(0.05)
    finally:
        daemon.store.close()


def test_what_the_station_drops_is_logged_with_its_reason(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    daemon = InputDaemon(InputConfig(store=tmp_path / "input.sqlite"))
    try:
        stranger = keys.new_job_id()
        with caplog.at_level(logging.DEBUG, logger="input_station.daemon"):
            daemon._handle(Received(keys.job_ack(stranger), b"\x92\x01\x02", 3))  # an ack that is a list
            daemon._handle(Received(f"mmt/down/acks/{stranger.upper()}", b"", 0))  # a non-canonical id
            daemon._handle(Received(keys.heartbeat_down("avatar"), b"\xc1", 1))  # a malformed heartbeat
            daemon._handle(
                _sample(keys.job_result(stranger), JobResult(job_id=stranger, seq=1, state="failed"))
            )
        text = caplog.text
        assert text.count("bad downlink sample") == 3, text
        assert "not_a_message" in text and "bad_key" in text and "malformed" in text
        assert f"ignored a JobResult for job {stranger}" in text
        assert daemon.counters["bad_downlink"] == 3
    finally:
        daemon.store.close()
