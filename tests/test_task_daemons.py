"""Tasks of several steps through the real daemons (the avatar station, the input station and the relay as
subprocesses, linked on loopback): the input station cuts an uploaded or scripted demonstration into steps
and shows them, refuses a demonstration that cannot be a task with 422 and its reason (and keeps no job),
and the avatar rejects a bad task that crossed the link anyway with the reason in its status; a valid task
of several steps is deployed step by step, its status naming the step it is on at the avatar
(``/jobs/{id}``, its events) and on the downlink (the input station's view); over the ``moon`` link, with the
tower's base cube moved and every cube perceived 2 cm off, the tower is built through learning on the
place that failed."""

from __future__ import annotations

import time
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest

from common import codec, keys
from common.messages import MAX_TASK_STEPS, JobStatus
from common.scripted_operator import scripted_task_demo
from common.transport import Transport
from common.zenoh_config import ZenohSettings, wait_matching
from input_station.demo_files import to_csv
from input_station.scenario import RunOptions, Stack, http_json, wait_until
from input_station.steps import encode_task

TOWER_STEPS = [
    {"kind": "grasp", "reference": "cube2"},
    {"kind": "place", "reference": "cube1"},
    {"kind": "grasp", "reference": "cube3"},
    {"kind": "place", "reference": "cube2"},
]


def _post(stack: Stack, body: dict[str, Any] | bytes, **params: str) -> httpx.Response:
    headers = {"Authorization": f"Bearer {stack.token}"}
    if isinstance(body, bytes):
        headers["Content-Type"] = "text/csv"
        return httpx.post(
            f"{stack.input_url}/demonstrations", content=body, params=params, headers=headers, timeout=120
        )
    return httpx.post(
        f"{stack.input_url}/demonstrations", json=body, params=params, headers=headers, timeout=120
    )


def _samples(times: np.ndarray, poses: np.ndarray, grip: np.ndarray) -> dict[str, Any]:
    return {"t": times.tolist(), "poses": poses.tolist(), "grip": grip.tolist()}


def _final_status(stack: Stack, job_id: str, timeout: float = 60.0) -> dict[str, Any]:
    """The input station's delayed view of ``job_id`` once its status from the avatar is final."""

    def done() -> dict[str, Any] | None:
        view = stack.input_job(job_id)
        status = view.get("status") or {}
        return view if status.get("state") in ("rejected", "succeeded", "failed", "cancelled") else None

    return wait_until(done, timeout, f"job {job_id}'s final status at the input station")


def _events(stack: Stack, job_id: str) -> list[dict[str, Any]]:
    return http_json("GET", f"{stack.avatar_url}/jobs/{job_id}/events")


def _step_story(events: list[dict[str, Any]]) -> list[tuple[int, str]]:
    """``(step, status)`` of every ``step`` event, in order."""
    return [(e["data"]["step"], e["data"]["status"]) for e in events if e["kind"] == "step"]


def test_a_scripted_tower_is_cut_into_steps_and_deployed_step_by_step(lan_stack: Stack) -> None:
    answer = _post(lan_stack, {"scripted": {"seed": 1}, "task_kind": "tower"})
    assert answer.status_code == 201, answer.text
    job = answer.json()
    assert job["task_kind"] == "tower" and job["steps"] == TOWER_STEPS
    assert job["object_kind"] == "cube"
    view = lan_stack.input_job(job["job_id"])
    assert view["meta"]["task_kind"] == "tower" and view["meta"]["steps"] == TOWER_STEPS
    # Valid, it crosses the link and the avatar runs it step by step (no error here: the DMP alone).
    final = _final_status(lan_stack, job["job_id"], timeout=240)
    assert final["status"]["state"] == "succeeded", final["status"]
    status = final["status"]
    assert (status["step"], status["steps"], status["step_kind"], status["step_object"]) == (
        4,
        4,
        "place",
        "cube3",
    )
    assert status["step_status"] == "succeeded"
    at_avatar = lan_stack.avatar_job(job["job_id"])
    assert at_avatar["state"] == "succeeded" and at_avatar["step"] == 4
    steps = at_avatar["steps"]
    assert [(s["kind"], s["reference"]) for s in steps] == [(t["kind"], t["reference"]) for t in TOWER_STEPS]
    assert all(s["status"] == "succeeded" and s["success"] and s["attempts"] == 1 for s in steps), steps
    assert steps[3]["measured"]["placement_error"] < 0.015 and steps[3]["measured"]["on_support"] == 1.0
    story = _step_story(_events(lan_stack, job["job_id"]))
    deployed = [k for k, status in story if status == "deploying"]
    assert deployed == [1, 2, 3, 4], story  # one step after the other, each once
    assert story.index((4, "deploying")) > story.index((3, "succeeded")) > story.index((2, "succeeded"))
    # The downlink carried the job's states while it ran, not only its end.
    seen = {v["state"] for v in final["views"]}
    assert "deploying" in seen
    drawn = httpx.get(f"{lan_stack.avatar_url}/jobs/{job['job_id']}/render", timeout=60)
    assert drawn.status_code == 409 and "task of several steps" in drawn.text, drawn.text[:300]


