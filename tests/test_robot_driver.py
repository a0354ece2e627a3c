"""The robot is its own process: the protocol's validation, the driver and the client over real Zenoh, and
the avatar daemon with its robot driver (a child it restarts, or one it attaches to).

- the protocol refuses NaN, wrong shapes and unknown objects on both sides, with a reason;
- a driver (real Zenoh on a Unix socket) answers what an in-process :class:`SimulatedRobot` on the same
  settings would; it refuses bad requests and keeps serving; a driver started in the middle of a job
  re-enters it; a retried execution is answered from memory, not run twice;
- the avatar daemon (a subprocess) attached to a driver whose records are bad fails each such job with
  the reason and keeps running; the next good job succeeds;
- the robot driver SIGKILLed in the middle of a job's execution: the avatar reports it unreachable, starts
  it again, and the job completes; nothing is lost;
- no module of the avatar process imports, names or constructs the simulated robot, and a running avatar
  daemon holds no instance of it (the truth is only in the driver's process).
"""

from __future__ import annotations

import ast
import json
import math
import os
import signal
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from avatar_station.config import AvatarConfig, RobotDriverConfig, RobotSettings, WorldSettings
from avatar_station.evidence import SensorRecord
from avatar_station.robot import SimulatedRobot
from avatar_station.robot_client import RobotClient, RobotError, driver_zenoh, robot_zenoh
from avatar_station.robot_driver import RobotDriver
from avatar_station.robot_protocol import (
    ProtocolError,
    Request,
    command_key,
    decode_reply,
    decode_request,
    deployment_from_plain,
    pack,
    perception_from_plain,
    request,
    timing_to_plain,
    unpack,
    world_from_plain,
)
from common import codec, keys
from common.messages import TaskSettings
from common.scene import FINGERS, OBJECTS
from common.scripted_operator import scripted_demo
from common.sim import GraspTiming
from common.transport import Transport
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, wait_matching
from input_station.demo_files import encode_job
from input_station.scenario import RunOptions, Stack, http_json, wait_until

ROOT = Path(__file__).resolve().parents[1]
BOX_REST = [float(v) for v in OBJECTS["box"].default_pose]
WORLD = WorldSettings(shift=(0.03, -0.02), perception_error=0.01, perception_seed=3, uncertainty=0.02)
TIMING = GraspTiming()


# ---------------------------------------------------------------------------------------------- protocol
def _execute_args(**change: Any) -> dict[str, Any]:
    reach = np.repeat(np.array([[*BOX_REST[:3], 0.0, 0.0, 0.0]]), 5, axis=0).tolist()
    args = {"target": "box", "reach": reach, "dt": 0.01, "timing": timing_to_plain(TIMING), "request": "r1"}
    return {**args, **change}


@pytest.mark.parametrize(
    ("change", "reason", "words"),
    [
        ({"reach": [[0.0, 0.0, math.nan, 0.0, 0.0, 0.0]] * 3}, "not_finite", "reach holds NaN"),
        ({"reach": [[0.0] * 5] * 3}, "bad_shape", "reach must have shape"),
        ({"reach": [0.0] * 6}, "bad_shape", "reach must have shape"),
        ({"target": "sphere"}, "unknown_object", "'sphere' is not an object"),
        ({"dt": math.inf}, "not_finite", "dt is inf"),
        ({"dt": 2.0}, "bad_payload", "dt must be in"),
        ({"timing": {"close_duration": 0.6}}, "bad_payload", "timing must be a map of exactly"),
        ({"request": ""}, "bad_payload", "request id"),
    ],
)
def test_the_driver_side_refuses_a_bad_execute_request_with_a_reason(
    change: dict[str, Any], reason: str, words: str
) -> None:
    good = decode_request("execute", request("execute", **_execute_args()))
    assert isinstance(good, Request) and good.reach is not None and good.reach.shape == (5, 6)
    with pytest.raises(ProtocolError) as caught:
        decode_request("execute", request("execute", **_execute_args(**change)))
    assert caught.value.reason == reason and words in caught.value.message, caught.value


