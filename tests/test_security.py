"""Mutual TLS and access control between two site routers, on loopback, with certificates made now.

The layout of a multi-site deployment (docs/architecture.md#deploy-layouts, ``deploy/README.md``): each site
runs a Zenoh router
(a Python session in router mode); the stations are clients of their own site's router; the routers are
linked over TLS with mutual authentication, and each router's access control (built by
``common.zenoh_config.site_access_control``, deny by default) lets the operator site's certificates publish
only ``mmt/up/**`` and the remote site's only ``mmt/down/**``. Every session here is configured through
:class:`ZenohSettings`, the same path the daemons take.

Absence is shown against a control: each message that must not arrive is sent before one that must, on
the same path to the same subscriber; once the control has arrived (and a short grace has passed) the
forbidden one is checked for. Zenoh clients forward puts to their router even when they know of no
subscriber, so what stops a forbidden put is the router's ACL, not the sender.

The HTTP exposure rules are checked on the real station daemons: each serves on loopback by default;
every state-changing route in its OpenAPI spec refuses a request without the bearer token (401) or with
a wrong one (403); and a daemon configured for a non-loopback address without a token exits with code 2,
naming the field.
"""

from __future__ import annotations

import json
import secrets
import shutil
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import pytest
import zenoh

from common import keys
from common.zenoh_config import (
    TlsSettings,
    ZenohSettings,
    free_loopback_endpoint,
    is_matching,
    open_session,
    site_access_control,
    wait_matching,
)

if TYPE_CHECKING:
    from tests.conftest import DaemonLauncher, StationConfig

OPENSSL = shutil.which("openssl")
"""The certificates are made with the openssl command line tool (``make install`` installs it); only the
TLS tests need it (through :func:`pki`), the HTTP exposure tests do not."""

INPUT_ROUTER, AVATAR_ROUTER = "mmt-input-router", "mmt-avatar-router"
INPUT_STATION, AVATAR_STATION, INTRUDER = "mmt-input-station", "mmt-avatar-station", "mmt-intruder"
TIMEOUT = 10.0
GRACE = 0.3
"""Seconds a forbidden message is given after its control arrived (on loopback both take ~1 ms)."""


# ---------------------------------------------------------------------------------------------- certificates
@dataclass(frozen=True)
class Identity:
    """A node's certificate and key, and the CA that vouches for the nodes it talks to."""

    cert: Path
    key: Path
    trusted_ca: Path

    def tls(self) -> TlsSettings:
        return TlsSettings(root_ca_certificate=self.trusted_ca, certificate=self.cert, private_key=self.key)


def _openssl(*args: str) -> None:
    assert OPENSSL is not None
    subprocess.run([OPENSSL, *args], check=True, capture_output=True, timeout=30)


def make_ca(folder: Path, name: str) -> tuple[Path, Path]:
    """A self-signed CA (P-256): its certificate and key."""
    cert, key = folder / f"{name}.pem", folder / f"{name}.key"
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", f"/CN={name}",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )  # fmt: skip
    return cert, key


def make_leaf(folder: Path, ca: tuple[Path, Path], common_name: str, trusted_ca: Path) -> Identity:
    """A certificate for ``common_name`` signed by ``ca``, usable as TLS server and client, valid for
    ``localhost`` and ``127.0.0.1``."""
    cert, key = folder / f"{common_name}.pem", folder / f"{common_name}.key"
    csr, ext = folder / f"{common_name}.csr", folder / f"{common_name}.ext"
    ext.write_text(
        "basicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={common_name}",
    )  # fmt: skip
    _openssl(
        "x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]),
        "-set_serial", f"0x{secrets.token_hex(8)}", "-days", "2", "-extfile", str(ext), "-out", str(cert),
    )  # fmt: skip
    return Identity(cert, key, trusted_ca)