def test_a_single_grasp_upload_is_unchanged(lan_stack: Stack) -> None:
    """Without ``task_kind`` an upload is the single grasp it always was (one step, the grasp's fields)."""
    answer = _post(lan_stack, {"object": "box", "scripted": {}})
    assert answer.status_code == 201, answer.text
    assert answer.json()["task_kind"] == "grasp"
    assert answer.json()["steps"] == [{"kind": "grasp", "reference": "box"}]


def test_demonstrations_that_cannot_be_a_task_are_422_with_the_reason_and_no_job(lan_stack: Stack) -> None:
    tower = scripted_task_demo("tower")
    t, poses, grip = tower.demo.times, tower.demo.poses, tower.demo.grip
    n = t.size
    toggles = np.tile(np.repeat([0.0, 1.0], 40), MAX_TASK_STEPS // 2 + 1)  # 2·(MAX/2 + 1) grip changes
    still = np.tile(poses[0], (toggles.size, 1))
    opening = np.concatenate([np.ones(n // 2), np.zeros(n - n // 2)])  # opens, never closed
    elsewhere = poses.copy()
    elsewhere[:, 1] -= 0.12  # the same motion 12 cm towards -y: the hand closes where no cube stands
    cases = {
        "no_grip_change": _samples(t, poses, np.zeros(n)),
        "open_before_close": _samples(t, poses, opening),
        "unknown_reference": _samples(t, elsewhere, grip),
        "too_many_steps": _samples(np.arange(toggles.size) * 0.01, still, toggles),
    }
    before = len(http_json("GET", f"{lan_stack.input_url}/jobs"))
    for reason, samples in cases.items():
        answer = _post(lan_stack, {"samples": samples, "task_kind": "tower"})
        assert answer.status_code == 422, (reason, answer.status_code, answer.text[:300])
        detail = answer.json()["detail"]
        assert detail.startswith(f"not a tower task: {reason}: "), (reason, detail)
    # The same refusals for a raw CSV body (task_kind in the query) and a demonstration of another task.
    csv = to_csv(type(tower.demo)(t, poses, np.zeros(n))).encode()
    answer = _post(lan_stack, csv, task_kind="place")
    assert answer.status_code == 422 and "no_grip_change" in answer.json()["detail"], answer.text[:300]
    answer = _post(lan_stack, {"samples": _samples(t, poses, grip), "task_kind": "place"})
    assert answer.status_code == 422 and "is a tower task, not a place" in answer.json()["detail"]
    answer = _post(lan_stack, {"scripted": {}, "task_kind": "stack"})
    assert answer.status_code == 422 and "task_kind" in answer.text
    assert len(http_json("GET", f"{lan_stack.input_url}/jobs")) == before, "a refused upload made a job"
    # The cut itself is right: the same samples with the real grip are the tower's four steps.
    answer = _post(lan_stack, {"samples": _samples(t, poses, grip), "task_kind": "tower"})
    assert answer.status_code == 201 and answer.json()["steps"] == TOWER_STEPS, answer.text[:300]


def _bad_wire_tasks(job: dict[str, Any]) -> dict[str, tuple[dict[str, Any], str]]:
    """Raw JobRequests (a tower's msgpack, edited) that the input station would never send, each with the
    words the avatar's rejection must contain."""

    def fresh(**changes: Any) -> dict[str, Any]:
        copy = msgpack.unpackb(msgpack.packb(job, use_bin_type=True), raw=False)
        copy.update(job_id=keys.new_job_id(), **changes)
        return copy

    then = job["then"]
    return {
        "too many steps": (fresh(then=then * 3), f"at most {MAX_TASK_STEPS} steps"),
        "unknown reference": (fresh(then=[{**then[0], "reference": "cube9"}, *then[1:]]), "then.0.reference"),
        "opens without closing again": (
            fresh(then=[then[0], {**then[0], "reference": "cube2"}, then[2]]),
            "opened at step 2 and never closed again",
        ),
        "no place (the grip never opens)": (
            fresh(task_kind="place", then=[]),
            "a place task has the steps grasp, place; got grasp",
        ),
    }


def test_bad_tasks_that_cross_the_link_are_rejected_by_the_avatar_with_the_reason(lan_stack: Stack) -> None:
    assert lan_stack.layout is not None
    demo = scripted_task_demo("tower")
    tower = encode_task(demo.demo, demo.poses, n_basis=20)
    raw = msgpack.unpackb(codec.encode(tower), ext_hook=lambda c, p: msgpack.ExtType(c, p), raw=False)
    bad = _bad_wire_tasks(raw)
    probe = Transport(ZenohSettings(mode="client", connect=[lan_stack.layout.input_endpoint]))
    try:
        probe.subscribe(keys.JOB_STATUSES)
        ids: dict[str, tuple[str, str]] = {}
        for name, (message, words) in bad.items():
            pub = probe.publisher(keys.job_request(message["job_id"]))
            assert wait_matching(pub, 10.0), "the relay's uplink subscriber is not visible"
            pub.put(msgpack.packb(message, use_bin_type=True))
            ids[message["job_id"]] = (name, words)
        rejected: dict[str, str] = {}
        deadline = time.monotonic() + 60
        while len(rejected) < len(ids) and time.monotonic() < deadline:
            item = probe.inbox.get(timeout=max(deadline - time.monotonic(), 0.1))
            if item is None:
                break
            status = codec.decode(item.payload, expect=JobStatus)
            if status.job_id in ids and status.state == "rejected":
                rejected[status.job_id] = status.error or ""
        assert set(rejected) == set(ids), "every bad task is reported rejected on the downlink"
        for job_id, (name, words) in ids.items():
            assert rejected[job_id].startswith("invalid") and words in rejected[job_id], (
                name,
                rejected[job_id],
            )
            view = lan_stack.avatar_job(job_id)
            assert view["state"] == "rejected" and view["summary"]["reason"] == "invalid", name
    finally:
        probe.close()
    assert http_json("GET", f"{lan_stack.avatar_url}/health")["status"] == "ok"


@pytest.mark.parametrize("field", ["object", "learner"])
def test_a_task_upload_keeps_the_other_fields(lan_stack: Stack, field: str) -> None:
    """``object`` is ignored by a task (its objects are the steps'); a learner still applies."""
    body: dict[str, Any] = {"scripted": {}, "task_kind": "place"}
    if field == "learner":
        body["task"] = {"learner": "power"}
    else:
        body["object"] = "cube"
    answer = _post(lan_stack, body)
    assert answer.status_code == 201, answer.text
    job = lan_stack.input_job(answer.json()["job_id"])
    assert job["meta"]["steps"] == [
        {"kind": "grasp", "reference": "cube1"},
        {"kind": "place", "reference": "pad"},
    ]
    assert job["meta"]["learner"] == ("power" if field == "learner" else "pi2")


def test_a_tower_over_the_moon_link_learns_the_failing_place_and_stands() -> None:
    """The issue's test: the tower's base cube moved 10 cm during the delay and every cube seen 2 cm off
    (the driver's error, the same for every look); the first place lands off centre on the robot, where
    cube2 came to rest tells the avatar where cube1 is, and the re-planned place is learned and succeeds."""
    opts = RunOptions("moon", workers=0, shift=(0.10, 0.0), uncertainty=0.02, seed=2, quiet=True)
    stack = Stack(opts)
    try:
        with stack:
            answer = stack.submit("cube", seed=2, task_kind="tower")
            job_id = answer["job_id"]
            final = _final_status(stack, job_id, timeout=480)
            at_avatar = stack.avatar_job(job_id)
            events = _events(stack, job_id)
        assert stack.exit_codes == {"avatar": 0, "input": 0, "netem": 0}, stack.exit_codes
    finally:
        stack.cleanup()
    assert final["status"]["state"] == "succeeded", (final["status"], at_avatar["summary"].get("error"))
    steps = at_avatar["steps"]
    assert all(s["status"] == "succeeded" for s in steps), steps
    place = steps[1]
    assert place["attempts"] == 2 and place["updates"] > 0, place  # failed once, then learned
    evidence = place["evidence"]
    assert evidence["rests_on_support"] and evidence["kind"] == "place"
    assert evidence["after"]["position_spread"] < evidence["before"]["position_spread"] / 2
    assert steps[0]["attempts"] == 2  # cube2 was picked up again from cube1
    story = _step_story(events)
    assert story.index((2, "replanning")) < story.index((2, "succeeded")), story
    learned = [e["data"] for e in events if e["kind"] == "update" and e["data"]["update"] > 0]
    assert learned and {e["step"] for e in learned} <= {2, 4}, learned
    assert at_avatar["summary"]["updates"] == sum(s["updates"] for s in steps) == len(learned)
    assert final["status"]["step"] == 4 and final["status"]["update_count"] == len(learned)