def test_the_driver_side_refuses_malformed_requests_of_every_kind() -> None:
    cases = {
        ("perceive", pack({"v": 1, "target": "teapot"})): "unknown_object",
        ("begin_job", pack({"v": 1, "target": "box", "demo_pose": [0.0] * 5})): "bad_pose",
        ("begin_job", pack({"v": 1, "target": "box", "demo_pose": [math.nan] * 6})): "not_finite",
        ("perceive", pack({"v": 2, "target": "box"})): "version",
        ("perceive", b"\xc1 not msgpack"): "bad_payload",
        ("perceive", msgpack.packb([1, 2])): "bad_payload",
        ("teleport", pack({"v": 1})): "unknown_command",
        (
            "perceive",
            pack({"v": 1, "target": "box", "job": {"target": "box", "demo_pose": [1.0]}}),
        ): "bad_pose",
    }
    for (op, payload), reason in cases.items():
        with pytest.raises(ProtocolError) as caught:
            decode_request(op, payload)
        assert caught.value.reason == reason, (op, caught.value)


def _record(**change: Any) -> dict[str, Any]:
    record = SensorRecord(
        onsets=np.array([0.5, 0.6, math.inf, math.inf, math.inf]),
        hand_at_contact=np.array([0.0, 0.0, 0.1]),
        lift=0.0,
    ).to_plain()
    return {**record, **change}


def _deployment(**change: Any) -> dict[str, Any]:
    d = {
        "success": False,
        "fingers": 2,
        "lift": 0.0,
        "max_table_force": 1.5,
        "detail": {},
        "record": _record(),
    }
    return {**d, **change}


@pytest.mark.parametrize(
    ("decode", "data", "reason"),
    [
        (
            "perception",
            {"object": "box", "pose": [0.0, math.nan, 0.0, 0.0, 0.0, 0.0], "position_std": 0.01},
            "not_finite",
        ),
        ("perception", {"object": "box", "pose": [0.0] * 5, "position_std": 0.01}, "bad_pose"),
        ("perception", {"object": "box", "pose": [[0.0] * 6], "position_std": 0.01}, "bad_pose"),
        ("perception", {"object": "cylinder", "pose": [0.0] * 6, "position_std": 0.01}, "unknown_object"),
        ("perception", {"object": "teapot", "pose": [0.0] * 6, "position_std": 0.01}, "unknown_object"),
        ("perception", {"object": "box", "pose": [0.0] * 6, "position_std": math.nan}, "not_finite"),
        ("perception", {"object": "box", "pose": [0.0] * 6, "position_std": -1.0}, "bad_payload"),
        ("world", {"objects": {"box": [0.0] * 6, "teapot": [0.0] * 6}}, "unknown_object"),
        ("world", {"objects": {"box": [0.0] * 7}}, "bad_pose"),
        ("world", {"objects": {"box": [math.inf] * 6}}, "not_finite"),
        ("deployment", _deployment(lift=math.nan), "not_finite"),
        ("deployment", _deployment(fingers=9), "bad_record"),
        ("deployment", _deployment(success="yes"), "bad_record"),
        ("deployment", _deployment(record=_record(onsets={f: math.nan for f in FINGERS})), "not_finite"),
        ("deployment", _deployment(record=_record(lift=math.nan)), "not_finite"),
        ("deployment", _deployment(record=_record(hand_at_contact=[0.0, 0.1])), "bad_record"),
        ("deployment", _deployment(record=_record(contacts=["01", "0", "1", "1", "1"])), "bad_record"),
        ("deployment", _deployment(record=_record(onsets={"thumb": 0.1})), "bad_record"),
        ("deployment", _deployment(detail={"lift": math.nan}), "not_finite"),
    ],
)
def test_the_avatar_side_refuses_a_bad_robot_record_with_a_reason(
    decode: str, data: dict[str, Any], reason: str
) -> None:
    decoders: dict[str, Callable[[dict[str, Any]], Any]] = {
        "perception": lambda d: perception_from_plain(d, "box"),
        "world": world_from_plain,
        "deployment": deployment_from_plain,
    }
    with pytest.raises(ProtocolError) as caught:
        decoders[decode](unpack(pack(data), what="test"))  # through msgpack, as it travels
    assert caught.value.reason == reason, caught.value


