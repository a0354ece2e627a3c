"""A ``zenoh.Config`` built from our validated settings, with timeouts derived from the link delay.

Each site is its own Zenoh domain (docs/architecture.md#deploy-layouts): explicit listen and connect endpoints
(loopback unless the
deployment says otherwise), multicast scouting off, shared memory off unless asked for. :class:`ZenohSettings`
is the TOML-facing model (a ``[zenoh]``-style table in a daemon's config); :func:`build_config` turns it
into a ``zenoh.Config``; :func:`config_entries` is the pure part (the ``key → JSON5 value`` entries we set),
handy for logging and tests.

Timeouts (docs/architecture.md#link-timeouts). With an expected one-way delay ``D`` between the two ends of a
Zenoh link (a
transport-level delay, as in direct mode over a long link; the netem relay keeps its own links short):
open and accept timeouts ``max(10 s, 7 D)`` and lease ``max(10 s, 6 D)``, i.e. comfortably above the
4 D and 2 D that a handshake and a keep-alive need. At D = 5 s that is the 35 s / 30 s measured to hold.

Authentication and access control (docs/architecture.md#deploy-layouts, multi-site deployment).
:class:`TlsSettings` gives a
session its root CA, its own certificate and key, mutual TLS and name verification, for ``tls/``
endpoints; :class:`AccessControl` is a deny-by-default (or allow-by-default) list of rules by key
expression, message kind and direction (ingress/egress), each for named subjects matched by the
certificate common name of the far end and/or the local network interface. Both are mostly for a site's
router; :func:`site_access_control` builds the ACL docs/architecture.md#deploy-layouts describes (a site's own
stations publish
its link direction and hear the other; the far site the reverse; local keys never cross).
:func:`config_entries` writes them as Zenoh 1.10's ``transport/link/tls/*`` and ``access_control``.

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
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    FilePath,
    ValidationInfo,
    field_validator,
    model_validator,
)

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

_TLS_PROTOCOLS: Final = ("tls", "quic")
_ACL_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_NAME = re.compile(r"^[^\x00-\x1f\x7f]{1,255}$")


def _check_key_expr(value: str) -> str:
    try:
        zenoh.KeyExpr(value)
    except zenoh.ZError as exc:
        raise ValueError(f"not a Zenoh key expression: {exc}") from None
    return value


def _check_acl_id(value: str) -> str:
    if not _ACL_ID.match(value):
        raise ValueError(f"id {value!r} must match {_ACL_ID.pattern}")
    return value


def _check_name(value: str) -> str:
    if not _NAME.match(value) or value != value.strip():
        raise ValueError(f"{value!r} must be 1..255 printable characters without surrounding spaces")
    return value


KeyExpression = Annotated[str, AfterValidator(_check_key_expr)]
AclId = Annotated[str, AfterValidator(_check_acl_id)]
Name = Annotated[str, AfterValidator(_check_name)]
AclMessage = Literal[
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
"""The message kinds Zenoh 1.10's access control filters."""
Flow = Literal["ingress", "egress"]
PUBLISH: Final[tuple[AclMessage, ...]] = ("put", "delete")
SUBSCRIBE: Final[tuple[AclMessage, ...]] = ("declare_subscriber",)
BOTH_FLOWS: Final[tuple[Flow, ...]] = ("ingress", "egress")


def uses_tls(endpoint: str) -> bool:
    """True for ``tls/...`` and ``quic/...`` endpoints (the ones that need certificates)."""
    return endpoint.split("/", 1)[0] in _TLS_PROTOCOLS


class TlsSettings(BaseModel):
    """TLS for the session's ``tls/`` (and ``quic/``) links.

    One identity per node: ``certificate`` and ``private_key`` (PEM) serve both when this node listens
    (its server certificate) and when it connects (its client certificate under mutual TLS). The far end
    must present a certificate signed by ``root_ca_certificate``; with ``mutual`` a listener demands one
    from every node that connects, and its common name becomes the subject that access control rules
    match (``cert_common_names``).
    """

    model_config = ConfigDict(extra="forbid")

    root_ca_certificate: FilePath
    certificate: FilePath | None = None
    private_key: FilePath | None = None
    mutual: bool = True
    """Mutual TLS: a listener refuses nodes without a certificate from the root CA."""
    verify_name_on_connect: bool = True
    """Check that the certificate of the node we connect to names the host of the connect endpoint
    (a DNS name or IP address in its subject alternative names)."""
    close_link_on_expiration: bool = False
    """Close a link when the far end's certificate expires (instead of keeping it until it drops)."""

    @model_validator(mode="after")
    def _pair(self) -> TlsSettings:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("tls.certificate and tls.private_key go together: give both or neither")
        if self.mutual and self.certificate is None:
            raise ValueError("mutual TLS needs this node's own tls.certificate and tls.private_key")
        return self


