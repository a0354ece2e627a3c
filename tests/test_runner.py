"""The shared daemon machinery: supervised threads, timers, closing within a time, decode-and-validate,
dispatch on the parsed key, and the process life (signals, exit codes) in real child processes."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from common import codec, keys
from common.messages import Heartbeat, JobCancel, JobRequest
from common.runner import Supervisor, Timers, close_within
from common.station import Decoded, Refusal, decode_sample
from common.transport import Received
from common.zenoh_config import ZenohSettings, free_loopback_endpoint
from input_station.config import InputConfig, InputHttp
from input_station.daemon import InputDaemon
from input_station.scenario import http_json

if TYPE_CHECKING:
    from tests.conftest import DaemonLauncher

JOB = "0b9a3c2e-7d4f-4a51-9c3e-2f6b8d1e4a70"
MAX = codec.DEFAULT_MAX_SIZE


# ---------------------------------------------------------------------------------------------- supervisor
def test_a_failing_thread_is_restarted_and_its_failures_are_reported() -> None:
    stop = threading.Event()
    calls: list[int] = []
    running = threading.Event()

    def flaky() -> None:
        calls.append(1)
        if len(calls) <= 2:
            raise RuntimeError(f"failure {len(calls)}")
        running.set()
        stop.wait()

    sup = Supervisor(stop, owner="test", restart_delay=0.0, max_failures=5)
    sup.spawn("flaky", flaky)
    assert running.wait(10.0)
    state = sup.snapshot()["flaky"]
    assert state == {"alive": True, "restarts": 2, "last_error": "RuntimeError: failure 2"}
    assert sup.failure is None and not stop.is_set()
    stop.set()
    assert sup.join(5.0) == []


def test_a_thread_that_keeps_failing_is_given_up_and_stops_the_daemon() -> None:
    stop = threading.Event()

    def broken() -> None:
        raise ValueError("always")

    sup = Supervisor(stop, owner="test", restart_delay=0.0, max_failures=3, window=60.0)
    sup.spawn("broken", broken)
    assert stop.wait(10.0), "the supervisor never gave up"
    assert sup.failure is not None
    assert "broken thread failed 3 times" in sup.failure and "ValueError: always" in sup.failure
    assert sup.join(5.0) == []
    assert sup.snapshot()["broken"]["alive"] is False


def test_failures_spread_beyond_the_window_do_not_add_up() -> None:
    stop = threading.Event()
    now = [0.0]
    calls: list[int] = []
    done = threading.Event()

    def sometimes() -> None:
        calls.append(1)
        now[0] += 100.0  # each failure a window after the last
        if len(calls) < 6:
            raise RuntimeError("again")
        done.set()
        stop.wait()

    sup = Supervisor(stop, owner="test", restart_delay=0.0, max_failures=2, window=60.0, clock=lambda: now[0])
    sup.spawn("sometimes", sometimes)
    assert done.wait(10.0)
    assert sup.failure is None and sup.snapshot()["sometimes"]["restarts"] == 5
    stop.set()
    sup.join(5.0)


def _exits() -> None:
    raise SystemExit(3)


def test_a_thread_that_ends_or_dies_while_the_daemon_runs_is_a_failure() -> None:
    targets: list[tuple[Callable[[], None], str]] = [
        (lambda: None, "ended while the daemon was running"),
        (_exits, "died (SystemExit: 3)"),
    ]
    for target, words in targets:
        stop = threading.Event()
        sup = Supervisor(stop, owner="test")
        sup.spawn("quitter", target)
        assert stop.wait(10.0)
        assert sup.failure is not None and words in sup.failure, sup.failure
        sup.join(5.0)


def test_join_names_the_threads_that_do_not_stop() -> None:
    stop, release = threading.Event(), threading.Event()
    sup = Supervisor(stop, owner="test")

    def stubborn() -> None:
        release.wait(30.0)

    sup.spawn("stubborn", stubborn)
    stop.set()
    assert sup.join(0.2) == ["stubborn"]
    release.set()
    assert sup.join(5.0) == []


def test_supervisor_refuses_nonsense_settings() -> None:
    with pytest.raises(ValueError, match="max_failures"):
        Supervisor(threading.Event(), max_failures=0)


# ---------------------------------------------------------------------------------------------- timers
def test_timers_run_each_duty_on_its_interval_first_at_once_or_after_one_interval() -> None:
    stop = threading.Event()
    now = [0.0]
    every3: list[float] = []
    after4: list[float] = []

    def tick() -> None:
        now[0] += 1.0
        if now[0] >= 12:
            stop.set()

    timers = Timers(clock=lambda: now[0])
    timers.every(3.0, lambda: every3.append(now[0]))
    timers.every(4.0, lambda: after4.append(now[0]), at_once=False)
    timers.every(0.0, tick)
    timers.run(stop, tick=0.0)
    assert every3 == [0.0, 3.0, 6.0, 9.0]
    assert after4 == [4.0, 8.0]


def test_a_duty_that_raises_ends_the_timer_run() -> None:
    def broken() -> None:
        raise ZeroDivisionError("a duty failed")

    timers = Timers()
    timers.every(0.0, broken)
    with pytest.raises(ZeroDivisionError):
        timers.run(threading.Event(), tick=0.0)
    with pytest.raises(ValueError, match="interval"):
        timers.every(-1.0, lambda: None)


# ---------------------------------------------------------------------------------------------- closing
def test_close_within_gives_up_on_a_blocking_close_and_logs_a_failing_one(
    caplog: pytest.LogCaptureFixture,
) -> None:
    release = threading.Event()
    t0 = time.monotonic()
    assert close_within(release.wait, 0.2, "the blocked thing") is False
    assert time.monotonic() - t0 < 5.0
    assert "the blocked thing did not close within 0.2 s" in caplog.text
    release.set()

    def failing() -> None:
        raise OSError("gone")

    with caplog.at_level(logging.ERROR):
        assert close_within(failing, 5.0, "the failing thing") is True
    assert "closing the failing thing failed" in caplog.text
    closed: list[int] = []
    assert close_within(lambda: closed.append(1), 5.0, "the good thing") is True and closed == [1]


# ---------------------------------------------------------------------------------------------- validation
def test_decode_sample_refuses_each_way_a_sample_can_be_wrong() -> None:
    cancel = codec.encode(JobCancel(job_id=JOB, reason="x"))
    got = decode_sample(keys.job_cancel(JOB), cancel, JobCancel, max_size=MAX)
    assert isinstance(got, Decoded) and got.message.job_id == JOB and got.link.kind == keys.Kind.JOB_CANCEL

    def refused(key: str, payload: bytes, expect: Any, **kw: Any) -> Refusal:
        out = decode_sample(key, payload, expect, max_size=MAX, **kw)
        assert isinstance(out, Refusal), out
        return out

    bad_key = refused("mmt/up/cancel/not-a-uuid", cancel, JobCancel)
    assert (bad_key.job_id, bad_key.reason) == (None, "bad_key") and bad_key.message.startswith("JobCancel: ")
    other_kind = refused(keys.job_cancel(JOB), cancel, JobRequest, kind=keys.Kind.JOB_REQUEST)
    assert (other_kind.job_id, other_kind.reason) == (None, "bad_key")
    garbage = refused(keys.job_cancel(JOB), b"\xc1 not msgpack", JobCancel)
    assert garbage.job_id == JOB and garbage.reason == codec.Reason.MALFORMED.value
    wrong_type = refused(
        keys.job_cancel(JOB), codec.encode(Heartbeat(sender="input", seq=1, expected_delay=0.0)), JobCancel
    )
    assert wrong_type.reason == codec.Reason.UNEXPECTED_TYPE.value
    other = keys.new_job_id()
    mismatch = refused(keys.job_cancel(other), cancel, JobCancel)
    assert (mismatch.job_id, mismatch.reason) == (other, "id_mismatch") and JOB in mismatch.message
    beat = codec.encode(Heartbeat(sender="mars", seq=1, expected_delay=0.0))
    site = refused(keys.heartbeat_up("input"), beat, Heartbeat)
    assert (site.job_id, site.reason) == (None, "id_mismatch") and "'mars'" in site.message
    small = decode_sample(keys.job_cancel(JOB), cancel, JobCancel, max_size=8)
    assert isinstance(small, Refusal) and small.reason == codec.Reason.TOO_LARGE.value


def test_every_kind_has_one_pattern_that_covers_its_keys_and_no_others() -> None:
    built = {
        keys.Kind.JOB_REQUEST: keys.job_request(JOB),
        keys.Kind.JOB_CANCEL: keys.job_cancel(JOB),
        keys.Kind.RESULT_ACK: keys.result_ack(JOB),
        keys.Kind.HEARTBEAT_UP: keys.heartbeat_up(),
        keys.Kind.JOB_ACK: keys.job_ack(JOB),
        keys.Kind.JOB_STATUS: keys.job_status(JOB),
        keys.Kind.JOB_RESULT: keys.job_result(JOB),
        keys.Kind.WORLD: keys.world(),
        keys.Kind.HEARTBEAT_DOWN: keys.heartbeat_down(),
    }
    assert set(built) == set(keys.Kind) == set(keys.PATTERN)
    for kind, key in built.items():
        assert keys.parse(key).kind == kind
        assert [k for k, p in keys.PATTERN.items() if keys.key_matches(p, key)] == [kind], key


def test_the_input_station_dispatches_on_the_parsed_key(tmp_path: Path) -> None:
    """A malformed key under one of its routes is refused (counted); a well-formed key of a kind it has
    no route for (an uplink job request) is not its business and changes nothing."""
    daemon = InputDaemon(InputConfig(store=tmp_path / "input.sqlite"))
    try:
        status = b"anything"
        daemon._handle(Received("mmt/down/jobs/NOT-A-UUID/status", status, len(status)))
        assert daemon.counters["bad_downlink"] == 1
        before = dict(daemon.counters)
        request = codec.encode(JobCancel(job_id=JOB))
        for key in (keys.job_cancel(JOB), "mmt/down/jobs/" + JOB + "/other", "mmt/up/jobs/NOT-A-UUID"):
            daemon._handle(Received(key, request, len(request)))
        assert daemon.counters == before
    finally:
        daemon.close()


# ---------------------------------------------------------------------------------------------- a station
def test_a_station_whose_timer_thread_keeps_failing_stops_itself_and_says_why(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    """The input station on loopback; its job store is closed under it, so every heartbeat fails: the
    timer thread is restarted, then given up on; /health says ``failed`` and why."""
    port = free_port()
    config = InputConfig(
        store=tmp_path / "input.sqlite",
        zenoh=ZenohSettings(listen=[free_loopback_endpoint()]),
        http=InputHttp(port=port),
    )
    daemon = InputDaemon(config).start()
    try:
        health = http_json("GET", f"http://127.0.0.1:{port}/health")
        assert health["status"] == "ok" and health["threads"]["failure"] is None
        assert health["threads"]["timers"]["alive"] and health["threads"]["intake"]["alive"]
        daemon.store.close()
        assert daemon.stop_event.wait(30.0), "the station kept running without its timers"
        health = http_json("GET", f"http://127.0.0.1:{port}/health")
        assert health["status"] == "failed"
        assert "timers thread failed 5 times" in health["threads"]["failure"], health["threads"]
        assert "closed database" in health["threads"]["timers"]["last_error"]
        assert daemon.failure == health["threads"]["failure"]
    finally:
        daemon.close()


# ---------------------------------------------------------------------------------------------- the process
def _wait_for(path: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.02)


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_daemon_stops_cleanly_on_the_first_signal_and_at_once_on_the_second(
    tmp_path: Path, daemon_process: DaemonLauncher, stop_signal: signal.Signals
) -> None:
    ok = tmp_path / "ok"
    ok.mkdir()
    proc = daemon_process("tests.daemon_toy", "--folder", str(ok))
    _wait_for(ok / "ready")
    proc.proc.send_signal(stop_signal)
    assert proc.wait(30.0) == 0, proc.tail()
    assert (ok / "closing").exists()
    stuck = tmp_path / "stuck"
    stuck.mkdir()
    proc = daemon_process("tests.daemon_toy", "--folder", str(stuck), "--mode", "stuck")
    _wait_for(stuck / "ready")
    proc.proc.send_signal(stop_signal)
    _wait_for(stuck / "closing")
    proc.proc.send_signal(signal.SIGTERM)
    assert proc.wait(30.0) == 128 + signal.SIGTERM, proc.tail()


def test_a_daemon_whose_thread_keeps_failing_exits_1_naming_it(
    tmp_path: Path, daemon_process: DaemonLauncher
) -> None:
    proc = daemon_process("tests.daemon_toy", "--folder", str(tmp_path), "--mode", "failing")
    assert proc.wait(60.0) == 1, proc.tail()
    text = proc.text()
    assert "toy stopped itself: the worker thread failed 3 times" in text, text
    assert "RuntimeError: broken on purpose" in text and (tmp_path / "closing").exists()


def test_a_daemon_with_bad_settings_exits_2_with_the_reason(
    tmp_path: Path, daemon_process: DaemonLauncher
) -> None:
    proc = daemon_process("tests.daemon_toy", "--folder", str(tmp_path / "missing"))
    assert proc.wait(60.0) == 2
    assert "toy: --folder" in proc.text() and "not a folder" in proc.text()