def test_good_records_decode_and_a_refusal_carries_the_drivers_reason() -> None:
    dep = deployment_from_plain(unpack(pack(_deployment()), what="test"))
    assert dep.record is not None and dep.record.touched.sum() == 2 and dep.fingers == 2
    seen = perception_from_plain({"object": "box", "pose": BOX_REST, "position_std": 0.02}, "box")
    assert seen.position_std == 0.02 and np.allclose(seen.pose, BOX_REST)
    with pytest.raises(ProtocolError) as caught:
        decode_reply(
            pack({"ok": False, "boot": "b1", "reason": "unknown_object", "error": "no teapot"}), op="perceive"
        )
    assert caught.value.reason == "unknown_object" and "no teapot" in caught.value.message
    with pytest.raises(ProtocolError, match="no boot id"):
        decode_reply(pack({"ok": True}), op="perceive")


def test_the_old_world_table_is_read_as_the_robots_world() -> None:
    old = AvatarConfig.model_validate({"world": {"shift": [0.1, 0.05], "scene": "arm"}})
    new = AvatarConfig.model_validate({"robot": {"world": {"shift": [0.1, 0.05], "scene": "arm"}}})
    assert old.robot == new.robot and old.world.shift == (0.1, 0.05) and old.farm.scene == "arm"
    with pytest.raises(ValueError, match=r"robot\.world only"):
        AvatarConfig.model_validate({"world": {}, "robot": {"world": {}}})


# ---------------------------------------------------------------------------------------------- over Zenoh
class FaultyDriver(RobotDriver):
    """A robot driver whose replies a test corrupts (the hardware stand-in of a driver that sends bad
    records): ``faults[op]`` rewrites the reply map of ``op`` before it is sent."""

    faults: dict[str, Callable[[dict[str, Any]], dict[str, Any]]]

    def __init__(self, config: RobotDriverConfig) -> None:
        super().__init__(config)
        self.faults = {}

    def _run(self, req: Request) -> bytes:
        answer = super()._run(req)
        fault = self.faults.get(req.op)
        return answer if fault is None else pack(fault(unpack(answer, what="reply")))


def _client(settings: RobotSettings, folder: Path) -> RobotClient:
    return RobotClient(settings, robot_zenoh(settings, folder, "avatar"), scene="floating").open()


@pytest.fixture
def link(tmp_path: Path) -> Iterator[tuple[RobotClient, Callable[[], FaultyDriver]]]:
    """A client (listening on a Unix socket in ``tmp_path``) and a way to start drivers connected to it."""
    settings = RobotSettings(timeout=5.0, retry=0.05, world=WORLD)
    client = _client(settings, tmp_path)
    drivers: list[FaultyDriver] = []

    def start() -> FaultyDriver:
        config = RobotDriverConfig(zenoh=driver_zenoh(client.zenoh_settings), world=WORLD)
        driver = FaultyDriver(config).start()
        drivers.append(driver)
        wait_until(client.ping, 20, "the driver to answer", poll=0.02)
        return driver

    try:
        yield client, start
    finally:
        for driver in drivers:
            driver.close()
        client.close()


def _reach(client: RobotClient, steps: int = 150) -> np.ndarray:
    start = client.hand_pose()
    goal = np.array(BOX_REST) + np.array([0.03, -0.02, 0.08, 0, 0, 0])
    return start + np.linspace(0.0, 1.0, steps)[:, None] * (goal - start)


def test_a_job_through_the_driver_is_what_the_simulated_robot_does_in_process(link: Any) -> None:
    client, start = link
    start()
    local = SimulatedRobot(WORLD)
    try:
        client.begin_job("box", BOX_REST)
        local.begin_job("box", BOX_REST)
        seen, expected = client.perceive("box"), local.perceive("box")
        assert np.array_equal(seen.pose, expected.pose) and seen.position_std == expected.position_std == 0.02
        assert seen.correlation == expected.correlation
        reach = _reach(client)
        got, want = client.execute(reach, 0.01, TIMING, "box"), local.execute(reach, 0.01, TIMING, "box")
        assert (got.success, got.fingers, got.lift) == (want.success, want.fingers, want.lift)
        assert got.record is not None and want.record is not None
        assert got.record.to_plain() == want.record.to_plain()
        world, local_world = client.world_state(), local.world_state()  # after the same execution
        assert set(world) == set(OBJECTS) and all(np.array_equal(world[n], local_world[n]) for n in OBJECTS)
        state = client.state()
        assert state.executions == 1 and state.job == "box" and state.driver == "simulated"
        client.end_job()
        assert client.state().job is None
        assert client.status()["reachable"] is True
    finally:
        local.close()