class AclSubject(BaseModel):
    """Who a rule applies to: the far end's certificate common name and/or the local interface the link
    uses. Within a list any value matches; across the two lists both must (Zenoh's semantics)."""

    model_config = ConfigDict(extra="forbid")

    id: AclId
    cert_common_names: list[Name] = Field(default_factory=list)
    interfaces: list[Name] = Field(default_factory=list)

    @model_validator(mode="after")
    def _not_everyone(self) -> AclSubject:
        if not self.cert_common_names and not self.interfaces:
            raise ValueError(
                f"subject {self.id!r} names no cert_common_names and no interfaces: it would match every "
                "node (use default_permission for that)"
            )
        return self


class AclRule(BaseModel):
    """Allow (or deny) ``messages`` on ``key_exprs`` in the given ``flows`` for ``subjects``.

    ``ingress`` is what the subject sends to this node, ``egress`` what this node sends to it. A key
    expression in a rule covers a message whose key (or, for a declaration, whose whole key expression)
    it includes: ``mmt/up/**`` covers a subscription on ``mmt/up/jobs/*`` but not one on ``mmt/**``.
    """

    model_config = ConfigDict(extra="forbid")

    id: AclId
    subjects: Annotated[list[AclId], Field(min_length=1)]
    key_exprs: Annotated[list[KeyExpression], Field(min_length=1)]
    messages: Annotated[list[AclMessage], Field(min_length=1)] = Field(
        default_factory=lambda: [*PUBLISH, *SUBSCRIBE]
    )
    flows: Annotated[list[Flow], Field(min_length=1)] = Field(default_factory=lambda: list(BOTH_FLOWS))
    permission: Literal["allow", "deny"] = "allow"


class AccessControl(BaseModel):
    """Zenoh access control: anything no rule allows is refused (or, with ``default_permission =
    "allow"``, anything no rule denies passes). An explicit deny beats an explicit allow."""

    model_config = ConfigDict(extra="forbid")

    default_permission: Literal["deny", "allow"] = "deny"
    subjects: list[AclSubject] = Field(default_factory=list)
    rules: list[AclRule] = Field(default_factory=list)

    @field_validator("subjects")
    @classmethod
    def _unique_subjects(cls, subjects: list[AclSubject]) -> list[AclSubject]:
        _unique([s.id for s in subjects], "subject")
        return subjects

    @field_validator("rules")
    @classmethod
    def _known_subjects(cls, rules: list[AclRule], info: ValidationInfo) -> list[AclRule]:
        _unique([r.id for r in rules], "rule")
        known = {s.id for s in info.data.get("subjects", [])}
        for rule in rules:
            unknown = [s for s in rule.subjects if s not in known]
            if unknown:
                raise ValueError(
                    f"rule {rule.id!r} names unknown subject(s) {unknown}; known: {sorted(known)}"
                )
        return rules

    @property
    def uses_certificates(self) -> bool:
        return any(s.cert_common_names for s in self.subjects)

    def zenoh_json(self) -> dict[str, Any]:
        """The ``access_control`` section of a Zenoh 1.10 config (one policy per rule)."""
        return {
            "enabled": True,
            "default_permission": self.default_permission,
            "rules": [
                {
                    "id": r.id,
                    "permission": r.permission,
                    "flows": list(r.flows),
                    "messages": list(r.messages),
                    "key_exprs": list(r.key_exprs),
                }
                for r in self.rules
            ],
            "subjects": [
                {"id": s.id}
                | ({"cert_common_names": list(s.cert_common_names)} if s.cert_common_names else {})
                | ({"interfaces": list(s.interfaces)} if s.interfaces else {})
                for s in self.subjects
            ],
            "policies": [{"id": r.id, "rules": [r.id], "subjects": list(r.subjects)} for r in self.rules],
        }


def _unique(ids: list[str], what: str) -> None:
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise ValueError(f"{what} id {i!r} is used twice")
        seen.add(i)


