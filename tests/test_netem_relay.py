"""The relay between two real Zenoh domains on loopback: delays, direction, isolation, loss, stats, and
the daemon's clean stop on SIGTERM.

Each domain is a "station" session listening on a free 127.0.0.1 port; the relay connects to both.
Nothing here sleeps to wait: publishers wait for matching subscribers, and a negative ("X did not
cross") is checked after a later marker that travels the same path has arrived.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import zenoh

from common import keys
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session, wait_matching
from netem.config import RelayConfig
from netem.relay import Relay
from netem.scenario import BernoulliSpec, LinkSpec, RuleSpec, Scenario

if TYPE_CHECKING:
    from tests.conftest import DaemonLauncher, DaemonProcess

ROOT = Path(__file__).resolve().parents[1]
UP_DELAY = 0.2
DOWN_DELAY = 0.1
LATE = 0.5  # generous: on a shared machine CPUs vanish for 100 ms at times; never early, though
JOB = "6f1c1c3e-8c55-4a8e-9a59-0d5b8e3f3b21"


@dataclass(frozen=True)
class Got:
    t: float
    key: str
    payload: bytes
    encoding: str
    attachment: bytes | None


class Inbox:
    """Samples received by a subscriber callback, with a way to wait for one."""

    def __init__(self) -> None:
        self.items: list[Got] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        got = Got(
            time.monotonic(),
            str(sample.key_expr),
            sample.payload.to_bytes(),
            str(sample.encoding),
            None if sample.attachment is None else sample.attachment.to_bytes(),
        )
        with self._cond:
            self.items.append(got)
            self._cond.notify_all()

    def wait_for(self, pred: Callable[[Got], bool], timeout: float = 10.0) -> Got:
        with self._cond:
            ok = self._cond.wait_for(lambda: any(pred(g) for g in self.items), timeout)
            assert ok, f"nothing matching arrived within {timeout} s; got {[g.key for g in self.items]}"
            return next(g for g in self.items if pred(g))

    def has(self, key: str, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(g.key == key for g in self.items), timeout)

    def wait_any(self, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: bool(self.items), timeout)

    def seen(self) -> list[str]:
        with self._cond:
            return [g.key for g in self.items]


@dataclass
class Sites:
    input: zenoh.Session
    avatar: zenoh.Session
    at_input: Inbox  # everything under mmt/** seen by an input-side subscriber
    at_avatar: Inbox
    relay: Relay

    def publisher(self, side: str, key: str) -> zenoh.Publisher:
        """A publisher whose samples the relay (or the far side) is known to receive."""
        session = self.input if side == "input" else self.avatar
        pub = session.declare_publisher(key)
        assert wait_matching(pub, 10.0)
        return pub


def _until_crossed(session: zenoh.Session, far: Inbox, key: str, timeout: float = 60.0) -> None:
    """Publish on ``key`` every half second until the far side's inbox has it."""
    deadline = time.monotonic() + timeout
    while True:
        session.put(key, b"ready")
        if far.has(key, 0.5):
            return
        assert time.monotonic() < deadline, f"{key} never crossed the relay within {timeout} s"


@pytest.fixture(scope="module")
def sites() -> Iterator[Sites]:
    e_in, e_av = free_loopback_endpoint(), free_loopback_endpoint()
    inp = open_session(ZenohSettings(listen=[e_in]))
    ava = open_session(ZenohSettings(listen=[e_av]))
    at_input, at_avatar = Inbox(), Inbox()
    subs = [inp.declare_subscriber("mmt/**", at_input), ava.declare_subscriber("mmt/**", at_avatar)]
    total_loss = LinkSpec(delay=UP_DELAY, loss=BernoulliSpec(model="bernoulli", probability=1.0))
    scenario = Scenario(
        name="test",
        link=LinkSpec(delay=UP_DELAY),
        rules=[
            RuleSpec(key="mmt/up/lossy/**", link=total_loss),
            RuleSpec(key="mmt/down/**", link=LinkSpec(delay=DOWN_DELAY)),
        ],
    )
    config = RelayConfig(input=ZenohSettings(connect=[e_in]), avatar=ZenohSettings(connect=[e_av]), seed=3)
    relay = Relay(config, scenario).start()
    try:
        assert relay.wait_far_side("up", 10.0) and relay.wait_far_side("down", 10.0)
        # A station's publisher matches its own session's subscriber at once, so matching alone does not
        # say the relay's subscriber is known on the near side: on a loaded machine the first sample of a
        # test went to the local subscriber only. Ping each direction until it crosses.
        _until_crossed(inp, at_avatar, "mmt/up/ready")
        _until_crossed(ava, at_input, "mmt/down/ready")
        yield Sites(inp, ava, at_input, at_avatar, relay)
    finally:
        relay.close()
        for s in subs:
            s.undeclare()
        inp.close()
        ava.close()