def test_the_driver_refuses_bad_requests_and_keeps_serving(link: Any) -> None:
    client, start = link
    start()
    session = client._session
    assert session is not None

    def ask(op: str, payload: bytes) -> dict[str, Any]:
        replies = [
            r.ok.payload.to_bytes() for r in session.get(command_key(op), payload=payload, timeout=5) if r.ok
        ]
        assert len(replies) == 1
        return unpack(replies[0], what="reply")

    bad = [
        ("execute", request("execute", **_execute_args(reach=[[math.nan] * 6] * 4)), "not_finite"),
        ("execute", request("execute", **_execute_args(reach=[[0.0] * 4] * 4)), "bad_shape"),
        ("perceive", request("perceive", target="teapot"), "unknown_object"),
        ("begin_job", request("begin_job", target="box", demo_pose=[0.0] * 3), "bad_pose"),
    ]
    for op, payload, reason in bad:
        reply = ask(op, payload)
        assert reply["ok"] is False and reply["reason"] == reason, reply
    assert client.perceive("box").pose.shape == (6,)  # still serving
    assert client.state().executions == 0


def test_a_driver_started_in_the_middle_of_a_job_re_enters_it(link: Any) -> None:
    client, start = link
    first = start()
    client.begin_job("box", BOX_REST)
    before = client.perceive("box")
    first.close()  # the driver is gone ...
    second = start()  # ... and another one starts: its world is at rest, it knows no job
    assert second.boot != first.boot and second.state().job is None
    after = client.perceive("box")  # the command carries its job: the driver re-enters it first
    assert np.array_equal(after.pose, before.pose)
    assert not np.allclose(after.pose[:2], np.array(BOX_REST[:2]) + second.robot._error)  # not at rest
    assert client.status()["driver_boots_total"] == 2


def test_a_retried_execution_is_answered_not_run_twice(link: Any) -> None:
    client, start = link
    driver = start()
    session = client._session
    assert session is not None
    payload = request("execute", **_execute_args(reach=_reach(client, 20).tolist(), request="same-id"))
    answers = []
    for _ in range(2):
        answers += [
            r.ok.payload.to_bytes()
            for r in session.get(command_key("execute"), payload=payload, timeout=30)
            if r.ok
        ]
    assert len(answers) == 2 and answers[0] == answers[1]
    assert driver.state().executions == 1


@pytest.mark.parametrize(
    ("op", "fault", "reason"),
    [
        ("perceive", lambda d: {**d, "pose": [math.nan] * 6}, "not_finite"),
        ("perceive", lambda d: {**d, "pose": d["pose"][:4]}, "bad_pose"),
        ("perceive", lambda d: {**d, "object": "cylinder"}, "unknown_object"),
        ("world_state", lambda d: {**d, "objects": {**d["objects"], "teapot": [0.0] * 6}}, "unknown_object"),
        ("execute", lambda d: {**d, "record": {**d["record"], "lift": math.nan}}, "not_finite"),
        ("execute", lambda d: {**d, "record": {**d["record"], "onsets": {"thumb": None}}}, "bad_record"),
    ],
)
def test_the_client_refuses_a_bad_reply_with_its_reason(link: Any, op: str, fault: Any, reason: str) -> None:
    client, start = link
    driver = start()
    driver.faults[op] = fault
    client.begin_job("box", BOX_REST)
    call = {
        "perceive": lambda: client.perceive("box"),
        "world_state": client.world_state,
        "execute": lambda: client.execute(_reach(client, 30), 0.01, TIMING, "box"),
    }[op]
    with pytest.raises(RobotError) as caught:
        call()
    assert caught.value.reason == reason, caught.value
    assert client.status()["refused_replies_total"] == 1 and client.status()["reachable"]


def test_a_driver_on_another_scene_is_refused(tmp_path: Path) -> None:
    settings = RobotSettings(world=WORLD)
    client = RobotClient(settings, robot_zenoh(settings, tmp_path, "avatar"), scene="arm").open()
    driver = RobotDriver(RobotDriverConfig(zenoh=driver_zenoh(client.zenoh_settings), world=WORLD)).start()
    try:
        wait_until(
            lambda: client.status()["boot"] or client.ping() or client.status()["boot"], 20, "an answer"
        )
        with pytest.raises(RobotError, match="runs the 'floating' scene") as caught:
            client.begin_job("box", BOX_REST)
        assert caught.value.reason == "scene_mismatch"
    finally:
        driver.close()
        client.close()


