"""Demonstrations recorded from the device stream: resampling, record commands, and one end to end job."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from common.messages import TaskSettings
from common.scene import OBJECTS
from common.scripted_operator import Demonstration, scripted_demo
from input_station.device import DeviceClient, RecordCommand, RecordReply, replay
from input_station.recorder import Recorder, RecordingError, RecordService, resample
from input_station.scenario import RunOptions, Stack, http_json


def test_resample_puts_irregular_samples_on_a_fixed_grid() -> None:
    stamps = np.array([10.0, 10.013, 10.019, 10.019, 10.041, 10.05])
    poses = np.zeros((6, 6))
    poses[:, 0] = (stamps - 10.0) * 2.0  # x moves at 2 m/s
    poses[:, 5] = np.where(stamps > 10.02, -3.1, 3.1)  # yaw jumps across ±π
    grip = np.clip((stamps - 10.0) * 20, 0, 1)
    demo = resample(stamps, poses, grip, 100.0)
    np.testing.assert_allclose(demo.times, [0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    np.testing.assert_allclose(demo.poses[:, 0], demo.times * 2.0, atol=1e-12)
    assert np.all(np.abs(np.diff(demo.poses[:, 5])) < 0.1)  # unwrapped: no turn the long way round
    np.testing.assert_allclose(demo.grip, np.clip(demo.times * 20, 0, 1), atol=1e-12)


def test_resample_refuses_what_is_no_demonstration() -> None:
    with pytest.raises(RecordingError, match="two distinct"):
        resample([1.0, 1.0], np.zeros((2, 6)), [0.0, 0.0], 100.0)
    with pytest.raises(RecordingError, match="shorter"):
        resample([1.0, 1.004], np.zeros((2, 6)), [0.0, 0.0], 100.0)


def test_the_recorder_keeps_only_what_lies_between_start_and_stop() -> None:
    rec = Recorder(default_rate=50.0)
    rec.offer(1, 0.0, np.ones(6), 0.0)  # before start: not recorded
    assert not rec.recording
    with pytest.raises(RecordingError, match="not recording"):
        rec.stop()
    rec.start("box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0], task=TaskSettings(learner="power"))
    for i in range(11):
        rec.offer(2 + i, 1.0 + i * 0.01, np.full(6, float(i)), 0.1 * i)
    assert rec.status()["samples"] == 11 and rec.status()["recording"]
    out = rec.stop()
    assert out.samples == 11 and out.object_kind == "box" and out.task is not None
    assert out.task.learner == "power"
    np.testing.assert_allclose(out.demo.times, np.arange(6) * 0.02)
    np.testing.assert_allclose(out.demo.poses[:, 0], np.arange(6) * 2.0)
    assert not rec.recording
    rec.offer(20, 5.0, np.zeros(6), 0.0)
    assert rec.status()["samples"] == 0


def test_the_recorder_refuses_bad_starts_and_overlong_recordings() -> None:
    rec = Recorder(max_duration=0.05)
    with pytest.raises(ValueError, match="unknown object"):
        rec.start("teapot", np.zeros(6))
    with pytest.raises(RecordingError, match="rate"):
        rec.start("box", np.zeros(6), rate=5000.0)
    rec.start("box", np.zeros(6))
    for i in range(20):
        rec.offer(i, i * 0.01, np.zeros(6), 0.0)
    assert not rec.recording
    with pytest.raises(RecordingError, match="ran past"):
        rec.stop()


def test_wait_for_returns_once_the_pose_is_rendered() -> None:
    rec = Recorder()
    assert not rec.wait_for(5, 0.01)
    t = threading.Timer(0.05, lambda: rec.offer(7, 0.0, np.zeros(6), 0.0))
    t.start()
    assert rec.wait_for(5, 10.0)
    t.join()


class _Station:
    """What RecordService needs from the daemon: submit (recorded here) and object poses."""

    def __init__(self) -> None:
        self.submitted: list[dict[str, Any]] = []

    def submit(self, demo: Demonstration, kind: str, pose: Any, task: Any, *, source: str) -> Any:
        self.submitted.append({"demo": demo, "kind": kind, "pose": pose, "task": task, "source": source})
        return SimpleNamespace(job_id=f"job-{len(self.submitted)}")

    @staticmethod
    def object_pose(kind: str) -> np.ndarray:
        return np.array([0.1, 0.05, 0.035, 0.0, 0.0, 0.0])


def test_record_commands_start_stop_and_submit_a_job() -> None:
    station = _Station()
    rec = Recorder()
    service = RecordService(rec, station.submit, station.object_pose, TaskSettings())
    assert service.handle(RecordCommand("status").encode()).ok
    bad = service.handle(RecordCommand("stop").encode())
    assert not bad.ok and bad.error == "not recording"
    assert not service.handle(RecordCommand("start", object="box", task={"learner": "nope"}).encode()).ok
    started = service.handle(RecordCommand("start", object="box", task={"learner": "enac"}).encode())
    assert started.ok and started.recording and started.object == "box"
    demo = scripted_demo("box", [0.1, 0.05, 0.035, 0.0, 0.0, 0.0], rate=1000.0)
    for i, (t, p, g) in enumerate(zip(demo.times, demo.poses, demo.grip, strict=True)):
        rec.offer(i + 1, 100.0 + t, p, g)
    stopped = service.handle(RecordCommand("stop", last_seq=demo.times.size).encode())
    assert stopped.ok and stopped.job_id == "job-1" and stopped.samples == demo.times.size
    assert not stopped.recording and stopped.duration_s == pytest.approx(demo.duration)
    (job,) = station.submitted
    assert job["kind"] == "box" and job["source"] == "device" and job["task"].learner == "enac"
    np.testing.assert_allclose(job["pose"], station.object_pose("box"))
    recorded = job["demo"]
    assert recorded.times[1] == pytest.approx(0.01)  # the station's recording rate, 100 Hz
    np.testing.assert_allclose(recorded.poses, demo.poses[::10], atol=1e-9)
    np.testing.assert_allclose(recorded.grip, demo.grip[::10], atol=1e-9)
    assert service.handle(RecordCommand("cancel").encode()).ok
    assert service.last_job_id == "job-1"


def test_an_unusable_recording_is_refused_with_the_reason() -> None:
    station = _Station()
    rec = Recorder()

    def refuse(*args: Any, **kw: Any) -> Any:
        raise ValueError("the demonstration never closes the hand")

    service = RecordService(rec, refuse, station.object_pose, TaskSettings())
    service.handle(RecordCommand("start", object="box").encode())
    for i in range(50):
        rec.offer(i + 1, i * 0.01, np.zeros(6), 0.0)
    reply = service.handle(RecordCommand("stop").encode())
    assert not reply.ok and "never closes" in (reply.error or "")
    assert isinstance(RecordReply.decode(reply.encode()), RecordReply)


# ---------------------------------------------------------------------------------------------- end to end
PERCEPTION_ERROR = 0.015  # m: the avatar sees the box 1.5 cm off (small enough for the DMP alone to grasp)


def test_a_demonstration_recorded_from_the_device_stream_becomes_a_successful_job(tmp_path: Path) -> None:
    """The real daemons on ``lan``: the avatar perceives the box 1.5 cm from the scene's default; its
    WorldState reaches the input station and moves the haptic scene's box there; the scripted operator
    demonstrates against it through the device stream at 1 kHz between record start and stop; the
    recording becomes a job, which succeeds."""
    opts = RunOptions(
        "lan",
        workers=0,
        quiet=True,
        uncertainty=PERCEPTION_ERROR,
        avatar_extra={"pipeline": {"world_interval": 0.5}},
        keep=tmp_path / "run",
    )
    with Stack(opts) as stack:
        assert stack.layout is not None

        def world_seen() -> dict[str, Any] | None:
            dev = http_json("GET", f"{stack.input_url}/health")["device"]
            return dev if dev["world_seq"] is not None else None

        deadline = time.monotonic() + 60
        while (device := world_seen()) is None:
            assert time.monotonic() < deadline, "no WorldState reached the haptic scene"
            time.sleep(0.1)
        box = np.array(device["objects"]["box"])
        assert np.linalg.norm(box[:2] - OBJECTS["box"].default_pose[:2]) == pytest.approx(PERCEPTION_ERROR)

        demo = scripted_demo("box", box, rate=1000.0)
        with DeviceClient.connect(stack.layout.input_endpoint) as client:
            report = replay(client, demo, record="box")
        assert report.record is not None and report.record.ok, report.record
        assert report.record.samples >= report.answered > 0
        job_id = report.record.job_id
        assert job_id is not None

        view = stack.follow(job_id, timeout=120)
        assert view["result"]["state"] == "succeeded", view["result"]
        assert view["meta"]["source"] == "device"
        np.testing.assert_allclose(view["meta"]["object_pose"], box)
        avatar = stack.avatar_job(job_id)
        assert avatar["state"] == "succeeded" and avatar["summary"]["fingers"] >= 2
        health = http_json("GET", f"{stack.input_url}/health")
        assert health["device"]["recording"]["last_job_id"] == job_id
        assert not health["device"]["recording"]["recording"]
    assert stack.exit_codes == {"avatar": 0, "input": 0, "netem": 0}