def site_access_control(
    *,
    sends: str,
    receives: str,
    stations: list[str],
    far_site: list[str],
    local: str | None = None,
    interfaces: list[str] | None = None,
    relay_stats: str | None = None,
) -> AccessControl:
    """The ACL of one site's router (docs/architecture.md#deploy-layouts), deny by default.

    ``stations`` are the certificate common names of this site's own nodes: they may publish on
    ``sends`` (e.g. ``mmt/up/**`` at the operator site) and subscribe to ``receives``; ``far_site`` names
    the other site's router (or the netem relay), which may publish ``receives`` and subscribe to
    ``sends``. Each side also hears of the other's subscriptions (so its publishers see a match) and
    receives what it subscribed to. ``local`` (e.g. ``mmt/input/**``) is open between this site's stations
    only, so local keys never cross. ``interfaces`` further restricts the stations to links on these
    local interfaces. ``relay_stats`` (``mmt/netem/stats``) lets the far site answer queries there and
    the stations ask: the netem relay's counters, which it serves as a queryable in each domain; nothing
    else is served or asked across.
    """
    mine, far = "site-stations", "far-site"
    subjects = [
        AclSubject(id=mine, cert_common_names=stations, interfaces=interfaces or []),
        AclSubject(id=far, cert_common_names=far_site),
    ]

    def rule(rid: str, who: str, flow: Flow, messages: tuple[AclMessage, ...], key: str) -> AclRule:
        return AclRule(id=rid, subjects=[who], flows=[flow], messages=list(messages), key_exprs=[key])

    rules = [
        rule("stations-publish", mine, "ingress", PUBLISH, sends),
        rule("stations-subscribe", mine, "ingress", SUBSCRIBE, receives),
        rule("stations-receive", mine, "egress", PUBLISH, receives),
        rule("stations-hear-subscribers", mine, "egress", SUBSCRIBE, sends),
        rule("far-site-publish", far, "ingress", PUBLISH, receives),
        rule("far-site-subscribe", far, "ingress", SUBSCRIBE, sends),
        rule("far-site-receive", far, "egress", PUBLISH, sends),
        rule("far-site-hear-subscribers", far, "egress", SUBSCRIBE, receives),
    ]
    if relay_stats is not None:
        rules += [
            rule("stations-query-relay", mine, "ingress", ("query",), relay_stats),
            rule("stations-hear-relay", mine, "egress", ("declare_queryable", "reply"), relay_stats),
            rule("far-site-serve-stats", far, "ingress", ("declare_queryable", "reply"), relay_stats),
            rule("far-site-stats-queries", far, "egress", ("query",), relay_stats),
        ]
    if local is not None:
        rules.append(
            AclRule(
                id="site-local",
                subjects=[mine],
                key_exprs=[local],
                messages=[*PUBLISH, *SUBSCRIBE, "query", "declare_queryable", "reply"],
            )
        )
    return AccessControl(default_permission="deny", subjects=subjects, rules=rules)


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
    tls: TlsSettings | None = Field(default=None, validate_default=True)
    """Certificates for ``tls/`` endpoints (required when there are any)."""
    access_control: AccessControl | None = Field(default=None, validate_default=True)
    """What the nodes this session links with may send and receive (mostly for routers)."""

    @field_validator("tls")
    @classmethod
    def _tls_for_endpoints(cls, tls: TlsSettings | None, info: ValidationInfo) -> TlsSettings | None:
        listen = [e for e in info.data.get("listen", []) if uses_tls(e)]
        connect = [e for e in info.data.get("connect", []) if uses_tls(e)]
        if tls is None and (listen or connect):
            raise ValueError(
                f"endpoint {(listen + connect)[0]!r} uses TLS: give tls.root_ca_certificate (and this node's "
                "tls.certificate and tls.private_key)"
            )
        if tls is not None and listen and tls.certificate is None:
            raise ValueError(f"listening on {listen[0]!r} needs tls.certificate and tls.private_key")
        return tls

    @field_validator("access_control")
    @classmethod
    def _acl_needs_tls(cls, acl: AccessControl | None, info: ValidationInfo) -> AccessControl | None:
        if acl is not None and acl.uses_certificates and info.data.get("tls") is None:
            raise ValueError(
                "access_control subjects match certificate common names, but no tls is configured "
                "(without TLS no node has a certificate to match)"
            )
        return acl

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
    if settings.tls is not None:
        entries.update(tls_entries(settings.tls))
    if settings.access_control is not None:
        entries["access_control"] = json.dumps(settings.access_control.zenoh_json())
    return entries


def tls_entries(tls: TlsSettings) -> dict[str, str]:
    """Zenoh 1.10's ``transport/link/tls/*`` entries for ``tls`` (one identity for listening and
    connecting)."""
    prefix = "transport/link/tls"
    out = {
        f"{prefix}/root_ca_certificate": json.dumps(str(tls.root_ca_certificate)),
        f"{prefix}/enable_mtls": json.dumps(tls.mutual),
        f"{prefix}/verify_name_on_connect": json.dumps(tls.verify_name_on_connect),
        f"{prefix}/close_link_on_expiration": json.dumps(tls.close_link_on_expiration),
    }
    if tls.certificate is not None and tls.private_key is not None:
        for role in ("listen", "connect"):
            out[f"{prefix}/{role}_certificate"] = json.dumps(str(tls.certificate))
            out[f"{prefix}/{role}_private_key"] = json.dumps(str(tls.private_key))
    return out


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
