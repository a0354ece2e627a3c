"""Every Zenoh key expression mmt uses, built and parsed in one place.

Layout (``/``-separated, no leading or trailing ``/``, the most variable chunk last, nothing under ``@``,
which is Zenoh's admin space)::

    link keys: the netem relay forwards mmt/up/** input → avatar and mmt/down/** avatar → input
      mmt/up/jobs/<job_id>              JobRequest        (re-sent until a JobAck arrives)
      mmt/up/cancel/<job_id>            JobCancel
      mmt/up/acks/<job_id>              ResultAck         (the input has the final result)
      mmt/up/heartbeat/<site>           Heartbeat from the input site
      mmt/down/acks/<job_id>            JobAck            (the avatar has stored the job)
      mmt/down/jobs/<job_id>/status     JobStatus         (whole snapshots with a sequence number)
      mmt/down/jobs/<job_id>/result     JobResult         (re-sent until a ResultAck arrives)
      mmt/down/world                    WorldState        (object poses as the avatar perceives them)
      mmt/down/heartbeat/<site>         Heartbeat from the avatar site

    local keys: never cross the link
      mmt/input/...                     operator-site traffic (device poses, force feedback)
      mmt/avatar/...                    remote-site traffic (farm, robot interface)
      mmt/netem/stats                   the relay's counters (a queryable on each side)

Job ids are canonical UUID strings (lower-case, hyphenated), so a key names exactly one job. A job's key
puts the id before the message kind (``jobs/<id>/status``) so that one subscription on
``mmt/down/jobs/<id>/**`` follows one job.

:func:`parse` turns a link key back into a :class:`LinkKey`; it and every builder raise :class:`BadKey`
(a ``ValueError``) on anything malformed. :func:`key_matches` is a small pure matcher for the ``*`` and
``**`` wildcards, used where Zenoh is not at hand (the link model's per-key rules).
"""

from __future__ import annotations

import re
import uuid
from dataclasses import dataclass
from enum import StrEnum
from typing import Final

ROOT: Final = "mmt"
UP: Final = "mmt/up"
DOWN: Final = "mmt/down"
UP_ALL: Final = "mmt/up/**"
DOWN_ALL: Final = "mmt/down/**"
INPUT_LOCAL: Final = "mmt/input"
AVATAR_LOCAL: Final = "mmt/avatar"
NETEM_STATS: Final = "mmt/netem/stats"
DEVICE_POSE: Final = "mmt/input/device/pose"
FORCE_FEEDBACK: Final = "mmt/input/device/force"

# Subscription patterns for each kind of link message.
JOB_REQUESTS: Final = "mmt/up/jobs/*"
JOB_CANCELS: Final = "mmt/up/cancel/*"
RESULT_ACKS: Final = "mmt/up/acks/*"
HEARTBEATS_UP: Final = "mmt/up/heartbeat/*"
JOB_ACKS: Final = "mmt/down/acks/*"
JOB_STATUSES: Final = "mmt/down/jobs/*/status"
JOB_RESULTS: Final = "mmt/down/jobs/*/result"
JOBS_DOWN: Final = "mmt/down/jobs/**"
WORLD: Final = "mmt/down/world"
HEARTBEATS_DOWN: Final = "mmt/down/heartbeat/*"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")
_SITE = re.compile(r"^[a-z][a-z0-9_\-]{0,31}$")


class BadKey(ValueError):
    """A key expression or key chunk that is not one of ours (bad job id, bad site, unknown layout)."""


class Kind(StrEnum):
    """What a link key carries."""

    JOB_REQUEST = "job_request"
    JOB_CANCEL = "job_cancel"
    RESULT_ACK = "result_ack"
    HEARTBEAT_UP = "heartbeat_up"
    JOB_ACK = "job_ack"
    JOB_STATUS = "job_status"
    JOB_RESULT = "job_result"
    WORLD = "world"
    HEARTBEAT_DOWN = "heartbeat_down"

    @property
    def message_type(self) -> str:
        """The name of the message class (``common.messages``) sent on keys of this kind."""
        return MESSAGE_TYPE[self]

    @property
    def uplink(self) -> bool:
        return self in _UP_KINDS


