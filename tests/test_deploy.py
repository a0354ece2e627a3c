"""The files in deploy/: validated as they are, and run for real where that can be done on loopback.

- The router configs load in Zenoh, say what docs/architecture.md#deploy-layouts asks (TLS only, mutual
  authentication, name
  verification, scouting off, timeouts from the stated one-way delay D) and carry exactly the ACL that
  ``site_access_control`` builds, which ``tests/test_security.py`` shows working.
- Run as processes (``python -m common.zenoh_router``) with certificates from ``deploy/make-certs.sh`` and the
  stations' ``[zenoh]`` tables from ``deploy/config/*.toml`` (host-specific paths and names substituted),
  the two routers link and carry each direction, and refuse the wrong one.
- The daemons' TOML examples validate against their pydantic models; the systemd units have what they
  need (and ``systemd-analyze verify`` finds nothing, where it exists); ``tc-netem.sh`` turns scenarios
  into the right netem arguments and refuses clearly without ``tc`` or the netem qdisc. It is only ever run
  with a stand-in ``tc`` here: a real one would change this host's interfaces.
- ``slow``: through a TCP proxy that delays every byte by D each way, the TLS router link comes up with
  the timeouts derived from D, and not with stale ones.
"""

from __future__ import annotations

import asyncio
import configparser
import json
import os
import re
import shutil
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

from avatar_station.config import ROBOT_ENDPOINT, AvatarConfig, RobotDriverConfig
from common import keys
from common.settings import SettingsError, load_toml
from common.zenoh_config import (
    ZenohSettings,
    free_loopback_endpoint,
    link_timeouts,
    open_session,
    site_access_control,
    wait_matching,
)
from input_station.config import InputConfig
from netem.config import RelayConfig
from netem.scenario import load_scenario

if TYPE_CHECKING:
    from tests.conftest import DaemonLauncher, DaemonProcess

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ROUTERS = {
    "input": DEPLOY / "zenoh" / "input-router.json5",
    "avatar": DEPLOY / "zenoh" / "avatar-router.json5",
}
DaemonConfig = AvatarConfig | InputConfig | RelayConfig
CONFIGS: dict[str, tuple[Path, type[DaemonConfig]]] = {
    "avatar-station": (DEPLOY / "config" / "avatar-station.toml", AvatarConfig),
    "input-station": (DEPLOY / "config" / "input-station.toml", InputConfig),
    "netem": (DEPLOY / "config" / "netem.toml", RelayConfig),
}
UNITS = {
    "mmt-input-router": "common.zenoh_router",
    "mmt-avatar-router": "common.zenoh_router",
    "mmt-input-station": "input-station",
    "mmt-avatar-station": "avatar-station",
    "mmt-netem": "netem",
    "mmt-robot": "mmt-robot",
}
HOSTS = {"input": "input.mmt.example", "avatar": "avatar.mmt.example"}
OPENSSL = shutil.which("openssl")
needs_openssl = pytest.mark.skipif(OPENSSL is None, reason="the openssl command line tool is needed")


def stated_delay(text: str) -> float:
    """The one-way delay D a router config says its timeouts are for (``D = 1.35 s``)."""
    m = re.search(r"\bD = ([0-9]+(?:\.[0-9]+)?) s\b", text)
    assert m, "a router config must state the delay D its timeouts are derived from"
    return float(m[1])


