"""Faults injected for real into a running learning stack: crashes of the avatar, a farm worker and the
input station, cancels, the heartbeats that tell each station whether the other is there, and every
learner through the daemons. The link's faults are in tests/test_reliability_link.py."""

from __future__ import annotations

import os
import signal
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common.custody import liveness_timeout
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


def scenario_file(tmp_path: Path, name: str, body: str) -> str:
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
