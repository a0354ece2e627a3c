"""The input station's downlink handling, on a daemon that is not started (no sessions needed)."""

from __future__ import annotations

from pathlib import Path

from common import codec, keys
from common.messages import Heartbeat, JobStatus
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
