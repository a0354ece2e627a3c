"""A ``zenoh.Config`` built from our validated settings, with timeouts derived from the link delay.

Each site is its own Zenoh domain (DESIGN §1): explicit listen and connect endpoints (loopback unless the
deployment says otherwise), multicast scouting off, shared memory off unless asked for. :class:`ZenohSettings`
is the TOML-facing model (a ``[zenoh]``-style table in a daemon's config); :func:`build_config` turns it
into a ``zenoh.Config``; :func:`config_entries` is the pure part (the ``key → JSON5 value`` entries we set),
handy for logging and tests.

Timeouts (DESIGN §1, §6). With an expected one-way delay ``D`` between the two ends of a Zenoh link (a
transport-level delay, as in direct mode over a long link; the netem relay keeps its own links short):
open and accept timeouts ``max(10 s, 7 D)`` and lease ``max(10 s, 6 D)``, i.e. comfortably above the
4 D and 2 D that a handshake and a keep-alive need. At D = 5 s that is the 35 s / 30 s measured to hold.

A user JSON5 file (``json5_file``) overrides what we generate: every value in it that differs from
Zenoh's defaults replaces ours (so setting a value *equal* to Zenoh's default in that file does not
override ours; say so explicitly in our settings instead).
"""

from __future__ import annotations

import ipaddress
import json
import math
import re
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Final, Literal

import zenoh
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from common.settings import SettingsError

INPUT_ENDPOINT: Final = "tcp/127.0.0.1:7461"
"""Default endpoint of the operator site's domain (the input station listens on it)."""
AVATAR_ENDPOINT: Final = "tcp/127.0.0.1:7471"
"""Default endpoint of the remote site's domain (the avatar station listens on it)."""
BASE_TIMEOUT_MS: Final = 10_000
"""Zenoh's default open/accept timeout and lease; we never go below it."""
OPEN_FACTOR: Final = 7.0
LEASE_FACTOR: Final = 6.0