def test_uplink_sample_arrives_after_the_delay_intact(sites: Sites) -> None:
    key = keys.job_request(JOB)
    pub = sites.publisher("input", key)
    sent = time.monotonic()
    pub.put(
        b"\x81\xa1k\x01", encoding=zenoh.Encoding("application/msgpack;JobRequest"), attachment=b"custody-1"
    )
    got = sites.at_avatar.wait_for(lambda g: g.key == key)
    assert UP_DELAY - 0.005 <= got.t - sent <= UP_DELAY + LATE
    assert got.payload == b"\x81\xa1k\x01"
    assert got.encoding == "application/msgpack;JobRequest"
    assert got.attachment == b"custody-1"


def test_local_keys_do_not_cross(sites: Sites) -> None:
    local = sites.publisher("input", keys.DEVICE_POSE)  # matched by the input station's own subscriber
    local.put(b"pose")
    sites.input.put("mmt/avatar/farm/x", b"wrong side, still local")
    sites.avatar.put(keys.local("avatar", "farm", "worker-0"), b"farm")
    sites.avatar.put("mmt/up/jobs/from-the-wrong-side", b"avatar publishing on an uplink key")
    marker_up = "mmt/up/marker/local"
    sites.publisher("input", marker_up).put(b"after")
    marker_down = "mmt/down/marker/local"
    sites.publisher("avatar", marker_down).put(b"after")
    sites.at_avatar.wait_for(lambda g: g.key == marker_up)  # anything forwarded before it is here by now
    sites.at_input.wait_for(lambda g: g.key == marker_down)
    assert keys.DEVICE_POSE not in sites.at_avatar.seen()
    assert "mmt/avatar/farm/x" not in sites.at_avatar.seen()
    assert keys.local("avatar", "farm", "worker-0") not in sites.at_input.seen()
    assert "mmt/up/jobs/from-the-wrong-side" not in sites.at_input.seen()


def test_downlink_goes_the_other_way(sites: Sites) -> None:
    key = keys.job_status(JOB)
    pub = sites.publisher("avatar", key)
    sent = time.monotonic()
    pub.put(b"status", encoding=zenoh.Encoding("application/msgpack;JobStatus"))
    got = sites.at_input.wait_for(lambda g: g.key == key)
    assert DOWN_DELAY - 0.005 <= got.t - sent <= DOWN_DELAY + LATE
    assert got.payload == b"status"


def test_total_loss_delivers_nothing(sites: Sites) -> None:
    before = sites.relay.stats()["up"]["dropped_by"].get("loss", 0)
    lossy = sites.publisher("input", "mmt/up/lossy/x")
    for i in range(20):
        lossy.put(f"lost {i}".encode())
    marker = "mmt/up/marker/loss"
    sites.publisher("input", marker).put(b"after")
    sites.at_avatar.wait_for(lambda g: g.key == marker)
    assert "mmt/up/lossy/x" not in sites.at_avatar.seen()
    assert sites.relay.stats()["up"]["dropped_by"]["loss"] - before == 20


def test_stats_answer_on_both_sides(sites: Sites) -> None:
    key = "mmt/up/marker/stats"
    sites.publisher("input", key).put(b"count me")
    sites.at_avatar.wait_for(lambda g: g.key == key)
    for session in (sites.input, sites.avatar):
        replies = [r.ok for r in session.get(keys.NETEM_STATS, timeout=5.0) if r.ok is not None]
        assert len(replies) == 1
        stats = json.loads(replies[0].payload.to_bytes())
        assert stats["scenario"] == "test" and stats["seed"] == 3
        assert stats["up"]["delivered"] >= 1 and stats["up"]["far_side_subscribers"] is True
        assert (
            stats["up"]["received"]
            == stats["up"]["delivered"] + stats["up"]["dropped"] + stats["up"]["in_flight"]
        )
        assert stats["up"]["delay"]["min"] >= UP_DELAY - 0.001
        assert stats["up"]["unheard"] == 0