@dataclass(frozen=True)
class Pki:
    ca: Path
    ids: dict[str, Identity]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    if OPENSSL is None:
        pytest.skip("the openssl command line tool is needed")
    folder = tmp_path_factory.mktemp("pki")
    ca = make_ca(folder, "mmt-test-ca")
    rogue_ca = make_ca(folder, "rogue-ca")
    ids = {
        cn: make_leaf(folder, ca, cn, ca[0])
        for cn in (INPUT_ROUTER, AVATAR_ROUTER, INPUT_STATION, AVATAR_STATION, INTRUDER)
    }
    # The right name from the wrong CA; it trusts the right CA, so only the router can refuse it.
    (folder / "rogue").mkdir()
    ids["rogue"] = make_leaf(folder / "rogue", rogue_ca, INPUT_STATION, ca[0])
    return Pki(ca[0], ids)


# ---------------------------------------------------------------------------------------------- the sites
def _tls_endpoint() -> str:
    return "tls/" + free_loopback_endpoint().removeprefix("tcp/")


def _loopback_interfaces() -> list[str]:
    names = {name for _, name in socket.if_nameindex()}
    return [n for n in ("lo", "lo0") if n in names]


def poll(predicate: Callable[[], object], timeout: float = TIMEOUT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


@dataclass
class Sites:
    input_endpoint: str
    avatar_endpoint: str
    input_router: zenoh.Session
    avatar_router: zenoh.Session
    pki: Pki
    opened: list[zenoh.Session]

    def station(
        self, identity: str | Identity, endpoint: str, *, mode: Literal["client", "peer"] = "client"
    ) -> zenoh.Session:
        """A session with ``identity``'s certificate, a client (or peer) of the router at ``endpoint``."""
        ident = self.pki.ids[identity] if isinstance(identity, str) else identity
        settings = ZenohSettings(mode=mode, connect=[endpoint], tls=ident.tls(), gossip=False)
        session = open_session(settings)
        self.opened.append(session)
        return session


def _router(
    identity: Identity,
    listen: str,
    connect: list[str],
    *,
    sends: str,
    receives: str,
    local: str,
    station: str,
    far: str,
) -> zenoh.Session:
    """A site's router: TLS on ``listen``, linked to ``connect``, with the site ACL for its ``station``
    common name (on loopback only) and the ``far`` router's."""
    acl = site_access_control(
        sends=sends,
        receives=receives,
        stations=[station],
        far_site=[far],
        local=local,
        interfaces=_loopback_interfaces(),
    )
    settings = ZenohSettings(
        mode="router", listen=[listen], connect=connect, gossip=False, tls=identity.tls(), access_control=acl
    )
    return open_session(settings)


@pytest.fixture(scope="module")
def sites(pki: Pki) -> Iterator[Sites]:
    input_endpoint, avatar_endpoint = _tls_endpoint(), _tls_endpoint()
    input_router = _router(
        pki.ids[INPUT_ROUTER],
        input_endpoint,
        [],
        sends=keys.UP_ALL,
        receives=keys.DOWN_ALL,
        local="mmt/input/**",
        station=INPUT_STATION,
        far=AVATAR_ROUTER,
    )
    avatar_router = _router(
        pki.ids[AVATAR_ROUTER],
        avatar_endpoint,
        [input_endpoint],
        sends=keys.DOWN_ALL,
        receives=keys.UP_ALL,
        local="mmt/avatar/**",
        station=AVATAR_STATION,
        far=INPUT_ROUTER,
    )
    s = Sites(input_endpoint, avatar_endpoint, input_router, avatar_router, pki, [])
    try:
        assert poll(lambda: avatar_router.zid() in list(input_router.info.routers_zid())), (
            "the two routers never linked"
        )
        yield s
    finally:
        for session in [*s.opened, avatar_router, input_router]:
            session.close()


class Inbox:
    """Every sample a subscription receives, by key."""

    def __init__(self, session: zenoh.Session, pattern: str) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()
        self.subscriber = session.declare_subscriber(pattern, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def has(self, key: str) -> bool:
        with self._lock:
            return key in self.keys


def put_when_matched(session: zenoh.Session, key: str, payload: bytes = b"ok") -> None:
    pub = session.declare_publisher(key)
    assert wait_matching(pub, TIMEOUT), f"no subscriber to {key} became known"
    pub.put(payload)
    pub.undeclare()


def assert_blocked(inbox: Inbox, forbidden: str, control: Callable[[], str]) -> None:
    """``forbidden`` was put already; ``control()`` puts a message that must arrive and returns its key.
    The forbidden one must still be missing once the control is in (and a grace later)."""
    control_key = control()
    assert poll(lambda: inbox.has(control_key)), f"the control message {control_key} did not arrive"
    time.sleep(GRACE)  # absence cannot be awaited: give the forbidden message the same path's time again
    assert not inbox.has(forbidden), f"{forbidden} crossed the ACL"


def _job_key() -> str:
    return keys.job_request(keys.new_job_id())


# ---------------------------------------------------------------------------------------------- the tests
def test_stations_with_the_right_certificates_publish_their_keys_across_the_routers(sites: Sites) -> None:
    inp = sites.station(INPUT_STATION, sites.input_endpoint)
    av = sites.station(AVATAR_STATION, sites.avatar_endpoint)
    jobs, acks = Inbox(av, keys.JOB_REQUESTS), Inbox(inp, keys.JOB_ACKS)
    # A subscription wider than the station's direction is refused as a whole (the rule must include it).
    wide = Inbox(sites.station(AVATAR_STATION, sites.avatar_endpoint), "mmt/**")
    job_id = keys.new_job_id()
    put_when_matched(inp, keys.job_request(job_id))
    assert poll(lambda: jobs.has(keys.job_request(job_id))), "the job did not reach the avatar station"
    put_when_matched(av, keys.job_ack(job_id))
    assert poll(lambda: acks.has(keys.job_ack(job_id))), "the ack did not reach the input station"
    assert wide.keys == []
    # Mutual authentication: each router knows the far end of every link by its certificate's name.
    by_zid = {str(link.zid): link for link in sites.input_router.info.links()}
    assert by_zid[str(inp.zid())].auth_identifier == INPUT_STATION
    assert by_zid[str(sites.avatar_router.zid())].auth_identifier == AVATAR_ROUTER
    assert all(link.src.startswith("tls/") for link in by_zid.values())
    assert {str(link.zid): link.auth_identifier for link in sites.avatar_router.info.links()}[
        str(sites.input_router.zid())
    ] == INPUT_ROUTER


def test_a_certificate_from_another_ca_gets_no_session(sites: Sites) -> None:
    rogue = sites.pki.ids["rogue"]  # the input station's name, signed by another CA
    with pytest.raises(zenoh.ZError):
        sites.station(rogue, sites.input_endpoint)  # a client must reach a router to open at all
    # As a peer it opens locally, but the router never admits it: no transport, nothing delivered.
    peer = sites.station(rogue, sites.input_endpoint, mode="peer")
    inp = sites.station(INPUT_STATION, sites.input_endpoint)
    jobs = Inbox(sites.station(AVATAR_STATION, sites.avatar_endpoint), keys.JOB_REQUESTS)
    forged = _job_key()
    peer.put(forged, b"rogue")

    def control() -> str:
        key = _job_key()
        put_when_matched(inp, key)
        return key

    assert_blocked(jobs, forged, control)
    assert list(peer.info.transports()) == [] and list(peer.info.links()) == []
    admitted = {str(t.zid) for t in sites.input_router.info.transports()}
    assert str(peer.zid()) not in admitted and str(inp.zid()) in admitted


def test_a_wrong_common_name_cannot_publish_jobs_nor_hear_the_downlink(sites: Sites) -> None:
    intruder = sites.station(INTRUDER, sites.input_endpoint)  # the right CA: TLS lets it in
    links = {str(link.zid): link.auth_identifier for link in sites.input_router.info.links()}
    assert links[str(intruder.zid())] == INTRUDER
    inp = sites.station(INPUT_STATION, sites.input_endpoint)
    av = sites.station(AVATAR_STATION, sites.avatar_endpoint)
    jobs = Inbox(av, keys.JOB_REQUESTS)
    eavesdrop, acks = Inbox(intruder, keys.DOWN_ALL), Inbox(inp, keys.JOB_ACKS)
    forged = _job_key()
    pub = intruder.declare_publisher(forged)
    assert not is_matching(pub), "the ACL should hide the avatar's subscriptions from an unknown name"
    pub.put(b"intruder")

    def control() -> str:
        key = _job_key()
        put_when_matched(inp, key)
        return key

    assert_blocked(jobs, forged, control)
    ack = keys.job_ack(keys.new_job_id())
    put_when_matched(av, ack)
    assert poll(lambda: acks.has(ack))
    time.sleep(GRACE)
    assert eavesdrop.keys == [], "the downlink reached a node with an unknown name"


@pytest.mark.parametrize("side", ["avatar", "input"])
def test_a_station_cannot_publish_the_other_sites_direction(sites: Sites, side: str) -> None:
    inp = sites.station(INPUT_STATION, sites.input_endpoint)
    av = sites.station(AVATAR_STATION, sites.avatar_endpoint)
    if side == "avatar":  # a forged job, injected at the avatar site where the jobs are run
        forger = sites.station(AVATAR_STATION, sites.avatar_endpoint)
        inbox, forged = Inbox(av, keys.JOB_REQUESTS), _job_key()
        legit, make_key = inp, _job_key
    else:  # a forged status, injected at the operator site where statuses are shown
        forger = sites.station(INPUT_STATION, sites.input_endpoint)
        inbox = Inbox(inp, keys.JOB_STATUSES)
        forged = keys.job_status(keys.new_job_id())
        legit, make_key = av, lambda: keys.job_status(keys.new_job_id())
    forger.put(forged, b"forged")

    def control() -> str:
        key = make_key()
        put_when_matched(legit, key)
        return key

    assert_blocked(inbox, forged, control)


# ---------------------------------------------------------------------------------------------- HTTP exposure
# What each API must guard (the test also finds any other state-changing route in the OpenAPI spec).
GUARDED = {
    "avatar": {("post", "/jobs/{job_id}/cancel")},
    "input": {("post", "/demonstrations"), ("post", "/jobs/{job_id}/cancel")},
}


@pytest.mark.parametrize("station", ["avatar", "input"])
def test_a_station_refuses_to_serve_http_beyond_loopback_without_a_token(
    tmp_path: Path,
    station: Literal["avatar", "input"],
    station_config: StationConfig,
    daemon_process: DaemonLauncher,
) -> None:
    config = station_config(station, tmp_path, http={"host": "0.0.0.0", "port": 0})
    proc = daemon_process.station(station, config)
    assert proc.wait(timeout=60) == 2
    text = proc.text()
    assert f"{config}: http: " in text and "http.token" in text and "0.0.0.0" in text, text


def _request(method: str, url: str, token: str | None) -> int:
    req = urllib.request.Request(url, data=b"" if method != "GET" else None, method=method)
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return int(resp.status)
    except urllib.error.HTTPError as exc:
        return exc.code


def _listening_addresses(port: int) -> set[str]:
    """Local IPv4 addresses with a listening TCP socket on ``port`` (from /proc/net/tcp)."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, _, hex_port = local.partition(":")
        if state == "0A" and int(hex_port, 16) == port:
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads listening sockets from /proc/net/tcp")
@pytest.mark.parametrize("station", ["avatar", "input"])
def test_a_station_serves_on_loopback_and_guards_every_state_changing_route(
    tmp_path: Path,
    station: Literal["avatar", "input"],
    station_config: StationConfig,
    daemon_process: DaemonLauncher,
    free_port: Callable[[], int],
    wait_for_http: Callable[..., Any],
) -> None:
    token = secrets.token_urlsafe(16)
    port = free_port()
    proc = daemon_process.station(
        station, station_config(station, tmp_path, http={"port": port, "token": token})
    )
    base = f"http://127.0.0.1:{port}"
    wait_for_http(f"{base}/health", 90.0, proc)
    assert _listening_addresses(port) == {"127.0.0.1"}  # the default host: loopback only
    with urllib.request.urlopen(f"{base}/openapi.json", timeout=10) as resp:
        spec = json.loads(resp.read())
    changing = {
        (method, path)
        for path, ops in spec["paths"].items()
        for method in ops
        if method in ("post", "put", "patch", "delete")
    }
    assert GUARDED[station] <= changing
    for method, path in sorted(changing):
        url = base + path.replace("{job_id}", keys.new_job_id())
        assert _request(method.upper(), url, None) == 401, (method, path)
        assert _request(method.upper(), url, "not-" + token) == 403, (method, path)
        assert _request(method.upper(), url, token) not in (401, 403), (method, path)  # 404 or 422
    assert proc.stop(timeout=30) == 0, proc.tail()