def poll(predicate: Callable[[], object], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


# ----------------------------------------------------------------------------------------------- substitution
@dataclass(frozen=True)
class Hosts:
    """Where the deploy files' hosts and folders are in this test: loopback ports and temporary folders."""

    certs: Path
    state: Path
    ports: dict[str, int]  # site -> its router's TLS port

    def endpoint(self, site: str) -> str:
        return f"tls/localhost:{self.ports[site]}"

    def apply(self, text: str, site: str | None = None) -> str:
        text = text.replace("/etc/mmt/tls/", f"{self.certs}/")
        text = re.sub(r"/var/lib/(mmt-[a-z-]+)/", lambda m: f"{self.state}/{m[1]}-", text)
        if site is not None:  # a router's own listen endpoint
            text = text.replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{self.ports[site]}")
        for s, host in HOSTS.items():
            text = text.replace(f"tls/{host}:7447", self.endpoint(s))
        return text


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The deployment's certificates, made by deploy/make-certs.sh for routers named ``localhost``."""
    if OPENSSL is None:
        pytest.skip("the openssl command line tool is needed")
    out = tmp_path_factory.mktemp("tls")
    subprocess.run(
        [str(DEPLOY / "make-certs.sh"), "--input-host", "localhost", "--avatar-host", "localhost", str(out)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return out


@pytest.fixture
def hosts(certs: Path, tmp_path: Path, free_port: Callable[[], int]) -> Hosts:
    return Hosts(certs=certs, state=tmp_path, ports={"input": free_port(), "avatar": free_port()})


def write_router(hosts: Hosts, site: str, folder: Path, **replace: str) -> Path:
    text = hosts.apply(ROUTERS[site].read_text(), site)
    for old, new in replace.items():
        text = text.replace(old, new)
    path = folder / ROUTERS[site].name
    path.write_text(text)
    return path


def station_zenoh(hosts: Hosts, name: str, folder: Path) -> ZenohSettings:
    """The ``[zenoh]`` table (or the relay's) of a deploy TOML, substituted and validated."""
    path, model = CONFIGS[name]
    local = folder / path.name
    local.write_text(hosts.apply(path.read_text()))
    config: DaemonConfig = load_toml(model, local)
    assert not isinstance(config, RelayConfig)
    return config.zenoh


# ----------------------------------------------------------------------------------------------- certificates
@needs_openssl
def test_make_certs_issues_the_names_the_acl_matches(certs: Path) -> None:
    names = {
        "input-router": "mmt-input-router",
        "avatar-router": "mmt-avatar-router",
        "input-station": "mmt-input-station",
        "avatar-station": "mmt-avatar-station",
        "netem": "mmt-netem",
    }
    assert OPENSSL is not None
    for stem, cn in names.items():
        pem = certs / f"{stem}.pem"
        out = subprocess.run(
            [
                OPENSSL,
                "x509",
                "-in",
                str(pem),
                "-noout",
                "-subject",
                "-ext",
                "subjectAltName,extendedKeyUsage",
            ],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        assert re.search(rf"CN\s*=\s*{cn}$", out, re.M), out
        assert ("DNS:localhost" in out) == stem.endswith("router")  # the names the far end connects to
        assert "Client Authentication" in out
        verify = subprocess.run(
            [OPENSSL, "verify", "-CAfile", str(certs / "ca.pem"), str(pem)], capture_output=True
        )
        assert verify.returncode == 0
        assert (certs / f"{stem}.key").stat().st_mode & 0o077 == 0, "keys must not be readable by others"


# --------------------------------------------------------------------------------------------- router configs
def _zenoh_acl(acl_json: dict[str, object]) -> object:
    """An ACL as Zenoh normalises it (absent fields filled in), for comparing two spellings."""
    c = zenoh.Config()
    c.insert_json5("access_control", json.dumps(acl_json))
    return json.loads(c.get_json("access_control"))


@needs_openssl
@pytest.mark.parametrize("site", ["input", "avatar"])
def test_router_configs_load_and_say_what_the_design_asks(hosts: Hosts, tmp_path: Path, site: str) -> None:
    text = ROUTERS[site].read_text()
    config = zenoh.Config.from_file(str(write_router(hosts, site, tmp_path)))

    def get(key: str) -> object:
        return json.loads(config.get_json(key))

    assert get("mode") == "router"
    assert get("scouting/multicast/enabled") is False and get("scouting/gossip/enabled") is False
    assert get("transport/link/protocols") == ["tls"]
    listen, connect = get("listen/endpoints"), get("connect/endpoints")
    assert isinstance(listen, list) and isinstance(connect, list)
    endpoints = [*listen, *connect]
    assert endpoints and all(e.startswith("tls/") for e in endpoints)
    assert ("tls/avatar.mmt.example:7447" in text) == (site == "input")  # the operator site dials
    tls = get("transport/link/tls")
    assert isinstance(tls, dict)
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert Path(tls[key]).is_file(), key
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(hosts.certs / f"{site}-router.pem")
    # Timeouts: derived from the stated D by the project's formula.
    t = link_timeouts(stated_delay(text))
    assert get("transport/unicast/open_timeout") == t.open_ms
    assert get("transport/unicast/accept_timeout") == t.accept_ms
    assert get("transport/link/tx/lease") == t.lease_ms
    # The ACL is the one tests/test_security.py shows working.
    up, down = keys.UP_ALL, keys.DOWN_ALL
    other = "avatar" if site == "input" else "input"
    expected = site_access_control(
        sends=up if site == "input" else down,
        receives=down if site == "input" else up,
        stations=[f"mmt-{site}-station"],
        far_site=[f"mmt-{other}-router", "mmt-netem"],
        local=f"mmt/{site}/**",
        relay_stats=keys.NETEM_STATS,
    )
    assert get("access_control") == _zenoh_acl(expected.zenoh_json())


def test_routers_and_stations_agree_on_the_delay() -> None:
    (d,) = {stated_delay(p.read_text()) for p in ROUTERS.values()}
    for name in ("avatar-station", "input-station"):
        assert re.search(rf"^expected_delay = {d}\b", CONFIGS[name][0].read_text(), re.M), name


# ------------------------------------------------------------------------------------------- routers for real
def start_router(daemon_process: DaemonLauncher, config: Path) -> DaemonProcess:
    """``python -m common.zenoh_router --config FILE`` as a child process, its log beside the file."""
    return daemon_process("common.zenoh_router", "--config", str(config), log=config.with_suffix(".log"))


def open_when_up(settings: ZenohSettings, router: DaemonProcess, timeout: float = 30.0) -> zenoh.Session:
    """A client session, retried until its router listens (a client cannot open without one)."""
    deadline = time.monotonic() + timeout
    while True:
        assert router.alive(), router.text()
        try:
            return open_session(settings)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


class Inbox:
    def __init__(self, session: zenoh.Session, pattern: str) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(pattern, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def has(self, key: str) -> bool:
        with self._lock:
            return key in self.keys


def put_when_matched(session: zenoh.Session, key: str, timeout: float) -> None:
    pub = session.declare_publisher(key)
    assert wait_matching(pub, timeout), f"no subscriber to {key} became known"
    pub.put(b"ok")
    pub.undeclare()


def deliver(session: zenoh.Session, key: str, arrived: Callable[[], object], timeout: float) -> bool:
    """Put ``key`` once a subscriber is known, and again each second until ``arrived()``, as the stations'
    retransmission does: a first put racing the far router's route set-up may be dropped on a loaded
    machine, and this test is about what the ACL lets through, not about that race."""
    pub = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout
        assert wait_matching(pub, timeout), f"no subscriber to {key} became known"
        while time.monotonic() < deadline:
            pub.put(b"ok")
            if poll(arrived, 1.0):
                return True
        return bool(arrived())
    finally:
        pub.undeclare()


@pytest.fixture
def routers(
    hosts: Hosts, tmp_path: Path, daemon_process: DaemonLauncher
) -> Iterator[dict[str, DaemonProcess]]:
    procs = {
        site: start_router(daemon_process, write_router(hosts, site, tmp_path))
        for site in ("avatar", "input")
    }
    try:
        yield procs
    finally:
        codes = {site: p.stop() for site, p in procs.items()}
        assert codes == {"avatar": 0, "input": 0}, {s: p.text()[-2000:] for s, p in procs.items()}


@needs_openssl
def test_the_deploy_routers_link_over_mtls_carry_each_direction_and_refuse_the_other(
    hosts: Hosts, tmp_path: Path, routers: dict[str, DaemonProcess]
) -> None:
    inp = open_when_up(station_zenoh(hosts, "input-station", tmp_path), routers["input"])
    av = open_when_up(station_zenoh(hosts, "avatar-station", tmp_path), routers["avatar"])
    forger = open_session(station_zenoh(hosts, "avatar-station", tmp_path))
    try:
        jobs, acks = Inbox(av, keys.JOB_REQUESTS), Inbox(inp, keys.JOB_ACKS)
        job_id = keys.new_job_id()
        # Matching implies the routers linked.
        assert deliver(inp, keys.job_request(job_id), lambda: jobs.has(keys.job_request(job_id)), 30.0)
        assert deliver(av, keys.job_ack(job_id), lambda: acks.has(keys.job_ack(job_id)), 30.0)
        # The avatar's certificate cannot inject jobs, even at its own site.
        forged = keys.job_request(keys.new_job_id())
        forger.put(forged, b"forged")
        control = keys.job_request(keys.new_job_id())
        assert deliver(inp, control, lambda: jobs.has(control), 30.0)
        time.sleep(0.3)  # absence cannot be awaited: the forged put had the same time again
        assert not jobs.has(forged)
    finally:
        for s in (forger, av, inp):
            s.close()


def test_the_router_entry_refuses_what_is_not_a_router(tmp_path: Path) -> None:
    peer = tmp_path / "peer.json5"
    peer.write_text('{ mode: "peer" }')
    typo = tmp_path / "typo.json5"
    typo.write_text('{ mode: "router", scouting: { multicst: {} } }')
    for path, words in (
        (peer, "mode"),
        (typo, "not a usable Zenoh config"),
        (tmp_path / "none.json5", "usable"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "common.zenoh_router", "--config", str(path)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=ROOT,
        )
        assert done.returncode == 2 and words in done.stderr, done.stderr


# --------------------------------------------------------------------------------------------- daemon configs
@needs_openssl
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_daemon_configs_validate(hosts: Hosts, tmp_path: Path, name: str) -> None:
    path, model = CONFIGS[name]
    # As written, only the certificate files (absent on this host) stand in the way.
    with pytest.raises(SettingsError) as info:
        load_toml(model, path)
    assert info.value.fields and all(".tls." in f for f in info.value.fields), info.value
    local = tmp_path / path.name
    local.write_text(hosts.apply(path.read_text()))
    config: DaemonConfig = load_toml(model, local)
    sessions = [config.input, config.avatar] if isinstance(config, RelayConfig) else [config.zenoh]
    for z in sessions:
        assert z.mode == "client" and z.tls is not None and z.tls.mutual and z.tls.verify_name_on_connect
        assert z.connect and all(e.startswith("tls/") for e in z.connect)
        assert z.expected_delay == 0.0 and not z.multicast_scouting
    d = stated_delay(ROUTERS["input"].read_text())
    if isinstance(config, RelayConfig):
        assert load_scenario(config.scenario).one_way_delay == d
    else:
        assert config.http.host == "127.0.0.1"
        assert config.expected_delay == d


def test_the_robot_driver_configs_keep_its_keys_off_the_router(tmp_path: Path) -> None:
    """The avatar starts its robot driver as a child by default (over a socket in its state folder, never
    through the router); the driver of its own (``mmt-robot.toml``, for ``robot.attach``) connects to the
    avatar's robot endpoint on loopback and simulates the scene the avatar's farm does."""
    avatar = load_toml(AvatarConfig, _without_tls(CONFIGS["avatar-station"][0], tmp_path))
    assert avatar.robot.attach is False and avatar.robot.zenoh is None
    driver = load_toml(RobotDriverConfig, DEPLOY / "config" / "mmt-robot.toml")
    assert driver.zenoh.connect == [ROBOT_ENDPOINT] and not driver.zenoh.listen
    assert all(e.startswith("tcp/127.0.0.1:") for e in driver.zenoh.connect)
    assert driver.world.scene == avatar.world.scene == avatar.farm.scene


def _without_tls(path: Path, folder: Path) -> Path:
    """A copy of a station config in ``folder`` without its ``[zenoh.tls]`` table and TLS endpoints (the
    certificate files do not exist on this host)."""
    text = re.sub(r"\[zenoh\.tls\][^\[]*", "", path.read_text())
    text = text.replace('mode = "client"', 'mode = "peer"').replace("tls/", "tcp/")
    out = folder / path.name
    out.write_text(text)
    return out


# ---------------------------------------------------------------------------------------------- systemd units
def _unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    parser.read_string((DEPLOY / "systemd" / f"{name}.service").read_text())
    return parser


@pytest.mark.parametrize("name", sorted(UNITS))
def test_systemd_units_have_what_a_daemon_needs(name: str) -> None:
    u = _unit(name)
    assert u["Unit"]["Description"]
    assert "network-online.target" in u["Unit"]["After"].split()
    if name.endswith("-station"):
        router = name.replace("-station", "-router") + ".service"
        assert router in u["Unit"]["After"].split() and router in u["Unit"]["Wants"].split()
    s = u["Service"]
    assert s["User"] == s["Group"] == "mmt"
    assert s["KillSignal"] == "SIGTERM"
    assert s["Restart"] in ("on-failure", "always") and float(s["RestartSec"]) >= 1
    assert s["RestartPreventExitStatus"] == "2"  # a config that does not validate is not retried
    assert 10 <= int(s["TimeoutStopSec"]) <= 120  # above the 5 s session close timeout, bounded
    assert s["NoNewPrivileges"] == "yes" and s["ProtectSystem"] == "strict"
    exec_start = s["ExecStart"].split()
    assert exec_start[0].startswith("/opt/mmt/venv/bin/")
    entry = UNITS[name]
    if entry == "common.zenoh_router":
        assert exec_start[1:3] == ["-m", "common.zenoh_router"]
    else:
        assert Path(exec_start[0]).name == entry
        scripts = (ROOT / "pyproject.toml").read_text()
        assert re.search(rf"^{entry} = ", scripts, re.M), f"{entry} is not a console script"
    config = Path(exec_start[exec_start.index("--config") + 1])
    assert config.parent.parts[:3] == ("/", "etc", "mmt")
    shipped = DEPLOY / ("zenoh" if config.suffix == ".json5" else "config") / config.name
    assert shipped.is_file(), f"{config} has no example in deploy/"
    if "StateDirectory" in s:
        assert s["WorkingDirectory"] == f"/var/lib/{s['StateDirectory']}"
    assert u["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
@pytest.mark.parametrize("name", sorted(UNITS))
def test_systemd_analyze_finds_nothing_to_say(tmp_path: Path, name: str) -> None:
    text = (DEPLOY / "systemd" / f"{name}.service").read_text()
    venv_bin = Path(sys.executable).parent
    text = re.sub(r"/opt/mmt/venv/bin/(\S+)", lambda m: str(venv_bin / m[1]), text)  # an executable here
    unit = tmp_path / f"{name}.service"
    unit.write_text(text)
    done = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )
    complaints = [line for line in (done.stdout + done.stderr).splitlines() if unit.name in line]
    assert done.returncode == 0 and not complaints, done.stderr


# --------------------------------------------------------------------------------------------------- tc-netem
def _tc_netem(tmp_path: Path, *args: str, tc: str | None = None) -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "MMT_PYTHON": sys.executable,
        "TC": tc or str(tmp_path / "no-such-tc"),  # never the real tc: it would change this host
    }
    return subprocess.run(
        ["bash", str(DEPLOY / "tc-netem.sh"), *args], capture_output=True, text=True, env=env, timeout=60
    )


def _fake_tc(tmp_path: Path, reply: str, code: int) -> tuple[str, Path]:
    """A stand-in ``tc`` that records its arguments and answers like a kernel would."""
    record = tmp_path / "tc-args"
    fake = tmp_path / "tc"
    fake.write_text(
        f'#!/usr/bin/env bash\necho "$*" >> "{record}"\n'
        f'if [[ $1 == qdisc && $2 == show ]]; then echo "qdisc noqueue 0: root refcnt 2"; exit 0; fi\n'
        f'echo "{reply}" >&2\nexit {code}\n'
    )
    fake.chmod(0o755)
    return str(fake), record


def test_tc_netem_turns_scenarios_into_netem_arguments(tmp_path: Path) -> None:
    assert subprocess.run(["bash", "-n", str(DEPLOY / "tc-netem.sh")]).returncode == 0
    moon = _tc_netem(tmp_path, "--dry-run", "apply", "lo", "moon")
    assert moon.returncode == 0, moon.stderr
    assert (
        " ".join(moon.stdout.split()[1:])
        == "qdisc replace dev lo root netem delay 1300ms 50ms 25% limit 100000"
    )
    lossy = _tc_netem(tmp_path, "--dry-run", "apply", "lo", "moon-lossy")
    # Gilbert-Elliott at 20 % in bursts of 4: r = 1/4, p = r * 0.2 / 0.8; all lost when bad.
    assert "loss gemodel 6.25% 25% 100% 0% duplicate 5% reorder 5%" in lossy.stdout
    assert "reorder sends packets early" in lossy.stderr
    outage = _tc_netem(tmp_path, "--dry-run", "apply", "lo", "haptics2-outage")
    assert "delay 800ms 50ms" in outage.stdout and "outage window(s) left out" in outage.stderr
    clear = _tc_netem(tmp_path, "--dry-run", "clear", "lo")
    assert clear.stdout.split()[1:] == ["qdisc", "del", "dev", "lo", "root"]


def test_tc_netem_applies_with_a_working_tc(tmp_path: Path) -> None:
    tc, record = _fake_tc(tmp_path, "", 0)
    done = _tc_netem(tmp_path, "apply", "lo", "telesurgery", tc=tc)
    assert done.returncode == 0, done.stderr
    assert record.read_text().strip() == "qdisc replace dev lo root netem delay 100ms 10ms 25% limit 100000"


@pytest.mark.parametrize(
    ("reply", "exit_code", "words"),
    [
        ("Error: Specified qdisc kind is unknown.", 4, "no netem qdisc"),
        ("RTNETLINK answers: Operation not permitted", 7, "not permitted"),
        ("Error: something else", 1, "failed"),
    ],
)
def test_tc_netem_refuses_clearly(tmp_path: Path, reply: str, exit_code: int, words: str) -> None:
    tc, _ = _fake_tc(tmp_path, reply, 2)
    done = _tc_netem(tmp_path, "apply", "lo", "moon", tc=tc)
    assert done.returncode == exit_code and words in done.stderr, done.stderr


def test_tc_netem_refuses_without_tc_an_interface_or_a_scenario(tmp_path: Path) -> None:
    no_tc = _tc_netem(tmp_path, "apply", "lo", "moon")
    assert no_tc.returncode == 3 and "not found" in no_tc.stderr
    tc, record = _fake_tc(tmp_path, "", 0)
    no_iface = _tc_netem(tmp_path, "apply", "mmt-no-such-if0", "moon", tc=tc)
    assert no_iface.returncode == 5 and "no network interface" in no_iface.stderr
    no_scenario = _tc_netem(tmp_path, "apply", "lo", "mars", tc=tc)
    assert no_scenario.returncode == 6 and "unknown scenario" in no_scenario.stderr
    assert not record.exists(), "nothing may be applied when the request is refused"
    assert _tc_netem(tmp_path, "apply", "lo").returncode == 2  # usage
    nothing = _tc_netem(tmp_path, "clear", "lo", tc=tc)
    assert nothing.returncode == 0 and "no netem qdisc to remove" in nothing.stdout


# ------------------------------------------------------------------------------------------------ slow: delay
class DelayProxy:
    """A TCP proxy that holds every chunk of bytes for ``delay`` seconds each way: a transport-level
    delay in user space (this kernel has no netem). The TCP handshake itself is not delayed, so a real
    link adds one round trip before TLS starts.

    By default it listens on a free loopback port and forwards to ``target_port`` on loopback;
    ``host``/``port`` and ``target_host`` place it elsewhere, and ``enter`` runs first on the proxy's own
    thread (``tests/test_two_hosts.py`` uses it to move that thread into a network namespace, so that the
    proxy's sockets live there)."""

    def __init__(
        self,
        target_port: int,
        delay: float,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        target_host: str | None = None,
        enter: Callable[[], None] | None = None,
    ) -> None:
        self.port = int(free_loopback_endpoint().rsplit(":", 1)[1]) if port is None else port
        self.host, self.target_host = host, host if target_host is None else target_host
        self.target_port, self.delay = target_port, delay
        self._enter = enter
        self._error: BaseException | None = None
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="delay-proxy", daemon=True)
        self._thread.start()
        assert self._ready.wait(10)
        if self._error is not None:
            self.loop.close()
            raise RuntimeError(f"the delay proxy could not start: {self._error}") from self._error

    def _run(self) -> None:
        try:
            if self._enter is not None:
                self._enter()
            asyncio.set_event_loop(self.loop)
            self.server = self.loop.run_until_complete(
                asyncio.start_server(self._handle, self.host, self.port)
            )
        except BaseException as exc:  # reported by __init__, which waits for this
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self.loop.run_forever()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        held: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def release() -> None:
            while True:
                due, data = await held.get()
                await asyncio.sleep(max(0.0, due - time.monotonic()))
                if not data:
                    writer.close()
                    return
                writer.write(data)
                await writer.drain()

        sender = asyncio.ensure_future(release())
        try:
            while data := await reader.read(65536):
                held.put_nowait((time.monotonic() + self.delay, data))
        finally:
            held.put_nowait((time.monotonic() + self.delay, b""))
            await sender

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        up_reader, up_writer = await asyncio.open_connection(self.target_host, self.target_port)
        await asyncio.gather(
            self._pipe(reader, up_writer), self._pipe(up_reader, writer), return_exceptions=True
        )

    def close(self) -> None:
        async def shutdown() -> None:
            self.server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shutdown(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5)
        self.loop.close()


@pytest.mark.slow
@needs_openssl
@pytest.mark.parametrize(
    ("delay", "timeouts", "links"),
    [(None, "as written", True), (2.5, "recomputed", True), (2.5, "as written", False)],
)
def test_the_tls_router_link_holds_a_transport_delay_with_timeouts_from_it(
    hosts: Hosts,
    tmp_path: Path,
    daemon_process: DaemonLauncher,
    delay: float | None,
    timeouts: str,
    links: bool,
) -> None:
    d = stated_delay(ROUTERS["input"].read_text()) if delay is None else delay
    written = link_timeouts(stated_delay(ROUTERS["input"].read_text()))
    t = link_timeouts(d) if timeouts == "recomputed" else written
    replace = {
        f"open_timeout: {written.open_ms}": f"open_timeout: {t.open_ms}",
        f"accept_timeout: {written.accept_ms}": f"accept_timeout: {t.accept_ms}",
        f"lease: {written.lease_ms}": f"lease: {t.lease_ms}",
    }
    proxy = DelayProxy(hosts.ports["avatar"], d)
    avatar = start_router(daemon_process, write_router(hosts, "avatar", tmp_path, **replace))
    # The operator site's router dials the avatar's through the proxy.
    dial = {hosts.endpoint("avatar"): f"tls/localhost:{proxy.port}"}
    inp_router = start_router(daemon_process, write_router(hosts, "input", tmp_path, **dial, **replace))
    sessions: list[zenoh.Session] = []
    try:
        inp = open_when_up(station_zenoh(hosts, "input-station", tmp_path), inp_router)
        av = open_when_up(station_zenoh(hosts, "avatar-station", tmp_path), avatar)
        sessions += [inp, av]
        jobs = Inbox(av, keys.JOB_REQUESTS)
        pub = inp.declare_publisher(keys.job_request(keys.new_job_id()))
        # Linking takes ~5 D here (TLS 1.3 with client certificates, then Zenoh's open); give it two
        # open timeouts (a failed attempt is retried after the first).
        matched = wait_matching(pub, 2 * t.open_ms / 1000)
        assert matched == links
        if links:
            pub.put(b"job")
            assert poll(lambda: jobs.keys, 4 * d)
            # And it stays up beyond a lease with only keep-alives crossing (nothing to await: quiet is
            # the point).
            time.sleep(1.2 * t.lease_ms / 1000)
            later = keys.job_request(keys.new_job_id())
            put_when_matched(inp, later, 2 * d)
            assert poll(lambda: jobs.has(later), 4 * d)
    finally:
        for s in sessions:
            s.close()
        codes = (inp_router.stop(), avatar.stop())
        proxy.close()
    assert codes == (0, 0)
