"""The two sites on two hosts: each site in its own network namespace, joined only by a veth pair.

This is the deployment ``deploy/`` and ``docs/deploy.md`` describe, with the files as shipped:

- Two network namespaces stand for the two hosts (``10.77.0.1`` the operator site, ``10.77.0.2`` the
  remote site, one veth pair between them, ``lo`` up in each). ``/etc/netns/<ns>/hosts`` gives each the
  host names the deploy files use (``input.mmt.example``, ``avatar.mmt.example``), which ``ip netns exec``
  mounts over ``/etc/hosts``; where that folder cannot be written, the names are replaced by the
  addresses in the files and certificates instead.
- Certificates from ``deploy/make-certs.sh``. In each namespace a Zenoh router runs from
  ``deploy/zenoh/<site>-router.json5`` (only the certificate folder substituted; it listens on
  ``tls/0.0.0.0:7447`` as written, i.e. on the namespace's veth address) exactly as the systemd unit runs
  it (``python -m common.zenoh_router --config``), and the site's station daemon from
  ``deploy/config/<site>-station.toml`` (certificate and state folders substituted, an HTTP token set as
  the install step says) as a TLS client of its own site's router. The operator site's router dials the
  remote site's over TLS with mutual authentication.
- A scripted demonstration is submitted to the input station's HTTP API (loopback inside the input
  namespace, bearer token) and followed until its result is back at the input station; the avatar's API
  (loopback inside the avatar namespace) shows the job succeeded. The socket table of each namespace
  shows the layout: each station's only Zenoh connection goes to its own site's router, and the one
  connection between the namespaces is router to router.

Mutual authentication is what makes the job cross at all: both routers deny by default and allow only
by the certificate common name of the far end (``mmt-input-router`` / ``mmt-avatar-router``), so without
the client certificate checked there would be nothing to match. ``tests/test_security.py`` shows the
refusals (another CA, another name).

The relay layout too: the routers not linked (the connect endpoint removed, as ``deploy/README.md``
says), the netem relay from ``deploy/config/netem.toml`` (scenario ``moon``) at the operator site as a
client of both routers; the relay's counters answer a query on ``mmt/netem/stats`` made with each site's
station certificate through that site's router (the routers' ACL allows exactly that query across).

And the routers linked across the moon's delay (1.3 s each way; the deploy files' router timeouts and the
stations' custody timers are written for D = 1.35 s): with ``tc netem`` on both veth ends
(``deploy/tc-netem.sh``) where the kernel has the netem qdisc, else with a user-space TCP proxy in the
remote namespace that holds every byte of the router link for that long each way
(``tests/test_deploy.py``'s ``DelayProxy``). The TLS link with client certificates comes up through it
(in about 5 D) and the job crosses, with the timeouts as written.

Needs root (network namespaces) and iproute2's ``ip`` and ``ss``; skipped with the reason where
namespaces cannot be made. HTTP requests and the proxy run on threads of this process moved into a
namespace with ``setns(2)`` (a network namespace switch applies to the calling thread only).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from common import keys
from input_station.scenario import http_json, log_tail, stop_process
from netem.scenario import load_scenario
from tests.test_deploy import DelayProxy

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
SITES = ("input", "avatar")
HOSTS = {"input": "input.mmt.example", "avatar": "avatar.mmt.example"}
"""The router host names the deploy files are written for (make-certs.sh's defaults)."""
ADDRESSES = {"input": "10.77.0.1", "avatar": "10.77.0.2"}
ROUTER_PORT = 7447
PROXY_PORT = 7448
HTTP_PORTS = {"input": 8460, "avatar": 8470}
CLONE_NEWNET = 0x40000000
ETC_NETNS = Path("/etc/netns")
"""Per-namespace files that ``ip netns exec`` mounts over ``/etc`` (here: each "host"'s ``hosts``)."""
STARTUP = 120.0
"""Seconds a daemon may take to come up on a busy shared machine (the avatar starts its farm)."""
OPENSSL = shutil.which("openssl")

pytestmark = pytest.mark.skipif(OPENSSL is None, reason="the openssl command line tool is needed")


def _find_tool(name: str) -> str | None:
    """An iproute2 tool (``ip``, ``ss``, ``tc``) by absolute path (``/usr/sbin`` is not on every root's
    PATH)."""
    found = shutil.which(name)
    if found:
        return found
    return next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}") if os.access(p, os.X_OK)), None)


