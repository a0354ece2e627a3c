"""Faults injected for real into the running daemons: a lossy link, crashes of the avatar, the relay and a
farm worker, and the heartbeats that tell each station whether the other is there."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import time
import urllib.error
import urllib.request
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from common import codec, keys
from common.custody import liveness_timeout
from common.messages import JobRequest, JobResult, JobStatus, TaskSettings
from common.scripted_operator import scripted_demo
from common.transport import Transport
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, wait_matching
from input_station.demo_files import encode_job
from input_station.scenario import RunOptions, Stack, http_json, wait_until

# A job that needs learning: the box moved (10, 5) cm and perceived 4 cm off across the fingers, and an
# avatar that wants a robust plan (one that grasps in 75 % of its belief's draws; the decoded DMP alone
# grasps in about a third of them). It learns over several updates against the belief, and re-plans from
# the evidence of a failed attempt if it needs to: no part of it knows where the box truly is.
ROBUST = {"pipeline": {"check_success": 0.75}}
LEARNING = {"shift": (0.10, 0.05), "uncertainty": 0.04, "seed": 2, "avatar_extra": ROBUST}
LEARNING_TASK = {
    "exploration_goal": 0.01,
    "max_updates": 40,
    "max_attempts": 3,
    "object_pose": [0.0, 0.0, 0.035, 0.0, 0.0, 0.0],  # where the demo saw it, whatever the local model says
}


def _scenario(tmp_path: Path, name: str, body: str) -> str:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\ndescription = "{name}"\n' + body)
    return str(path)


def _events(stack: Stack, job_id: str) -> list[dict[str, Any]]:
    return http_json("GET", f"{stack.avatar_url}/jobs/{job_id}/events")


def _updates(stack: Stack, job_id: str) -> list[int]:
    return [e["data"]["update"] for e in _events(stack, job_id) if e["kind"] == "update"]


def _attempt_updates(stack: Stack, job_id: str) -> list[tuple[int, int]]:
    """Each update event as (attempt, update): a re-plan's learning counts its updates from 0 again."""
    return [
        (e["data"]["attempt"], e["data"]["update"]) for e in _events(stack, job_id) if e["kind"] == "update"
    ]


def metric_values(avatar_url: str) -> dict[str, float]:
    """The avatar's ``/metrics`` as ``{name or name{labels}: value}`` (Prometheus text format)."""
    with urllib.request.urlopen(f"{avatar_url}/metrics", timeout=10) as resp:
        text = resp.read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