MESSAGE_TYPE: Final[dict[Kind, str]] = {
    Kind.JOB_REQUEST: "JobRequest",
    Kind.JOB_CANCEL: "JobCancel",
    Kind.RESULT_ACK: "ResultAck",
    Kind.HEARTBEAT_UP: "Heartbeat",
    Kind.JOB_ACK: "JobAck",
    Kind.JOB_STATUS: "JobStatus",
    Kind.JOB_RESULT: "JobResult",
    Kind.WORLD: "WorldState",
    Kind.HEARTBEAT_DOWN: "Heartbeat",
}
_UP_KINDS = frozenset({Kind.JOB_REQUEST, Kind.JOB_CANCEL, Kind.RESULT_ACK, Kind.HEARTBEAT_UP})
PATTERN: Final[dict[Kind, str]] = {
    Kind.JOB_REQUEST: JOB_REQUESTS,
    Kind.JOB_CANCEL: JOB_CANCELS,
    Kind.RESULT_ACK: RESULT_ACKS,
    Kind.HEARTBEAT_UP: HEARTBEATS_UP,
    Kind.JOB_ACK: JOB_ACKS,
    Kind.JOB_STATUS: JOB_STATUSES,
    Kind.JOB_RESULT: JOB_RESULTS,
    Kind.WORLD: WORLD,
    Kind.HEARTBEAT_DOWN: HEARTBEATS_DOWN,
}
"""The subscription pattern of each kind: every key :func:`parse` gives that kind matches it, and a key
that matches it but does not parse is a malformed key of that kind."""


@dataclass(frozen=True)
class LinkKey:
    """A parsed link key: its kind and, for per-job keys, the job id; for heartbeats, the site."""

    kind: Kind
    job_id: str | None = None
    site: str | None = None


# ---------------------------------------------------------------------------------------------- ids
def new_job_id() -> str:
    """A fresh job id (random UUID, canonical form)."""
    return str(uuid.uuid4())


def validate_job_id(job_id: object) -> str:
    """Return ``job_id`` if it is a canonical UUID string (lower-case, hyphenated), else raise."""
    if not isinstance(job_id, str):
        raise BadKey(f"job id must be a string, got {type(job_id).__name__}")
    try:
        canonical = str(uuid.UUID(job_id))
    except ValueError:
        raise BadKey(f"job id must be a UUID, got {job_id[:64]!r}") from None
    if canonical != job_id:
        raise BadKey(f"job id must be a canonical UUID (lower-case, hyphenated), got {job_id[:64]!r}")
    return job_id


def validate_site(site: object) -> str:
    """A site name used in heartbeat keys: lower-case letter first, then ``[a-z0-9_-]``, ≤ 32 chars."""
    if not isinstance(site, str) or not _SITE.match(site):
        raise BadKey(f"site must match {_SITE.pattern}, got {site!r}")
    return site


# ---------------------------------------------------------------------------------------------- builders
def job_request(job_id: str) -> str:
    return f"{UP}/jobs/{validate_job_id(job_id)}"


def job_cancel(job_id: str) -> str:
    return f"{UP}/cancel/{validate_job_id(job_id)}"


def result_ack(job_id: str) -> str:
    return f"{UP}/acks/{validate_job_id(job_id)}"


def heartbeat_up(site: str = "input") -> str:
    return f"{UP}/heartbeat/{validate_site(site)}"


def job_ack(job_id: str) -> str:
    return f"{DOWN}/acks/{validate_job_id(job_id)}"


def job_status(job_id: str) -> str:
    return f"{DOWN}/jobs/{validate_job_id(job_id)}/status"


def job_result(job_id: str) -> str:
    return f"{DOWN}/jobs/{validate_job_id(job_id)}/result"


def job_down_all(job_id: str) -> str:
    """Everything the avatar says about one job (status and result)."""
    return f"{DOWN}/jobs/{validate_job_id(job_id)}/**"


def world() -> str:
    return WORLD