# ---------------------------------------------------------------------------------------------- the daemons
def _avatar_config(folder: Path, **tables: Any) -> tuple[Path, str, int]:
    from input_station.scenario import dump_toml

    endpoint, port = free_loopback_endpoint(), int(free_loopback_endpoint().rsplit(":", 1)[1])
    data: dict[str, Any] = {
        "store": folder / "avatar.sqlite",
        "expected_delay": 0.01,
        "zenoh": {"listen": [endpoint]},
        "http": {"port": port},
        "farm": {"workers": 0},
        **tables,
    }
    path = folder / "avatar.toml"
    path.write_text(dump_toml(data), encoding="utf-8")
    return path, endpoint, port


def _send_jobs(endpoint: str, requests: list[Any]) -> None:
    probe = Transport(ZenohSettings(mode="client", connect=[endpoint]))
    try:
        for req in requests:
            pub = probe.publisher(keys.job_request(req.job_id))
            assert wait_matching(pub, 20.0), "the avatar's request subscriber is not visible"
            pub.put(codec.encode(req))
    finally:
        probe.close()


def _job(port: int, job_id: str) -> dict[str, Any]:
    return http_json("GET", f"http://127.0.0.1:{port}/jobs/{job_id}")


def _final(port: int, job_id: str, timeout: float = 180) -> dict[str, Any]:
    def done() -> dict[str, Any] | None:
        job = _job(port, job_id)
        return job if job["state"] in ("succeeded", "failed", "cancelled", "rejected") else None

    return wait_until(done, timeout, f"job {job_id} to finish", poll=0.1)


def _box_job(seed: int = 0) -> Any:
    task = TaskSettings(max_attempts=1, max_updates=4, seed=seed)
    return encode_job(scripted_demo("box"), "box", BOX_REST, task=task)


def test_bad_robot_records_fail_their_jobs_cleanly_and_the_avatar_keeps_running(
    tmp_path: Path, daemon_process: Any, wait_for_http: Any
) -> None:
    """An avatar daemon attached (``robot.attach``) to a driver that sends a perception with NaN, one of
    the wrong shape, one of an unknown object and a sensor record with NaN: each job fails with that
    reason; the daemon keeps running and the next job, with good records, succeeds."""
    sock = tmp_path / "robot.sock"
    robot = {"attach": True, "zenoh": {"listen": [f"unixsock-stream/{sock}"]}, "retry": 0.1}
    config, endpoint, port = _avatar_config(tmp_path, robot=robot)
    avatar = daemon_process.station("avatar", config)
    wait_for_http(f"http://127.0.0.1:{port}/health", process=avatar)
    driver = FaultyDriver(RobotDriverConfig(zenoh=ZenohSettings(connect=[f"unixsock-stream/{sock}"]))).start()
    try:
        wait_until(
            lambda: http_json("GET", f"http://127.0.0.1:{port}/health")["robot"]["reachable"], 30, "robot"
        )
        cases: list[tuple[str, Any, str | None]] = [
            ("perceive", lambda d: {**d, "pose": [math.nan] * 6}, "not_finite"),
            ("perceive", lambda d: {**d, "pose": [0.1, 0.2]}, "bad_pose"),
            ("perceive", lambda d: {**d, "object": "teapot"}, "unknown_object"),
            ("execute", lambda d: {**d, "record": {**d["record"], "lift": math.nan}}, "not_finite"),
            ("execute", None, None),
        ]
        for seed, (op, fault, reason) in enumerate(cases):
            driver.faults = {} if fault is None else {op: fault}
            req = _box_job(seed)
            _send_jobs(endpoint, [req])
            job = _final(port, req.job_id)
            s = job["summary"]
            if reason is None:
                assert job["state"] == "succeeded", s
            else:
                assert job["state"] == "failed" and s["reason"] == reason, s
                assert s["error"].startswith("robot: the robot's reply was refused"), s["error"]
                assert avatar.alive()
        health = http_json("GET", f"http://127.0.0.1:{port}/health")
        assert health["status"] == "ok" and health["robot"]["mode"] == "attach"
        assert health["robot"]["refused_replies_total"] == 4
        assert "child_pid" not in health["robot"]  # attached: the avatar started no driver
    finally:
        driver.close()


