"""Faults injected for real into the link and the avatar's store: a lossy, reordering link with an
outage, the relay killed with messages in flight, and an avatar that must store every change before it
publishes it. Apart from tests/test_reliability.py (the crashes of a learning stack), so the two long
files run side by side under the suite's two workers."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import time
import urllib.error
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from common import codec, keys
from common.messages import JobRequest, JobResult, JobStatus, TaskSettings
from common.scripted_operator import scripted_demo
from common.transport import Transport
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, wait_matching
from input_station.demo_files import encode_job
from input_station.scenario import RunOptions, Stack, http_json, wait_until
from tests.test_reliability import LEARNING_TASK, ROBUST, metric_values, scenario_file


# ---------------------------------------------------------------------------------------------- lossy link
def test_exactly_once_over_a_lossy_reordering_link_with_an_outage(tmp_path: Path) -> None:
    scenario = scenario_file(
        tmp_path,
        "bad300",
        'expected_delay = 0.33\n\n[link]\ndelay = 0.300\njitter = 0.030\njitter_distribution = "uniform"\n'
        'duplicate = 0.05\nloss = { model = "gilbert_elliott", rate = 0.2, mean_burst = 4 }\n'
        "reorder = { probability = 0.05, extra_delay = 0.3 }\n"
        "outages = [{ start = 14.0, duration = 10.0 }]\n",
    )
    n = 50
    with Stack(RunOptions(scenario, workers=0, quiet=True, seed=1)) as stack:
        submitted = [stack.submit("box", seed=i)["job_id"] for i in range(n)]

        def all_results() -> bool:
            jobs = http_json("GET", f"{stack.input_url}/jobs")
            return sum(j["result"] is not None for j in jobs) == n

        wait_until(all_results, 400, "50 results at the input station", stack.daemons, poll=1.0)
        avatar_jobs = http_json("GET", f"{stack.avatar_url}/jobs")
        input_jobs = http_json("GET", f"{stack.input_url}/jobs")
        avatar_health = http_json("GET", f"{stack.avatar_url}/health")
        input_health = http_json("GET", f"{stack.input_url}/health")
        metrics = metric_values(stack.avatar_url)
    stats = json.loads(stack.stats_file.read_text()) if stack.stats_file else {}
    stack.cleanup()
    ids = [j["job_id"] for j in avatar_jobs]
    results = [j["result"]["state"] for j in input_jobs if j["result"] is not None]
    up, down = stats["up"], stats["down"]
    print(
        f"\nsubmitted {n}, jobs at the avatar {len(ids)} ({len(set(ids))} distinct), results at the input "
        f"{len(results)}; uplink dropped {up['dropped']} duplicated {up['duplicated']} reordered "
        f"{up['reordered']}, downlink dropped {down['dropped']} duplicated {down['duplicated']}; "
        f"re-sent requests {input_health['counters']['resent']}, duplicate requests at the avatar "
        f"{avatar_health['link']['counters']['duplicates']}, results re-sent "
        f"{avatar_health['link']['counters']['results_resent']}, duplicate results at the input "
        f"{input_health['counters']['duplicate_results']}"
    )
    assert sorted(ids) == sorted(submitted) and len(set(ids)) == n  # each known once, ...
    # ... accepted once, run once and deployed once (the table above is keyed by job id, so it cannot
    # show a job run twice; these counters can), however many copies the link delivered.
    assert avatar_health["link"]["counters"]["accepted"] == n
    assert avatar_health["link"]["counters"]["duplicates"] > 0, "the link did duplicate requests"
    assert metrics["mmt_avatar_jobs_run_total"] == n and metrics["mmt_avatar_deployments_total"] == n
    assert all(len(j["summary"]["attempts"]) == 1 for j in avatar_jobs)
    assert len(results) == n and set(results) == {"succeeded"}
    assert all(j["state"] == "succeeded" for j in avatar_jobs)
    # The link really was bad, and the custody protocol really worked for it.
    assert up["dropped"] > 0 and down["dropped"] > 0 and up["duplicated"] + down["duplicated"] > 0
    assert up["dropped_by"].get("outage", 0) + down["dropped_by"].get("outage", 0) > 0
    assert input_health["counters"]["resent"] > 0


# ---------------------------------------------------------------------------------------------- crashes
def test_relay_killed_with_messages_in_flight_the_stations_retransmission_covers_them(tmp_path: Path) -> None:
    """The link holds every message for 1 s; the relay is SIGKILLed twice within that second: right after
    the request was sent, and the moment the avatar publishes the result (heard on the avatar's own
    domain, not through the relay). Both premises are checked, not assumed."""
    scenario = scenario_file(tmp_path, "slow1s", "expected_delay = 1.0\n\n[link]\ndelay = 1.0\n")
    with Stack(RunOptions(scenario, workers=0, quiet=True)) as stack:
        assert stack.daemons is not None and stack.layout is not None
        watch = Transport(ZenohSettings(mode="client", connect=[stack.layout.avatar_endpoint]))
        try:
            watch.subscribe(keys.JOB_RESULTS)
            # 1. The request is sent (and so in the relay's hands, or on its way there) when the relay dies.
            job_id = stack.submit("box")["job_id"]
            stack.daemons.kill("netem")
            with pytest.raises(urllib.error.HTTPError):  # premise: it had not crossed yet
                stack.avatar_job(job_id)
            stack.daemons.start("netem")
            # 2. Kill it again the moment the final result is published, before the link delivers it.
            deadline = time.monotonic() + 120
            while True:
                item = watch.inbox.get(timeout=max(deadline - time.monotonic(), 0.1))
                assert item is not None and time.monotonic() < deadline, "no result from the avatar"
                if item.key == keys.job_result(job_id):
                    break
            stack.daemons.kill("netem")
        finally:
            watch.close()
        assert stack.input_job(job_id)["result"] is None, "premise: the result was still in flight"
        stack.daemons.start("netem")
        view = stack.follow(job_id, timeout=120)
        health = http_json("GET", f"{stack.input_url}/health")
        avatar = http_json("GET", f"{stack.avatar_url}/health")
    stack.cleanup()
    assert view["result"]["state"] == "succeeded"
    assert view["sends"] >= 2, "the input station re-sent the request the dead relay lost"
    assert avatar["link"]["counters"]["results_resent"] >= 1, "the avatar re-sent the lost result"
    assert health["counters"]["results"] == 1  # delivered once to the operator's view


# ---------------------------------------------------------------------------------------------- persistence
class StoreCheckingAvatar(AvatarDaemon):
    """The real avatar daemon, which before each downlink message about a job checks that its store
    already holds what the message tells: the job (an ack), its snapshot at that sequence number and state
    (a status or a result). Read through a connection of its own, so only committed rows count."""

    def __init__(self, config: AvatarConfig) -> None:
        super().__init__(config)
        self.checked: Counter[str] = Counter()
        self.result_published: set[str] = set()  # jobs whose result went out
        self.violations: list[str] = []

    def _publish(self, key: str, message: Any) -> bool:
        job_id = getattr(message, "job_id", None)
        if job_id is not None:  # heartbeats and world states are not about a job
            self._check(type(message).__name__, job_id, message)
        return super()._publish(key, message)

    def _check(self, kind: str, job_id: str, message: Any) -> None:
        with contextlib.closing(sqlite3.connect(self.config.store, timeout=30)) as db:
            job = db.execute("SELECT seq, state FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
            event = None
            if isinstance(message, JobStatus | JobResult):
                event = db.execute(
                    "SELECT state FROM events WHERE job_id = ? AND seq = ?", (job_id, message.seq)
                ).fetchone()
        with self._lock:
            self.checked[kind] += 1
            if isinstance(message, JobResult):
                self.result_published.add(job_id)
            if job is None:
                self.violations.append(f"{kind} for job {job_id} published before the job was stored")
            elif isinstance(message, JobStatus | JobResult) and (event is None or event[0] != message.state):
                self.violations.append(f"{kind} seq {message.seq} ({message.state}) published before stored")


def test_the_avatar_stores_every_change_before_it_publishes_it(tmp_path: Path) -> None:
    """A learning job (several updates, then its result), a duplicate of it and a request it rejects, sent
    over a real Zenoh session to a running avatar daemon: every ack, status and result it publishes was
    in its SQLite file first (docs/architecture.md#report-back: what the operator sees is always something the
    store
    holds)."""
    endpoint = free_loopback_endpoint()
    config = AvatarConfig.model_validate(
        {
            "store": tmp_path / "avatar.sqlite",
            "zenoh": {"listen": [endpoint]},
            "http": {"port": 0},
            "farm": {"workers": 0},
            "world": {
                "shift": [0.10, 0.05],
                "perception_error": 0.04,
                "perception_seed": 2,
                "uncertainty": 0.04,
            },
            **ROBUST,
        }
    )
    task = TaskSettings(exploration_goal=0.01, max_updates=40, max_attempts=3, seed=2)
    good = encode_job(scripted_demo("box"), "box", LEARNING_TASK["object_pose"], task=task)
    bad = JobRequest.model_construct(**{**dict(good), "schema_version": 99, "job_id": keys.new_job_id()})
    with StoreCheckingAvatar(config) as avatar:
        probe = Transport(ZenohSettings(mode="client", connect=[endpoint]))
        try:
            for request in (good, good, bad):
                pub = probe.publisher(keys.job_request(request.job_id))
                assert wait_matching(pub, 10.0), "the avatar's request subscriber is not visible"
                pub.put(codec.encode(request))
            both = {good.job_id, bad.job_id}
            wait_until(lambda: both <= avatar.result_published, 300, "both results", poll=0.1)
        finally:
            probe.close()
        with avatar._lock:
            checked, violations = dict(avatar.checked), list(avatar.violations)
        job = avatar.store.get(good.job_id)
    assert violations == [], violations
    assert job is not None and job.state == "succeeded", job
    updates = job.summary.updates
    assert updates >= 2, "the job learned: statuses of several updates were checked"
    assert checked["JobAck"] >= 3 and checked["JobStatus"] >= 3 + updates, checked