def heartbeat_down(site: str = "avatar") -> str:
    return f"{DOWN}/heartbeat/{validate_site(site)}"


def local(site: str, *chunks: str) -> str:
    """A local key under ``mmt/input`` or ``mmt/avatar`` (``site`` is ``"input"`` or ``"avatar"``)."""
    if site not in ("input", "avatar"):
        raise BadKey(f"local keys live under the input or avatar site, got {site!r}")
    if not chunks:
        raise BadKey("a local key needs at least one chunk after the site")
    for c in chunks:
        _check_chunk(c)
    return "/".join((ROOT, site, *chunks))


# ---------------------------------------------------------------------------------------------- parsing
def parse(key: str) -> LinkKey:
    """Parse a concrete link key (no wildcards) into its kind and job id or site; raise on anything else."""
    check_key(key)
    c = key.split("/")
    if len(c) < 3 or c[0] != ROOT or c[1] not in ("up", "down"):
        raise BadKey(f"not a link key (want mmt/up/... or mmt/down/...): {key!r}")
    up = c[1] == "up"
    rest = c[2:]
    match (up, rest):
        case (True, ["jobs", job]):
            return LinkKey(Kind.JOB_REQUEST, job_id=validate_job_id(job))
        case (True, ["cancel", job]):
            return LinkKey(Kind.JOB_CANCEL, job_id=validate_job_id(job))
        case (True, ["acks", job]):
            return LinkKey(Kind.RESULT_ACK, job_id=validate_job_id(job))
        case (True, ["heartbeat", site]):
            return LinkKey(Kind.HEARTBEAT_UP, site=validate_site(site))
        case (False, ["acks", job]):
            return LinkKey(Kind.JOB_ACK, job_id=validate_job_id(job))
        case (False, ["jobs", job, "status"]):
            return LinkKey(Kind.JOB_STATUS, job_id=validate_job_id(job))
        case (False, ["jobs", job, "result"]):
            return LinkKey(Kind.JOB_RESULT, job_id=validate_job_id(job))
        case (False, ["world"]):
            return LinkKey(Kind.WORLD)
        case (False, ["heartbeat", site]):
            return LinkKey(Kind.HEARTBEAT_DOWN, site=validate_site(site))
    raise BadKey(f"unknown link key layout: {key!r}")


def check_key(key: str, *, wildcards: bool = False) -> str:
    """Validate the general form: ``/``-separated non-empty chunks, no admin space (``@``), and no
    wildcards unless ``wildcards`` (then whole-chunk ``*`` and ``**`` only). Returns ``key``."""
    if not isinstance(key, str) or not key:
        raise BadKey(f"a key must be a non-empty string, got {key!r}")
    if len(key) > 1024:
        raise BadKey(f"key is longer than 1024 characters ({len(key)})")
    for chunk in key.split("/"):
        if wildcards and chunk in ("*", "**"):
            continue
        _check_chunk(chunk, key)
    return key


def is_uplink(key: str) -> bool:
    """True for keys under ``mmt/up/`` (what the relay forwards from the input to the avatar)."""
    return key.startswith(UP + "/")


def is_downlink(key: str) -> bool:
    """True for keys under ``mmt/down/`` (what the relay forwards from the avatar to the input)."""
    return key.startswith(DOWN + "/")


def key_matches(pattern: str, key: str) -> bool:
    """Whether the concrete ``key`` is included in ``pattern``, where a ``*`` chunk matches exactly one
    chunk and a ``**`` chunk zero or more (Zenoh's semantics for these two wildcards)."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    head = p[0]
    if head == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (head == "*" or head == k[0]) and _match(p[1:], k[1:])


def _check_chunk(chunk: str, key: str | None = None) -> None:
    where = f" in {key!r}" if key is not None else ""
    if not chunk:
        raise BadKey(f"empty key chunk (leading, trailing or double '/'){where}")
    if not _CHUNK.match(chunk):
        raise BadKey(f"key chunk {chunk[:64]!r} has characters outside [A-Za-z0-9_.-]{where}")