def test_relay_started_first_connects_later_and_after_a_station_restart() -> None:
    e_in, e_av = free_loopback_endpoint(), free_loopback_endpoint()
    config = RelayConfig(input=ZenohSettings(connect=[e_in]), avatar=ZenohSettings(connect=[e_av]))
    relay = Relay(config, Scenario(name="late", link=LinkSpec(delay=0.01))).start()  # no station up yet
    inp = open_session(ZenohSettings(listen=[e_in]))
    ava = open_session(ZenohSettings(listen=[e_av]))
    try:
        for round_ in range(2):
            inbox = Inbox()
            ava.declare_subscriber(keys.UP_ALL, inbox)
            assert relay.wait_far_side("up", 20.0), (
                f"round {round_}: the relay never saw the avatar's subscriber"
            )
            pub = inp.declare_publisher(keys.heartbeat_up())
            assert wait_matching(pub, 20.0)
            # Matching may still reflect the avatar before its restart for a moment: re-send until it lands.
            payload = f"round {round_}".encode()
            deadline = time.monotonic() + 20.0
            while not inbox.seen():
                assert time.monotonic() < deadline, f"round {round_}: nothing crossed"
                pub.put(payload)
                inbox.wait_any(0.2)
            assert inbox.items[0].payload == payload
            ava.close()  # the avatar station restarts on the same endpoint
            ava = open_session(ZenohSettings(listen=[e_av]))
    finally:
        relay.close()
        inp.close()
        ava.close()


# ---------------------------------------------------------------------------------------------- the daemon
def _wait_for_stats(session: zenoh.Session, proc: DaemonProcess, timeout: float) -> dict:
    """Ask for the relay's stats until it answers (each query itself waits up to 1 s)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.alive(), proc.tail()
        for reply in session.get(keys.NETEM_STATS, timeout=1.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("the relay never answered on mmt/netem/stats")


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_daemon_relays_and_stops_cleanly(
    tmp_path: Path, stop_signal: signal.Signals, daemon_process: DaemonLauncher
) -> None:
    e_in, e_av = free_loopback_endpoint(), free_loopback_endpoint()
    inp = open_session(ZenohSettings(listen=[e_in]))
    ava = open_session(ZenohSettings(listen=[e_av]))
    inbox = Inbox()
    ava.declare_subscriber(keys.UP_ALL, inbox)
    cfg = tmp_path / "relay.toml"
    stats_file = tmp_path / "stats.json"
    cfg.write_text(
        f'seed = 1\nstats_file = "{stats_file}"\nstats_interval = 60\n'
        f'[input]\nconnect = ["{e_in}"]\n[avatar]\nconnect = ["{e_av}"]\n'
    )
    launched = time.monotonic()
    proc = daemon_process("netem", "--scenario", "lan", "--config", str(cfg))
    try:
        stats = _wait_for_stats(inp, proc, timeout=30.0)
        assert stats["scenario"] == "lan"
        pub = inp.declare_publisher(keys.heartbeat_up())
        assert wait_matching(pub, 10.0)
        pub.put(b"beat")
        assert inbox.wait_for(lambda g: g.key == keys.heartbeat_up()).payload == b"beat"
        proc.proc.send_signal(stop_signal)
        assert proc.wait(timeout=20.0) == 0, proc.text()
        assert "relay closed" in proc.text()
        final = json.loads(stats_file.read_text())
        assert final["up"]["delivered"] == 1 and final["up"]["unheard"] == 0
        # the final stats, written after close, keep the relay's uptime (found: 0.0 in every report)
        assert 0.0 < final["uptime"] <= time.monotonic() - launched
    finally:
        inp.close()
        ava.close()


def test_daemon_refuses_a_bad_config_naming_the_field(tmp_path: Path) -> None:
    cfg = tmp_path / "relay.toml"
    cfg.write_text("stats_interval = -5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "netem", "--config", str(cfg)],
        cwd=ROOT,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
        capture_output=True,
        timeout=30.0,
    )
    assert proc.returncode == 2
    assert b"stats_interval" in proc.stderr
