"""Faults injected for real into the running daemons: a lossy link, crashes of the avatar, the relay and a
farm worker, and the heartbeats that tell each station whether the other is there."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common.custody import liveness_timeout
from input_station.scenario import RunOptions, Stack, http_json, wait_until

# A job that needs learning: the box moved (10, 5) cm and perceived 4 cm off across the fingers; learning
# in the true world with a small goal exploration (1 cm) takes several updates (7 with these seeds).
LEARNING = {"shift": (0.10, 0.05), "uncertainty": 0.04, "seed": 2}
LEARNING_TASK = {
    "learning_world": "true",
    "exploration_goal": 0.01,
    "max_updates": 40,
    "max_attempts": 1,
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
    assert sorted(ids) == sorted(submitted) and len(set(ids)) == n  # each exactly once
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


def test_avatar_killed_mid_learning_resumes_from_its_checkpoint(
    learning_stack: Stack, reference: dict[str, Any]
) -> None:
    stack = learning_stack
    assert stack.daemons is not None
    job_id = stack.submit("box", seed=2, **LEARNING_TASK)["job_id"]
    queued = [stack.submit("cylinder", seed=s)["job_id"] for s in (5, 6)]
    wait_until(
        lambda: max(_updates(stack, job_id), default=0) >= 2, 120, "update 2", stack.daemons, poll=0.05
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
    updates = _updates(stack, job_id)
    assert updates == sorted(set(updates)), "no update was done twice"
    for other in queued:
        assert stack.follow(other, timeout=300)["result"] is not None, "a queued job was lost"


def test_a_farm_worker_killed_mid_job_is_replaced_and_the_job_is_unchanged(
    learning_stack: Stack, reference: dict[str, Any]
) -> None:
    stack = learning_stack
    job_id = stack.submit("box", seed=2, **LEARNING_TASK)["job_id"]
    wait_until(
        lambda: max(_updates(stack, job_id), default=0) >= 1, 120, "update 1", stack.daemons, poll=0.05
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
    scenario = _scenario(tmp_path, "slow1s", "expected_delay = 1.0\n\n[link]\ndelay = 1.0\n")
    with Stack(RunOptions(scenario, workers=0, quiet=True)) as stack:
        assert stack.daemons is not None
        # 1. The request is in the relay's hands (the link holds it for 1 s) when the relay dies.
        job_id = stack.submit("box")["job_id"]
        time.sleep(0.3)
        stack.daemons.kill("netem")
        stack.daemons.start("netem")
        # 2. Kill it again while the final result is on its way down.
        wait_until(
            lambda: stack.avatar_job(job_id)["state"] == "succeeded",
            120,
            "the job at the avatar",
            stack.daemons,
            poll=0.05,
        )
        stack.daemons.kill("netem")
        assert stack.input_job(job_id)["result"] is None, "the result was still in flight"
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
    stack = learning_stack
    assert stack.daemons is not None
    peer = http_json("GET", f"{stack.avatar_url}/health")["peer"]
    assert peer["reachable"] is True
    assert peer["timeout_s"] == pytest.approx(liveness_timeout(stack.delay))
    stack.daemons.stop("input")
    wait_until(
        lambda: not http_json("GET", f"{stack.avatar_url}/health")["peer"]["reachable"],
        peer["timeout_s"] + 10,
        "the avatar to notice the input station is gone",
        poll=0.2,
    )
    stack.daemons.start("input")
    stack.wait_up()
    assert http_json("GET", f"{stack.avatar_url}/health")["peer"]["reachable"] is True