def _enter_netns(name: str) -> None:
    """Move the calling thread into the network namespace ``name`` (``/run/netns/<name>``)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY | os.O_CLOEXEC)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into network namespace {name}: {os.strerror(err)}")
    finally:
        os.close(fd)


def _daemon_command(script: str, module: str) -> list[str]:
    """The console script next to this interpreter (what the systemd units run), else ``-m module``."""
    exe = Path(sys.executable).parent / script
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", module]


def _substitute(text: str, replacements: dict[str, str], what: str) -> str:
    """``text`` with each key replaced; a key that is not there fails the test (the deploy file changed
    and this test would silently run something else)."""
    for old, new in replacements.items():
        assert old in text, f"{what}: expected {old!r} in the shipped file"
        text = text.replace(old, new)
    return text


# ---------------------------------------------------------------------------------------------- the hosts
@dataclass
class Site:
    """One "host": a network namespace with one veth end, its router's host name and address."""

    name: str
    netns: str
    veth: str
    address: str
    host: str
    http: ThreadPoolExecutor | None = None


@dataclass
class TwoHosts:
    """Two namespaces linked by a veth pair, the daemons started in them, and their clean-up."""

    ip: str
    ss: str
    workdir: Path
    run_id: str = field(default_factory=lambda: secrets.token_hex(3))
    sites: dict[str, Site] = field(default_factory=dict)
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    hosts_files: list[Path] = field(default_factory=list)
    made_etc_netns: bool = False
    proxy: DelayProxy | None = None

    # ------------------------------------------------------------------ namespaces
    def run_ip(self, *args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([self.ip, *args], capture_output=True, text=True, timeout=30)

    def create(self) -> None:
        """The namespaces, the veth pair between them, addresses, links up; skip if namespaces cannot
        be made here."""
        for name in SITES:
            netns = f"mmt-{name}-{self.run_id}"
            done = self.run_ip("netns", "add", netns)
            if done.returncode != 0:
                pytest.skip(f"cannot make network namespaces here (ip netns add: {done.stderr.strip()})")
            self.sites[name] = Site(name, netns, f"mmt{self.run_id}{name[0]}", ADDRESSES[name], HOSTS[name])
        inp, av = self.sites["input"], self.sites["avatar"]
        done = self.run_ip(
            "link", "add", "name", inp.veth, "netns", inp.netns, "type", "veth",
            "peer", "name", av.veth, "netns", av.netns,
        )  # fmt: skip
        if done.returncode != 0:
            pytest.skip(f"cannot link network namespaces here (veth: {done.stderr.strip()})")
        for s in self.sites.values():
            self.check("-n", s.netns, "addr", "add", f"{s.address}/24", "dev", s.veth)
            self.check("-n", s.netns, "link", "set", s.veth, "up")
            self.check("-n", s.netns, "link", "set", "lo", "up")
        if not self._write_hosts_files():  # no /etc/netns: name the routers by address instead
            for s in self.sites.values():
                s.host = s.address
        for s in self.sites.values():
            s.http = ThreadPoolExecutor(1, f"netns-{s.name}", initializer=_enter_netns, initargs=(s.netns,))

    def check(self, *args: str) -> None:
        done = self.run_ip(*args)
        assert done.returncode == 0, f"ip {' '.join(args)}: {done.stderr.strip()}"

    def _write_hosts_files(self) -> bool:
        lines = "127.0.0.1 localhost\n" + "".join(f"{ADDRESSES[s]} {HOSTS[s]}\n" for s in SITES)
        try:
            if not ETC_NETNS.exists():
                ETC_NETNS.mkdir()
                self.made_etc_netns = True
            for s in self.sites.values():
                folder = ETC_NETNS / s.netns
                folder.mkdir()
                self.hosts_files.append(folder / "hosts")
                (folder / "hosts").write_text(lines)
        except OSError:
            return False
        return Path("/etc/hosts").exists()

    # ------------------------------------------------------------------ processes
    def start(self, site: str, role: str, argv: list[str]) -> subprocess.Popen[bytes]:
        """``ip netns exec <site's ns> argv``, output in ``<site>-<role>.log``. ``ip netns exec`` execs
        the command, so the process is the daemon itself (signals reach it)."""
        key = f"{site}-{role}"
        with open(self.workdir / f"{key}.log", "wb") as log:
            proc = subprocess.Popen(
                [self.ip, "netns", "exec", self.sites[site].netns, *argv],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        self.procs[key] = proc
        return proc

    def log_tail(self, key: str, lines: int = 25) -> str:
        return log_tail(self.workdir / f"{key}.log", lines)

    def log_tails(self) -> str:
        return "\n".join(f"----- {key}.log\n{self.log_tail(key)}" for key in self.procs)

    def check_alive(self) -> None:
        for key, proc in self.procs.items():
            assert proc.poll() is None, f"{key} exited with code {proc.returncode}\n{self.log_tails()}"

    def wait_until(self, predicate: Callable[[], Any], timeout: float, what: str) -> Any:
        """Poll ``predicate`` until it is truthy, failing at once if a daemon died; its value."""
        deadline = time.monotonic() + timeout
        last: Exception | None = None
        while time.monotonic() < deadline:
            self.check_alive()
            try:
                value = predicate()
                if value:
                    return value
            except (OSError, ValueError, TimeoutError) as exc:
                last = exc
            time.sleep(0.2)
        raise AssertionError(
            f"timed out after {timeout:.0f} s waiting for {what} ({last})\n{self.log_tails()}"
        )

    def stop(self, key: str, timeout: float = 30.0) -> int:
        return stop_process(self.procs[key], timeout)

    # ------------------------------------------------------------------ inside a namespace
    def http(self, site: str, method: str, path: str, body: Any = None, token: str = "") -> Any:
        """An HTTP request to the site's station on loopback inside its namespace."""
        executor = self.sites[site].http
        assert executor is not None
        url = f"http://127.0.0.1:{HTTP_PORTS[site]}{path}"
        return executor.submit(http_json, method, url, body, token=token, timeout=10).result(30)

    def listening(self, site: str, port: int) -> bool:
        done = self.run_ip("netns", "exec", self.sites[site].netns, self.ss, "-Htln", f"sport = :{port}")
        return done.returncode == 0 and bool(done.stdout.strip())

    def connections(self, site: str) -> dict[int, list[tuple[str, str]]]:
        """Established TCP connections in the site's namespace, by process id: (local, peer)."""
        done = self.run_ip("netns", "exec", self.sites[site].netns, self.ss, "-Htnp", "state", "established")
        assert done.returncode == 0, done.stderr
        out: dict[int, list[tuple[str, str]]] = {}
        for line in done.stdout.splitlines():
            fields = line.split()
            if len(fields) < 4:
                continue
            for pid in re.findall(r"pid=(\d+)", line):
                out.setdefault(int(pid), []).append((fields[2], fields[3]))
        return out

    # ------------------------------------------------------------------ clean-up
    def close(self) -> None:
        """Stop every daemon, kill whatever is left in the namespaces, delete them: runs even when the
        test failed half-way."""
        for key in list(self.procs):
            self.stop(key, timeout=20.0)
        if self.proxy is not None:
            self.proxy.close()
        for s in self.sites.values():
            if s.http is not None:
                s.http.shutdown(wait=True)
            left = self.run_ip("netns", "pids", s.netns).stdout.split()  # only ours live in our namespace
            for pid in left:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            self.run_ip("netns", "del", s.netns)  # takes its veth end (and so the pair) with it
        for hosts in self.hosts_files:
            shutil.rmtree(hosts.parent, ignore_errors=True)
        if self.made_etc_netns:
            with contextlib.suppress(OSError):  # another run may be using it by now
                ETC_NETNS.rmdir()


@pytest.fixture
def two_hosts(tmp_path: Path) -> Iterator[TwoHosts]:
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add); run the test as root")
    ip, ss = _find_tool("ip"), _find_tool("ss")
    if ip is None or ss is None:
        pytest.skip("iproute2's ip and ss are needed (Debian: apt-get install iproute2)")
    hosts = TwoHosts(ip=ip, ss=ss, workdir=tmp_path)
    try:
        hosts.create()
        yield hosts
    finally:
        try:
            hosts.close()
        finally:
            if hosts.procs:
                print(hosts.log_tails())  # shown with the test's output when it failed


# ---------------------------------------------------------------------------------------------- configs
def make_certs(hosts: TwoHosts) -> Path:
    """The deployment's certificates for the two routers' host names, by deploy/make-certs.sh."""
    out = hosts.workdir / "tls"
    inp, av = hosts.sites["input"].host, hosts.sites["avatar"].host
    subprocess.run(
        [str(DEPLOY / "make-certs.sh"), "--input-host", inp, "--avatar-host", av, str(out)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return out


def _rename_hosts(hosts: TwoHosts, text: str) -> str:
    """The deploy files' router endpoints as this test names the hosts (unchanged with /etc/netns; a file
    names one or both routers)."""
    for name, s in hosts.sites.items():
        text = text.replace(f"tls/{HOSTS[name]}:{ROUTER_PORT}", f"tls/{s.host}:{ROUTER_PORT}")
    return text


def router_config(
    hosts: TwoHosts, site: str, certs: Path, *, dial_port: int | None = None, linked: bool = True
) -> Path:
    """deploy/zenoh/<site>-router.json5 with the certificate folder substituted; through a proxy, the
    operator site's router dials the proxy's port; in the relay layout it dials nothing (deploy/README.md:
    "remove the connect endpoint")."""
    src = DEPLOY / "zenoh" / f"{site}-router.json5"
    text = _rename_hosts(hosts, _substitute(src.read_text(), {"/etc/mmt/tls/": f"{certs}/"}, src.name))
    if site == "input":  # the operator site's router is the one that dials
        far = f"tls/{hosts.sites['avatar'].host}:{ROUTER_PORT}"
        if not linked:
            text = _substitute(text, {f'endpoints: ["{far}"]': "endpoints: []"}, src.name)
        elif dial_port is not None:
            text = _substitute(text, {far: f"tls/{hosts.sites['avatar'].host}:{dial_port}"}, src.name)
    path = hosts.workdir / src.name
    path.write_text(text)
    return path


def daemon_config(hosts: TwoHosts, name: str, certs: Path, token: str) -> Path:
    """deploy/config/<name>.toml (a station or the relay) with the certificate and state folders
    substituted and, for a station, an HTTP token set (the install step of deploy/README.md)."""
    src = DEPLOY / "config" / f"{name}.toml"
    state = hosts.workdir / f"{name}-state"
    state.mkdir()
    replace = {"/etc/mmt/tls/": f"{certs}/", f"/var/lib/mmt-{name}/": f"{state}/"}
    if name.endswith("-station"):
        replace['\ntoken = ""'] = f'\ntoken = "{token}"'
    path = hosts.workdir / src.name
    path.write_text(_rename_hosts(hosts, _substitute(src.read_text(), replace, src.name)))
    return path


def _stated_delay() -> float:
    """The one-way delay D the deploy files are written for (the router configs say ``D = 1.35 s``)."""
    m = re.search(r"\bD = ([0-9.]+) s\b", (DEPLOY / "zenoh" / "input-router.json5").read_text())
    assert m
    return float(m[1])


STATS_QUERY = """
import json, sys
from common.zenoh_config import TlsSettings, ZenohSettings, open_session
certs, endpoint, name, key = sys.argv[1:]
pem, key_file = f"{certs}/{name}.pem", f"{certs}/{name}.key"
tls = TlsSettings(root_ca_certificate=f"{certs}/ca.pem", certificate=pem, private_key=key_file)
session = open_session(ZenohSettings(mode="client", connect=[endpoint], tls=tls))
replies = [r.ok.payload.to_bytes().decode() for r in session.get(key, timeout=10.0) if r.ok is not None]
session.close()
print(json.dumps(replies))
"""
"""A Zenoh query as one of a site's stations (its certificate), run inside that site's namespace: Zenoh's
own threads would not follow this process's thread into it."""


def query_as_station(hosts: TwoHosts, site: str, certs: Path, key: str) -> list[dict[str, Any]]:
    """The JSON replies to a query on ``key`` from a client of ``site``'s router with the site's station
    certificate."""
    endpoint = f"tls/{hosts.sites[site].host}:{ROUTER_PORT}"
    args = [str(certs), endpoint, f"{site}-station", key]
    done = subprocess.run(
        [hosts.ip, "netns", "exec", hosts.sites[site].netns, sys.executable, "-c", STATS_QUERY, *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return [json.loads(r) for r in json.loads(done.stdout.strip().splitlines()[-1])]


# ---------------------------------------------------------------------------------------------- delay
def apply_delay(hosts: TwoHosts, scenario: str) -> int | None:
    """Put the scenario's delay on the router link: ``tc netem`` on both veth ends where the kernel has
    it (returns None), else a delaying TCP proxy in the remote namespace (returns the port to dial)."""
    env = {**os.environ, "MMT_PYTHON": sys.executable, "TC": _find_tool("tc") or "tc"}
    codes = []
    for s in hosts.sites.values():
        script = [str(DEPLOY / "tc-netem.sh"), "apply", s.veth, scenario]
        done = subprocess.run(
            [hosts.ip, "netns", "exec", s.netns, "bash", *script],
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
        codes.append(done.returncode)
        if done.returncode != 0:
            break
    if codes == [0, 0]:
        print(f"{scenario}: tc netem on both veth ends")
        return None
    # 3: no tc, 4: no netem qdisc in this kernel. Anything else is a bug in the script or the test.
    assert codes == [codes[-1]] and codes[-1] in (3, 4), f"tc-netem.sh apply: {codes}: {done.stderr}"
    print(f"{scenario}: no tc netem here ({done.stderr.strip()}); a delaying proxy on the router link")
    av = hosts.sites["avatar"]
    hosts.proxy = DelayProxy(
        ROUTER_PORT,
        load_scenario(scenario).link.delay,
        host=av.address,
        port=PROXY_PORT,
        enter=lambda: _enter_netns(av.netns),
    )
    return PROXY_PORT


# ---------------------------------------------------------------------------------------------- the run
def _peer(address: str) -> str:
    return address.rpartition(":")[0].strip("[]")


def run_job_across(hosts: TwoHosts, *, delay_scenario: str | None = None, relay: bool = False) -> None:
    """Start both sites from the deploy files, run one job across, check the layout and a clean stop.

    Routers linked (``relay=False``): the operator site's router dials the remote site's, through
    ``delay_scenario``'s delay if given. Relay layout: the routers are not linked; the netem relay from
    ``deploy/config/netem.toml`` runs at the operator site as a client of both routers.
    """
    certs = make_certs(hosts)
    token = secrets.token_urlsafe(24)
    dial_port = None if delay_scenario is None else apply_delay(hosts, delay_scenario)
    router = [sys.executable, "-m", "common.zenoh_router", "--config"]  # as mmt-*-router.service runs it
    d = _stated_delay()
    # The order of the systemd units: the far router first (the operator site's router dials it), each
    # station after its own router.
    for site in ("avatar", "input"):
        config = router_config(hosts, site, certs, dial_port=dial_port, linked=not relay)
        hosts.start(site, "router", [*router, str(config)])
        hosts.wait_until(lambda site=site: hosts.listening(site, ROUTER_PORT), 60.0, f"the {site} router")
        config = daemon_config(hosts, f"{site}-station", certs, token)
        hosts.start(
            site, "station", [*_daemon_command(f"{site}-station", f"{site}_station"), "--config", str(config)]
        )
    if relay:
        config = daemon_config(hosts, "netem", certs, token)
        hosts.start("input", "netem", [*_daemon_command("netem", "netem"), "--config", str(config)])
    for site in ("avatar", "input"):
        health = hosts.wait_until(
            lambda site=site: hosts.http(site, "GET", "/health"), STARTUP, f"the {site} station's HTTP API"
        )
        assert health["status"] == "ok"
    # Heartbeats cross both ways: the routers linked (their link comes up in about 5 D through a delay),
    # or the relay joined both sites.
    hosts.wait_until(
        lambda: all(hosts.http(site, "GET", "/health")["peer"]["reachable"] for site in SITES),
        60.0 + 20 * d,
        "heartbeats to cross between the sites both ways",
    )

    body = {"object": "box", "scripted": {"seed": 0}, "task": {"learner": "pi2", "seed": 0}}
    job_id = hosts.http("input", "POST", "/demonstrations", body, token=token)["job_id"]
    view = hosts.wait_until(
        lambda: (job := hosts.http("input", "GET", f"/jobs/{job_id}"))["result"] is not None and job,
        STARTUP + 20 * d,
        f"the result of job {job_id} back at the input station",
    )
    assert view["result"]["state"] == "succeeded", view
    at_avatar = hosts.http("avatar", "GET", f"/jobs/{job_id}")
    assert at_avatar["state"] == "succeeded" and at_avatar["job_id"] == job_id, at_avatar
    assert hosts.http("input", "GET", "/health")["awaiting_ack"] == 0

    check_layout(hosts, dial_port=dial_port, relay=relay)
    if relay:  # the relay's counters, asked for at each site through that site's router and its ACL
        for site in SITES:
            (stats,) = query_as_station(hosts, site, certs, keys.NETEM_STATS)
            assert stats["scenario"] == "moon" and stats["up"]["delivered"] >= 1, stats
    order = [
        "input-station",
        "avatar-station",
        *(["input-netem"] if relay else []),
        "input-router",
        "avatar-router",
    ]
    codes = {key: hosts.stop(key) for key in order}
    assert codes == dict.fromkeys(codes, 0), hosts.log_tails()


def check_layout(hosts: TwoHosts, *, dial_port: int | None, relay: bool) -> None:
    """The layout, from each namespace's socket table: each station talks only to its own site's router;
    what crosses between the namespaces is the router link (through the proxy when there is one) or,
    in the relay layout, the relay's session with the remote router."""
    far_port = dial_port or ROUTER_PORT
    inp, av = hosts.sites["input"], hosts.sites["avatar"]
    in_conns, av_conns = hosts.connections("input"), hosts.connections("avatar")
    zenoh_peers = {  # each daemon's Zenoh connections: peers on the router ports
        key: {
            peer
            for _, peer in (in_conns if key.startswith("input") else av_conns).get(proc.pid, [])
            if peer.endswith((f":{ROUTER_PORT}", f":{far_port}"))
        }
        for key, proc in hosts.procs.items()
    }
    assert zenoh_peers["input-station"] == {f"{inp.address}:{ROUTER_PORT}"}, zenoh_peers
    assert zenoh_peers["avatar-station"] == {f"{av.address}:{ROUTER_PORT}"}, zenoh_peers
    if relay:
        assert zenoh_peers["input-router"] == set(), zenoh_peers
        assert zenoh_peers["input-netem"] == {f"{inp.address}:{ROUTER_PORT}", f"{av.address}:{ROUTER_PORT}"}
    else:
        assert zenoh_peers["input-router"] == {f"{av.address}:{far_port}"}, zenoh_peers
    served = {
        _peer(peer)
        for local, peer in av_conns.get(hosts.procs["avatar-router"].pid, [])
        if local.endswith(f":{ROUTER_PORT}")
    }
    # Its own station, and the far site across the veth (or the proxy in this namespace for it).
    expected = {av.address} if dial_port else {inp.address, av.address}
    assert served == expected, served


# ---------------------------------------------------------------------------------------------- the tests
def test_a_job_crosses_two_hosts_through_the_deploy_routers_linked_over_mutual_tls(
    two_hosts: TwoHosts,
) -> None:
    run_job_across(two_hosts, delay_scenario=None)


@pytest.mark.slow  # ~20 s of waiting on the delay; the default suite keeps the other two layouts
def test_a_job_crosses_two_hosts_over_the_moon_delay_with_the_timeouts_as_written(
    two_hosts: TwoHosts,
) -> None:
    run_job_across(two_hosts, delay_scenario="moon")


def test_a_job_crosses_two_hosts_through_the_netem_relay_between_unlinked_routers(
    two_hosts: TwoHosts,
) -> None:
    run_job_across(two_hosts, relay=True)
