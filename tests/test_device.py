"""The device protocol: byte layouts, record commands, resampling, and a replay through a real haptic loop."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest

from common.scripted_operator import Demonstration, scripted_demo
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from input_station import device as dev
from input_station.config import DeviceSettings
from input_station.haptics import HapticService
from input_station.local_model import LocalModel
from input_station.recorder import Recorder


def test_keys_are_local_and_never_cross_the_link() -> None:
    from common import keys

    for key in (dev.POSE_KEY, dev.FORCE_KEY, dev.RECORD_KEY):
        assert key.startswith(keys.INPUT_LOCAL + "/")
        assert not keys.is_uplink(key) and not keys.is_downlink(key)
    assert dev.RECORD_KEY == "mmt/input/device/record"


def test_pose_layout_is_the_documented_72_bytes() -> None:
    pose = np.array([0.1, -0.2, 0.3, 0.01, -0.02, 3.1])
    data = dev.encode_pose(7, 12.5, pose, 0.25)
    assert len(data) == dev.POSE_SIZE == 72
    assert data[:2] == b"MP" and data[2] == 1 and data[3] == 0
    assert struct.unpack_from("<I", data, 4)[0] == 7
    assert struct.unpack_from("<d", data, 8)[0] == 12.5
    assert struct.unpack_from("<6d", data, 16) == tuple(pose)
    assert struct.unpack_from("<d", data, 64)[0] == 0.25
    back = dev.decode_pose(data)
    assert back.seq == 7 and back.stamp == 12.5 and back.grip == 0.25
    np.testing.assert_array_equal(back.pose, pose)


def test_force_layout_is_the_documented_124_bytes() -> None:
    fb = dev.ForceFeedback(
        seq=2**32 - 1,
        stamp=3.25,
        force=np.array([0.0, 1.5, 9.0]),
        normal=np.array([0.0, 0.0, 1.0]),
        depth=0.0045,
        proxy=np.array([0.1, 0.2, 0.008]),
        latency=1.2e-4,
        flags=dev.FLAG_CONTACT | dev.FLAG_RECORDING,
    )
    data = fb.encode()
    assert len(data) == dev.FORCE_SIZE == 124
    assert data[:2] == b"MF" and data[3] == 3
    assert struct.unpack_from("<3d", data, 16) == (0.0, 1.5, 9.0)
    assert struct.unpack_from("<d", data, 64)[0] == 0.0045
    assert struct.unpack_from("<d", data, 96)[0] == 1.2e-4
    assert data[104:] == bytes(20)
    back = dev.decode_force(data)
    assert back.seq == fb.seq and back.contact and back.recording and not back.grasping
    np.testing.assert_array_equal(back.force, fb.force)
    np.testing.assert_array_equal(back.proxy, fb.proxy)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\0" * 10, "72 bytes"),
        (b"XX" + dev.encode_pose(1, 0.0, np.zeros(6), 0.0)[2:], "magic"),
        (dev.encode_pose(1, 0.0, np.zeros(6), 0.0)[:2] + b"\x09" + bytes(69), "version"),
        (dev.encode_pose(1, math.nan, np.zeros(6), 0.0), "non-finite"),
        (dev.encode_pose(1, 0.0, np.array([0, 0, math.inf, 0, 0, 0]), 0.0), "non-finite"),
    ],
)
def test_bad_pose_samples_are_refused(data: bytes, match: str) -> None:
    with pytest.raises(dev.DeviceProtocolError, match=match):
        dev.decode_pose(data)


def test_grip_is_clipped_into_its_range() -> None:
    assert dev.decode_pose(dev.encode_pose(1, 0.0, np.zeros(6), 1.7)).grip == 1.0
    assert dev.decode_pose(dev.encode_pose(1, 0.0, np.zeros(6), -0.2)).grip == 0.0


def test_record_commands_round_trip_and_bad_ones_say_why() -> None:
    cmd = dev.RecordCommand("start", object="cylinder", rate=200.0, task={"learner": "power"})
    assert dev.RecordCommand.decode(cmd.encode()) == cmd
    stop = dev.RecordCommand("stop", last_seq=41)
    assert dev.RecordCommand.decode(stop.encode()).last_seq == 41
    assert dev.RecordCommand.decode(b"").action == "status"
    for payload, match in (
        (b"\xc1", "msgpack"),
        (msgpack.packb([1, 2]), "map"),
        (msgpack.packb({"action": "explode"}), "one of"),
        (msgpack.packb({"action": "start", "rate": "fast"}), "number"),
        (msgpack.packb({"action": "stop", "last_seq": 1.5}), "integer"),
        (msgpack.packb({"action": "start", "object": 3}), "string"),
    ):
        with pytest.raises(dev.DeviceProtocolError, match=match):
            dev.RecordCommand.decode(payload)
    reply = dev.RecordReply(ok=True, recording=False, samples=3, duration_s=0.5, object="box", job_id="j")
    assert dev.RecordReply.decode(reply.encode()) == reply


def test_resample_demo_keeps_the_path_and_unwraps_angles() -> None:
    t = np.array([0.0, 0.5, 1.0])
    poses = np.zeros((3, 6))
    poses[:, 0] = [0.0, 0.1, 0.2]
    poses[:, 5] = [3.0, -3.1, -2.9]  # crosses ±π
    demo = Demonstration(times=t, poses=poses, grip=np.array([0.0, 0.5, 1.0]))
    out = dev.resample_demo(demo, 10.0)
    assert out.times.shape == (11,)
    np.testing.assert_allclose(out.times, np.arange(11) / 10.0)
    np.testing.assert_allclose(out.poses[:, 0], np.linspace(0.0, 0.2, 11))
    assert np.all(np.abs(np.diff(out.poses[:, 5])) < 0.1)  # through π, not back across the circle
    np.testing.assert_allclose(out.grip, np.linspace(0.0, 1.0, 11))


@pytest.fixture
def station() -> Iterator[tuple[str, HapticService]]:
    """A real haptic loop in its own Zenoh session (the station's), listening on a free loopback port."""
    endpoint = free_loopback_endpoint()
    session = open_session(ZenohSettings(listen=[endpoint]))
    service = HapticService(DeviceSettings(), LocalModel(), Recorder()).start(session)
    try:
        yield endpoint, service
    finally:
        service.close()
        session.close()


def test_a_replay_is_answered_pose_by_pose_with_the_same_seq(station: tuple[str, HapticService]) -> None:
    endpoint, service = station
    demo = scripted_demo("box", rate=1000.0)
    short = Demonstration(times=demo.times[:300], poses=demo.poses[:300], grip=demo.grip[:300])
    with dev.DeviceClient.connect(endpoint) as client:
        report = dev.replay(client, short)
        assert report.sent + report.late == 300 and report.sent > 0 and report.record is None
        assert report.answered > 0  # poses overwritten before the loop took them get no answer
        assert report.round_trip_p50_ms is not None
        last = client.latest
    assert last is not None and last.seq == client.seq  # the newest pose is always answered
    assert not last.contact and np.all(last.force == 0.0)  # the scripted reach is in free space
    np.testing.assert_allclose(last.proxy, short.poses[-1, :3])
    snap = service.snapshot()
    assert snap["counters"]["poses"] >= report.answered
    assert snap["latency"]["count"] == snap["counters"]["poses"]


def test_a_device_pressing_into_the_table_feels_it(station: tuple[str, HapticService]) -> None:
    endpoint, _ = station
    with dev.DeviceClient.connect(endpoint) as client:
        client.wait_ready([-0.25, -0.15, 0.30, 0.0, 0.0, 0.0])
        seq = client.send([-0.25, -0.15, 0.003, 0.0, 0.0, 0.0], 0.0)
        deadline = time.monotonic() + 10.0
        while (fb := client.latest) is None or fb.seq < seq:
            assert time.monotonic() < deadline, "no answer to the pressing pose"
            time.sleep(0.005)
    assert fb.contact and fb.force[2] > 0 and abs(fb.force[0]) < 1e-9
    np.testing.assert_allclose(fb.normal, [0.0, 0.0, 1.0], atol=1e-6)
    assert fb.proxy[2] > 0.003 and fb.depth == pytest.approx(fb.proxy[2] - 0.003)


def test_replay_refuses_a_bad_speed() -> None:
    class NoClient:
        pass

    with pytest.raises(ValueError, match="speed"):
        dev.replay(NoClient(), scripted_demo("box"), speed=0.0)  # type: ignore[arg-type]


def test_the_cli_replays_a_file_and_reports(
    station: tuple[str, HapticService], tmp_path: object, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    from pathlib import Path

    from input_station.demo_files import to_csv

    endpoint, _ = station
    demo = scripted_demo("box", rate=100.0)
    path = Path(str(tmp_path)) / "demo.csv"
    path.write_text(to_csv(Demonstration(demo.times[:50], demo.poses[:50], demo.grip[:50])))
    assert dev.main(["replay", str(path), "--connect", endpoint, "--speed", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["sent"] + out["late"] == 50 and out["answered"] >= 1 and out["record"] is None
    assert dev.main(["replay", str(tmp_path) + "/missing.csv", "--connect", endpoint]) == 2


def _may_use_realtime() -> bool:
    """Whether a process here may take the real-time scheduler (root with CAP_SYS_NICE, or an rtprio
    limit): a child tries it."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(10))"
    return subprocess.run([sys.executable, "-c", probe], check=False, capture_output=True).returncode == 0


@pytest.mark.parametrize("priority", [10, 0])
def test_the_haptic_process_answers_under_the_scheduler_it_reports(priority: int) -> None:
    """The loop in its own process (``device.process``) answers a device pressing into the table, and runs
    under the real-time round-robin scheduler at the configured priority where the machine allows it (as
    the kernel sees the process, not only as it says), under the ordinary one with priority 0."""
    from input_station.haptic_process import HapticProcess

    endpoint = free_loopback_endpoint()
    session = open_session(ZenohSettings(listen=[endpoint]))
    settings = DeviceSettings(realtime_priority=priority)
    loop = HapticProcess(settings, LocalModel(), Recorder(), endpoint=endpoint)
    try:
        loop.start(session)
        assert loop.wait_ready(120), "the haptic process never started"
        pid = loop.pid
        assert pid is not None and pid != os.getpid()
        with dev.DeviceClient.connect(endpoint) as client:
            client.wait_ready([-0.25, -0.15, 0.30, 0.0, 0.0, 0.0])
            seq = client.send([-0.25, -0.15, 0.003, 0.0, 0.0, 0.0], 0.0)
            deadline = time.monotonic() + 10.0
            while (fb := client.latest) is None or fb.seq < seq:
                assert time.monotonic() < deadline, "no answer to the pressing pose"
                time.sleep(0.005)
            assert fb.contact and fb.force[2] > 0
            deadline = time.monotonic() + 10.0
            while "sched" not in loop.snapshot()["loop"]:  # the child reports once a second
                assert time.monotonic() < deadline, "the haptic process never reported its loop"
                time.sleep(0.05)
        sched = loop.snapshot()["loop"]["sched"]
        policy = os.sched_getscheduler(pid)
        if priority and _may_use_realtime():
            assert sched == f"rr:{priority}" and policy == os.SCHED_RR
            assert os.sched_getparam(pid).sched_priority == priority
        elif priority:
            assert sched.startswith("other (") and policy == os.SCHED_OTHER  # says why not
        else:
            assert sched == "other" and policy == os.SCHED_OTHER
    finally:
        loop.close()
        session.close()
    assert loop._proc is not None and not loop._proc.is_alive()