_PROTOCOLS: Final = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z\-]+)/(?P<addr>[^?#]+)(?P<rest>[?#].*)?$")


def _check_endpoint(value: str) -> str:
    m = _ENDPOINT.match(value)
    if not m:
        raise ValueError(
            f"endpoint {value!r} is not of the form <protocol>/<address>, e.g. tcp/127.0.0.1:7461"
        )
    proto, addr = m["proto"], m["addr"]
    if proto not in _PROTOCOLS:
        raise ValueError(f"endpoint {value!r}: protocol {proto!r} is not one of {', '.join(_PROTOCOLS)}")
    if proto == "unixsock-stream":
        return value
    host, sep, port = addr.rpartition(":")
    if not sep or not host:
        raise ValueError(f"endpoint {value!r} has no port (want host:port)")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"endpoint {value!r}: port {port!r} is not a number in 0..65535")
    return value


Endpoint = Annotated[str, AfterValidator(_check_endpoint)]


def endpoint_host(endpoint: str) -> str:
    """The host part of ``proto/host:port`` (brackets of an IPv6 literal removed)."""
    m = _ENDPOINT.match(endpoint)
    addr = m["addr"] if m else endpoint
    return addr.rpartition(":")[0].strip("[]")


def is_unspecified(endpoint: str) -> bool:
    """True for a listen endpoint on all interfaces (``0.0.0.0`` or ``[::]``)."""
    try:
        return ipaddress.ip_address(endpoint_host(endpoint)).is_unspecified
    except ValueError:
        return False


class ZenohSettings(BaseModel):
    """One Zenoh session's settings (one site's domain, or one side of the relay).

    ``expected_delay`` is the expected one-way delay in seconds over this session's own links; leave it
    0 when those links are local (the relay adds the long delay above Zenoh, not inside it).
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[Endpoint] = Field(default_factory=list)
    connect: list[Endpoint] = Field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = True
    shared_memory: bool = False
    expected_delay: Annotated[float, Field(ge=0.0, le=86_400.0)] = 0.0
    allow_any_interface: bool = False
    """Allow listening on 0.0.0.0 / [::] (refused by default: a site's domain should not be reachable
    from everywhere by accident)."""
    json5_file: Path | None = None
    """A hand-written Zenoh JSON5 config whose non-default values override ours."""

    @model_validator(mode="after")
    def _check(self) -> ZenohSettings:
        if not self.allow_any_interface:
            for e in self.listen:
                if is_unspecified(e):
                    raise ValueError(
                        f"listen endpoint {e!r} binds every interface; "
                        "use 127.0.0.1 or set allow_any_interface"
                    )
        if self.mode == "client" and not self.connect:
            raise ValueError("a client session needs at least one connect endpoint")
        return self


@dataclass(frozen=True)
class LinkTimeouts:
    open_ms: int
    accept_ms: int
    lease_ms: int


def link_timeouts(expected_delay: float) -> LinkTimeouts:
    """Open/accept timeouts and lease for an expected one-way transport delay (seconds)."""
    if not (math.isfinite(expected_delay) and expected_delay >= 0):
        raise ValueError(f"expected_delay must be a non-negative number of seconds, got {expected_delay!r}")
    open_ms = max(BASE_TIMEOUT_MS, math.ceil(OPEN_FACTOR * expected_delay * 1000))
    lease_ms = max(BASE_TIMEOUT_MS, math.ceil(LEASE_FACTOR * expected_delay * 1000))
    return LinkTimeouts(open_ms=open_ms, accept_ms=open_ms, lease_ms=lease_ms)


def config_entries(settings: ZenohSettings) -> dict[str, str]:
    """The ``path → JSON5 value`` entries :func:`build_config` inserts (pure)."""
    t = link_timeouts(settings.expected_delay)
    entries = {
        "mode": json.dumps(settings.mode),
        "listen/endpoints": json.dumps(list(settings.listen)),
        "connect/endpoints": json.dumps(list(settings.connect)),
        "scouting/multicast/enabled": json.dumps(settings.multicast_scouting),
        "scouting/gossip/enabled": json.dumps(settings.gossip),
        "transport/shared_memory/enabled": json.dumps(settings.shared_memory),
        "transport/unicast/open_timeout": str(t.open_ms),
        "transport/unicast/accept_timeout": str(t.accept_ms),
        "transport/link/tx/lease": str(t.lease_ms),
    }
    return entries


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` for ``settings``; :class:`SettingsError` if Zenoh refuses a value or the
    override file."""
    config = zenoh.Config()
    for key, value in config_entries(settings).items():
        _insert(config, key, value, "settings")
    if settings.json5_file is not None:
        for key, value in override_entries(settings.json5_file).items():
            _insert(config, key, value, str(settings.json5_file))
    return config


def override_entries(path: str | Path) -> dict[str, str]:
    """The entries of a Zenoh JSON5 file that differ from Zenoh's defaults, as ``path → JSON`` values."""
    try:
        user = json.loads(str(zenoh.Config.from_file(str(path))))
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise SettingsError(f"{path}: not a usable Zenoh config: {exc}") from None
    default = json.loads(str(zenoh.Config()))
    out: dict[str, str] = {}
    _diff(user, default, "", out)
    return out


def _diff(user: Any, default: Any, prefix: str, out: dict[str, str]) -> None:
    if isinstance(user, dict) and isinstance(default, dict):
        for k, v in user.items():
            _diff(v, default.get(k), f"{prefix}/{k}" if prefix else k, out)
    elif user != default:
        out[prefix] = json.dumps(user)


def _insert(config: zenoh.Config, key: str, value: str, source: str) -> None:
    try:
        config.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise SettingsError(f"{source}: Zenoh refuses {key} = {value}: {exc}", (key,)) from None


def free_loopback_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` on a port free right now (for tests and the scenario runner; another
    process may still take it before it is bound)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """``zenoh.open(build_config(settings))``."""
    return zenoh.open(build_config(settings))


def is_matching(publisher: zenoh.Publisher) -> bool:
    """Whether ``publisher`` has a matching subscriber now (``matching_status`` is a ``MatchingStatus``
    at run time; the shipped type stubs call it a bool, so accept both)."""
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


def wait_matching(publisher: zenoh.Publisher, timeout: float) -> bool:
    """Block until ``publisher`` has a matching subscriber (or ``timeout`` seconds pass); return whether
    it has. Publish only after this: Zenoh drops samples silently while no subscriber is known."""
    if is_matching(publisher):
        return True
    matched = threading.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            matched.set()

    listener = publisher.declare_matching_listener(on_status)
    try:
        return is_matching(publisher) or matched.wait(timeout)
    finally:
        listener.undeclare()