# ---------------------------------------------------------------------------------------------- lossy link
def test_exactly_once_over_a_lossy_reordering_link_with_an_outage(tmp_path: Path) -> None:
    scenario = _scenario(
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
@pytest.fixture(scope="module")
def learning_stack() -> Iterator[Stack]:
    stack = Stack(RunOptions("lan", workers=2, quiet=True, **LEARNING))  # type: ignore[arg-type]
    with stack:
        yield stack
    stack.cleanup()


@pytest.fixture(scope="module")
def reference(learning_stack: Stack) -> dict[str, Any]:
    """The learning job run undisturbed: what every disturbed run must reproduce."""
    job_id = learning_stack.submit("box", seed=2, **LEARNING_TASK)["job_id"]
    view = learning_stack.follow(job_id, timeout=300)
    assert view["result"]["state"] == "succeeded"
    summary = learning_stack.avatar_job(job_id)["summary"]
    assert summary["updates"] >= 4, "the reference job must learn over several updates"
    return summary


def _same_learning(summary: dict[str, Any], reference: dict[str, Any]) -> None:
    assert summary["updates"] == reference["updates"]
    assert summary["rollouts"] == reference["rollouts"]
    assert summary["costs"] == reference["costs"]  # bit-identical, through JSON
    assert summary["final_cost"] == reference["final_cost"]
    assert summary["fingers"] == reference["fingers"]


# The module's learning stack boots here and its reference job runs first (180 s alone on an idle machine,
# with the robot child restarted after the avatar's kill): more than the suite's 300 s under two workers.
@pytest.mark.timeout(900)
def test_avatar_killed_mid_learning_resumes_from_its_checkpoint(
    learning_stack: Stack, reference: dict[str, Any]
) -> None:
    stack = learning_stack
    assert stack.daemons is not None
    job_id = stack.submit("box", seed=2, **LEARNING_TASK)["job_id"]
    queued = [stack.submit("cylinder", seed=s)["job_id"] for s in (5, 6)]
    wait_until(
        lambda: max(_updates(stack, job_id), default=0) >= 2, 300, "update 2", stack.daemons, poll=0.05
    )
    # While it learns, the API answers and shows the queue behind it, in arrival order.
    jobs = {j["job_id"]: j for j in http_json("GET", f"{stack.avatar_url}/jobs")}
    assert [jobs[j]["queue_position"] for j in (job_id, *queued)] == [0, 1, 2]
    health = http_json("GET", f"{stack.avatar_url}/health")
    assert health["running"] == job_id and health["queue"] == queued
    stack.daemons.kill("avatar")
    stack.daemons.start("avatar")
    stack.wait_up()
    view = stack.follow(job_id, timeout=300)
    assert view["result"]["state"] == "succeeded"
    _same_learning(stack.avatar_job(job_id)["summary"], reference)
    events = _events(stack, job_id)
    kinds = [e["kind"] for e in events]
    assert "resumed" in kinds, "the restarted avatar resumed from a checkpoint, not from scratch"
    updates = _attempt_updates(stack, job_id)
    assert updates == sorted(set(updates)), "no update was done twice"
    for other in queued:
        assert stack.follow(other, timeout=300)["result"] is not None, "a queued job was lost"


def test_a_farm_worker_killed_mid_job_is_replaced_and_the_job_is_unchanged(
    learning_stack: Stack, reference: dict[str, Any]
) -> None:
    stack = learning_stack
    job_id = stack.submit("box", seed=2, **LEARNING_TASK)["job_id"]
    wait_until(
        lambda: max(_updates(stack, job_id), default=0) >= 1, 300, "update 1", stack.daemons, poll=0.05
    )
    farm = http_json("GET", f"{stack.avatar_url}/health")["farm"]
    pids = [w["pid"] for w in farm["workers"] if w["pid"]]
    restarts_before = farm["restarts"]
    os.kill(pids[0], signal.SIGKILL)
    view = stack.follow(job_id, timeout=300)
    assert view["result"]["state"] == "succeeded"
    _same_learning(stack.avatar_job(job_id)["summary"], reference)
    farm = http_json("GET", f"{stack.avatar_url}/health")["farm"]
    assert farm["restarts"] > restarts_before and pids[0] not in [w["pid"] for w in farm["workers"]]


def test_relay_killed_with_messages_in_flight_the_stations_retransmission_covers_them(tmp_path: Path) -> None:
    """The link holds every message for 1 s; the relay is SIGKILLed twice within that second: right after
    the request was sent, and the moment the avatar publishes the result (heard on the avatar's own
    domain, not through the relay). Both premises are checked, not assumed."""
    scenario = _scenario(tmp_path, "slow1s", "expected_delay = 1.0\n\n[link]\ndelay = 1.0\n")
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


# ---------------------------------------------------------------------------------------------- liveness
def test_heartbeats_tell_each_station_whether_the_other_is_reachable(learning_stack: Stack) -> None:
    """Each station in turn is stopped: the other notices it is gone (within its liveness timeout, derived
    from the expected delay), and that it is back once restarted."""
    stack = learning_stack
    assert stack.daemons is not None
    for observer, url, gone in (("avatar", stack.avatar_url, "input"), ("input", stack.input_url, "avatar")):
        peer = http_json("GET", f"{url}/health")["peer"]
        assert peer["reachable"] is True, observer
        assert peer["timeout_s"] == pytest.approx(liveness_timeout(stack.delay))
        stack.daemons.stop(gone)
        wait_until(
            lambda url=url: not http_json("GET", f"{url}/health")["peer"]["reachable"],
            peer["timeout_s"] + 10,
            f"the {observer} station to notice the {gone} station is gone",
            poll=0.2,
        )
        stack.daemons.start(gone)
        stack.wait_up()
        assert http_json("GET", f"{url}/health")["peer"]["reachable"] is True, observer


# ---------------------------------------------------------------------------------------------- cancel
def _cancel(url: str, job_id: str, token: str) -> Any:
    return http_json("POST", f"{url}/jobs/{job_id}/cancel", {"reason": "changed my mind"}, token=token)


def _deployed(stack: Stack, job_id: str) -> bool:
    return any(e["state"] == "deploying" for e in _events(stack, job_id))


# Shape learning alone cannot move the grasp 4 cm sideways (the forcing fades with the phase): a job that
# keeps learning for all its 40 updates unless it is stopped.
ENDLESS_TASK = {**LEARNING_TASK, "goal_learning": False}


def test_a_valid_token_cancels_a_queued_job_and_learning_jobs_at_either_station(
    learning_stack: Stack,
) -> None:
    stack = learning_stack
    budget = ENDLESS_TASK["max_updates"]
    learning = stack.submit("box", seed=2, **ENDLESS_TASK)["job_id"]
    queued = stack.submit("box", seed=2, **ENDLESS_TASK)["job_id"]
    wait_until(
        lambda: max(_updates(stack, learning), default=0) >= 1, 300, "update 1", stack.daemons, poll=0.05
    )
    # A queued job, at the avatar: cancelled at once, and never run.
    assert _cancel(stack.avatar_url, queued, stack.token)["state"] == "cancelled"
    # The learning job, at the input station: the cancel crosses the link and stops it at its next update.
    assert _cancel(stack.input_url, learning, stack.token)["job_id"] == learning
    assert stack.follow(learning, timeout=120)["result"]["state"] == "cancelled"
    assert stack.avatar_job(learning)["summary"]["updates"] < budget, "it stopped learning"
    assert not _deployed(stack, learning)
    assert stack.follow(queued, timeout=60)["result"]["state"] == "cancelled"
    assert _updates(stack, queued) == [] and not _deployed(stack, queued)
    # Another learning job, cancelled at the avatar.
    third = stack.submit("box", seed=2, **ENDLESS_TASK)["job_id"]
    wait_until(lambda: max(_updates(stack, third), default=0) >= 1, 300, "update 1", stack.daemons, poll=0.05)
    _cancel(stack.avatar_url, third, stack.token)
    assert stack.follow(third, timeout=120)["result"]["state"] == "cancelled"
    assert stack.avatar_job(third)["summary"]["updates"] < budget and not _deployed(stack, third)
    # A finished job stays as it was; the daemons go on.
    assert _cancel(stack.avatar_url, third, stack.token)["state"] == "cancelled"
    health = http_json("GET", f"{stack.avatar_url}/health")
    assert health["status"] == "ok" and health["running"] is None and health["queue"] == []


# ---------------------------------------------------------------------------------------------- custody
def test_the_input_station_killed_with_jobs_in_custody_sends_them_after_its_restart(
    learning_stack: Stack,
) -> None:
    """The avatar is down, so nothing acknowledges the two jobs: the input station holds them in custody
    when it is SIGKILLed. Restarted, it still has them, sends them, and each becomes one job with a result."""
    stack = learning_stack
    assert stack.daemons is not None
    stack.daemons.stop("avatar")
    quick = {"max_updates": 0, "max_attempts": 1}
    jobs = [stack.submit("cylinder", seed=s, **quick)["job_id"] for s in (7, 8)]
    assert all(stack.input_job(j)["acknowledged_at"] is None for j in jobs), "premise: still in custody"
    stack.daemons.kill("input")
    stack.daemons.start("avatar")
    wait_until(
        lambda: http_json("GET", f"{stack.avatar_url}/health", timeout=2), 120, "the avatar's HTTP endpoint"
    )  # not checking the daemons: the input station is down on purpose
    stack.daemons.start("input")
    stack.wait_up()
    views = [stack.follow(j, timeout=120) for j in jobs]
    assert all(v["result"] is not None and v["sends"] >= 2 for v in views), views  # re-sent after restart
    at_avatar = [j["job_id"] for j in http_json("GET", f"{stack.avatar_url}/jobs")]
    assert all(at_avatar.count(j) == 1 for j in jobs)
    assert all(stack.avatar_job(j)["state"] == v["result"]["state"] for j, v in zip(jobs, views, strict=True))


# ---------------------------------------------------------------------------------------------- learners
def test_the_other_learners_run_the_mujoco_grasp_through_the_daemons(
    learning_stack: Stack, reference: dict[str, Any]
) -> None:
    """PI²'s learning job (``reference``) with each other learner the input station can ask for, on the
    farm's MuJoCo grasp. Every one runs its own update rule (its first update's cost is not PI²'s), moves
    the policy, and reports each update and its result over the link; the job ends with a deployed grasp
    or with the reason it has none (eNAC, which does not learn the goal, gets 4 updates to keep the suite
    short)."""
    stack = learning_stack
    summaries = {}
    for learner, budget in (("pibb", 12), ("power", 12), ("enac", 4)):
        job_id = stack.submit("box", seed=2, learner=learner, **{**LEARNING_TASK, "max_updates": budget})[
            "job_id"
        ]
        view = stack.follow(job_id, timeout=300)
        s = summaries[learner] = stack.avatar_job(job_id)["summary"]
        assert s["task"]["learner"] == learner and 1 <= s["updates"] <= budget, (learner, s["updates"])
        assert s["costs"][1] != reference["costs"][1] and len(set(s["costs"])) > 1, (learner, s["costs"])
        assert view["status"]["update_count"] == s["updates"], "each update crossed the link"
        # Whether a learner finds a plan robust enough within this budget is the experiments' to measure;
        # here it must end as the service promises: a grasp deployed, or the reason it has none.
        if view["result"]["state"] == "failed":
            assert "no successful grasp in simulation" in s["error"] or "failed on the robot" in s["error"], (
                learner,
                s["error"],
            )
        else:
            assert view["result"]["state"] == "succeeded", (learner, s.get("error"), s["costs"])
            assert s["attempts"][-1]["deployment"]["success"] is True
    print("\n" + "\n".join(f"{k}: {v['updates']} updates, costs {v['costs']}" for k, v in summaries.items()))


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