def _health(stack: Stack) -> dict[str, Any]:
    return http_json("GET", f"{stack.avatar_url}/health", timeout=5)


@pytest.mark.timeout(600)  # a fresh driver's start under a loaded machine: once seen over a minute
def test_the_robot_driver_killed_mid_job_is_restarted_and_the_job_completes(tmp_path: Path) -> None:
    """The avatar's robot driver child SIGKILLed while it executes a job's trajectory (at real-time pace,
    so the execution lasts seconds): the avatar reports the robot unreachable, starts it again, the job's
    execution goes to the new driver and the job succeeds; one attempt, one deployment, the job's whole
    history kept, the result delivered to the input station exactly once."""
    extra = {"robot": {"pace": 1.0, "restart_delay": 1.0, "retry": 0.1}}
    stack = Stack(RunOptions("lan", workers=0, quiet=True, avatar_extra=extra))
    try:
        with stack:
            wait_until(lambda: _health(stack)["robot"]["reachable"], 60, "the robot driver")
            first = _health(stack)["robot"]
            assert first["mode"] == "child" and first["child_pid"] == first["pid"]
            job_id = stack.submit("box", seed=0, object_pose=BOX_REST, max_attempts=1)["job_id"]
            wait_until(
                lambda: stack.avatar_job(job_id)["state"] == "deploying", 120, "the deployment", poll=0.05
            )
            time.sleep(0.5)  # the trajectory and the grasp take about 4 s at real-time pace
            os.kill(first["child_pid"], signal.SIGKILL)
            wait_until(
                lambda: not _health(stack)["robot"]["reachable"],
                10,
                "the avatar to see the robot gone",
                poll=0.05,
            )
            waiting = stack.avatar_job(job_id)
            assert waiting["state"] == "deploying" and waiting["summary"]["robot_wait"], waiting["summary"]
            view = stack.follow(job_id, timeout=400)
            job = stack.avatar_job(job_id)
            events = http_json("GET", f"{stack.avatar_url}/jobs/{job_id}/events")
            health = _health(stack)["robot"]
            with urllib.request.urlopen(f"{stack.avatar_url}/metrics", timeout=5) as r:
                metrics = r.read().decode()
    finally:
        stack.cleanup()
    assert "mmt_avatar_robot_restarts_total 1\n" in metrics and "mmt_avatar_robot_reachable 1\n" in metrics
    s = job["summary"]
    assert job["state"] == "succeeded" and s["success"] and view["result"]["success"], s
    assert len(s["attempts"]) == 1 and s["attempts"][0]["deployment"]["success"], s["attempts"]
    assert s["robot_wait"] is None
    kinds = [e["kind"] for e in events]
    assert kinds.count("robot_unreachable") == 1 and kinds.count("robot_back") == 1, kinds
    gone = next(e for e in events if e["kind"] == "robot_unreachable")
    assert gone["data"]["op"] == "execute" and gone["state"] == "deploying"
    assert kinds.index("robot_unreachable") < kinds.index("robot_back") < len(kinds) - 1
    assert health["restarts_total"] == 1 and health["last_exit"] == -signal.SIGKILL
    assert health["child_pid"] != first["child_pid"] and health["reachable"]
    assert health["unreachable_total"] >= 1 and health["driver_boots_total"] == 2
    assert health["executions"] == 1  # the new driver executed the trajectory once
    assert stack.exit_codes["avatar"] == 0


# ---------------------------------------------------------------------------------------------- no truth
PACKAGES = ("avatar_station", "common", "input_station", "netem")
DRIVER_SIDE = {"avatar_station.robot", "avatar_station.robot_driver"}
"""Where the simulated robot lives: its definition, and the driver process that runs it."""
TRUTH = ("true_pose", "dry_run")


def _modules() -> dict[str, ast.Module]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            out[name] = ast.parse(path.read_text(encoding="utf-8"), str(path))
    return out


def _imports(name: str, tree: ast.Module, known: set[str]) -> set[str]:
    """The modules of ours ``name`` imports, anywhere in it (lazy imports in functions too)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".")[: -node.level]
                base = ".".join([*parts, base] if base else parts)
            targets = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        out |= {t for t in targets if t in known}
    return out


def avatar_process_modules() -> dict[str, ast.Module]:
    """Every module the avatar daemon's process can import (from ``avatar-station``'s entry point)."""
    modules = _modules()
    known = set(modules)
    seen, todo = set(), ["avatar_station.cli", "avatar_station.__main__", "avatar_station.daemon"]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts)) if ".".join(parts[:i]) in known]
        todo += sorted(_imports(name, modules[name], known) - seen)
    return {n: modules[n] for n in sorted(seen)}


def test_the_avatar_process_never_imports_names_or_builds_the_simulated_robot() -> None:
    modules = avatar_process_modules()
    assert "avatar_station.pipeline" in modules and "avatar_station.robot_client" in modules  # the walk works
    assert "avatar_station.robot_driver" not in modules, "the avatar imports the driver process's module"
    offenders = []
    for name, tree in modules.items():
        if name in DRIVER_SIDE:
            continue
        for node in ast.walk(tree):
            named = (isinstance(node, ast.Name) and node.id == "SimulatedRobot") or (
                isinstance(node, ast.Attribute) and node.attr == "SimulatedRobot"
            )
            imported = isinstance(node, ast.ImportFrom) and any(
                a.name == "SimulatedRobot" for a in node.names
            )
            if named or imported:
                offenders.append(f"{name}:{node.lineno}")
    assert offenders == [], f"the simulated robot is named in the avatar's process: {offenders}"


def test_no_module_of_the_avatar_process_reads_a_true_pose() -> None:
    """No call of ``true_pose`` or ``dry_run`` (an oracle only the simulated robot has), and no
    ``getattr``/``hasattr`` fetching one, in any module the avatar daemon's process imports."""
    offenders = []
    for name, tree in avatar_process_modules().items():
        if name in DRIVER_SIDE:
            continue
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            if isinstance(f, ast.Attribute) and f.attr in TRUTH:
                offenders.append(f"{name}:{node.lineno} calls .{f.attr}()")
            if isinstance(f, ast.Name) and f.id in ("getattr", "hasattr") and len(node.args) >= 2:
                arg = node.args[1]
                if isinstance(arg, ast.Constant) and arg.value in TRUTH:
                    offenders.append(f"{name}:{node.lineno} {f.id}(..., {arg.value!r})")
    assert offenders == [], f"the avatar's process reads the truth: {offenders}"


def test_a_running_avatar_daemon_holds_no_simulated_robot(
    tmp_path: Path, daemon_process: Any, wait_for_http: Any
) -> None:
    """The avatar daemon (``python -m tests.avatar_probe``: the real daemon, plus a SIGUSR1 handler that
    reports what its process holds) runs a job end to end; its process has no instance of the simulated
    robot, has not imported the driver's module, and its robot is the client; the driver child does."""
    config, endpoint, port = _avatar_config(tmp_path, robot={"world": {"shift": [0.02, 0.01]}})
    report = tmp_path / "probe.json"
    avatar = daemon_process(
        "tests.avatar_probe",
        "--probe-report",
        str(report),
        "--config",
        str(config),
        log=tmp_path / "avatar.log",
    )
    wait_for_http(f"http://127.0.0.1:{port}/health", process=avatar)
    req = _box_job()
    _send_jobs(endpoint, [req])
    job = _final(port, req.job_id)
    assert job["state"] == "succeeded", job["summary"]
    assert job["summary"].get("true_pose") is None
    child = wait_until(  # the driver's state as the avatar last asked it (every second)
        lambda: (h := http_json("GET", f"http://127.0.0.1:{port}/health")["robot"])["executions"] and h,
        10,
        "state",
    )
    assert child["executions"] == 1 and child["child_pid"] not in (None, avatar.proc.pid)
    avatar.proc.send_signal(signal.SIGUSR1)
    held = wait_until(lambda: report.exists() and json.loads(report.read_text()), 20, "the probe's report")
    assert held["simulated_robots"] == 0 and held["robot_type"] == "RobotClient", held
    assert "avatar_station.robot_driver" not in held["modules"], held
    assert "avatar_station.daemon" in held["modules"]  # the probe looked at the daemon's process
