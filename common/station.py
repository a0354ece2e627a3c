"""What both station daemons are made of: link intake, publishing, heartbeats, threads, HTTP, closing.

Nothing here knows what a station does with a job. A station daemon (``avatar_station.daemon``,
``input_station.daemon``) is a :class:`Station` that names its routes (one table from the kind of a link
key to its handler), its counters and its refusal bookkeeping; this class runs the rest:

- **intake**: Zenoh callbacks only queue (:class:`common.transport.Transport`); one supervised thread
  drains the queue into :meth:`Station._handle`, which parses the key once, picks the route of its kind,
  decodes the payload as that kind's message and checks that it names the job (or site) its key names
  (:func:`decode_sample`, the one place this is done) before the handler sees it. Anything refused goes
  to :meth:`Station._refused` with a reason code (``bad_key``, the codec's reasons, ``id_mismatch``); a
  key outside every route's pattern is not ours and is ignored;
- **publishing** (:meth:`Station._publish`): encode and put, count, and log a failure instead of raising;
- **heartbeats**: one goes out every :func:`common.custody.heartbeat_interval` on the station's own
  heartbeat key, and those from the other site feed :attr:`Station.peer` (:class:`common.custody.Liveness`);
- **threads** under a :class:`common.runner.Supervisor` and duties on :class:`common.runner.Timers`;
- **HTTP** (:class:`common.service.HttpServer`) and :meth:`Station.close_link`: HTTP first, then whatever
  uses the session, then the session (within its timeout), then the threads (within one deadline).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Self, TypeVar

from common import codec, keys
from common.custody import Liveness, heartbeat_interval
from common.messages import Heartbeat, WireMessage
from common.runner import Supervisor, Timers
from common.service import HttpServer, HttpSettings
from common.transport import Received, Transport
from common.zenoh_config import ZenohSettings

log = logging.getLogger(__name__)
M = TypeVar("M", bound=WireMessage)


# ---------------------------------------------------------------------------------------------- validation
@dataclass(frozen=True)
class Refusal:
    """A sample that is not used: the job its key names (None if the key does not parse), a reason code
    and a message for people (and for a ``rejected`` job's error)."""

    job_id: str | None
    reason: str
    message: str


@dataclass(frozen=True)
class Decoded(Generic[M]):
    """A sample that passed: its parsed key and its message."""

    link: keys.LinkKey
    message: M


def decode_sample(
    key: str, payload: bytes, expect: type[M], *, max_size: int, kind: keys.Kind | None = None
) -> Decoded[M] | Refusal:
    """Parse ``key`` (of ``kind``, if given), decode ``payload`` as ``expect`` and check that the message
    names the job and the site its key names: a payload never redirects itself to someone else's job.
    Never raises."""
    name = expect.__name__
    try:
        link = keys.parse(key)
    except keys.BadKey as exc:
        return Refusal(None, "bad_key", f"{name}: {exc}")
    if kind is not None and link.kind != kind:
        return Refusal(None, "bad_key", f"{name}: {key!r} is not a {kind.value} key")
    try:
        message = codec.decode(payload, expect=expect, max_size=max_size)
    except codec.WireError as exc:
        where = f" ({exc.field})" if exc.field else ""
        return Refusal(link.job_id, str(exc.reason), f"{name}: {exc.message}{where}")
    named_job = getattr(message, "job_id", link.job_id)
    if link.job_id is not None and named_job != link.job_id:
        detail = f"{name}: the message names job {named_job}, its key {key!r}"
        return Refusal(link.job_id, "id_mismatch", detail)
    named_site = getattr(message, "sender", link.site)
    if link.site is not None and named_site != link.site:
        detail = f"{name}: the message names site {named_site!r}, its key {key!r}"
        return Refusal(None, "id_mismatch", detail)
    return Decoded(link, message)


@dataclass(frozen=True)
class Route(Generic[M]):
    """What a station does with one kind of link key: decode as ``message`` and hand it to ``handler``;
    or, with ``message`` None, hand the raw sample to ``raw`` (a kind whose validation goes further, like
    the avatar's job requests, which call :func:`decode_sample` themselves)."""

    message: type[M] | None
    handler: Callable[[M], None] | None = None
    raw: Callable[[Received], None] | None = None


# ---------------------------------------------------------------------------------------------- the station
class Station:
    """The shared body of a station daemon (see the module docstring).

    ``uplink`` is True for the station that sends on ``mmt/up`` (the input station): it beats on
    ``mmt/up/heartbeat/<site>`` and hears ``mmt/down/heartbeat/*``, the avatar the other way round.
    ``counters`` are the subclass's names; ``published`` and ``heartbeats_received`` are added. ``tick`` is
    how often the timers look at their duties.
    """

    def __init__(
        self,
        *,
        name: str,
        site: str,
        uplink: bool,
        expected_delay: float,
        max_size: int,
        counters: Iterable[str],
        tick: float,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.name = name
        self.site = site
        self.clock = clock
        self.started_at = clock()
        self.max_size = max_size
        self.stop_event = threading.Event()
        self.counters: dict[str, int] = dict.fromkeys((*counters, "published", "heartbeats_received"), 0)
        self.peer = Liveness(expected_delay=expected_delay)
        self.transport: Transport | None = None
        self.http: HttpServer | None = None
        self._lock = threading.Lock()
        self._expected_delay = expected_delay
        self._beat_key = keys.heartbeat_up(site) if uplink else keys.heartbeat_down(site)
        self._heartbeat_seq = 0
        self._tick = tick
        self._supervisor = Supervisor(self.stop_event, owner=name)
        self._timers = Timers(clock)
        self._timers.every(heartbeat_interval(expected_delay), self._send_heartbeat)
        self._routes: dict[keys.Kind, Route[Any]] = {}
        hears = keys.Kind.HEARTBEAT_DOWN if uplink else keys.Kind.HEARTBEAT_UP
        self.route(hears, Heartbeat, self._on_heartbeat)

    # ------------------------------------------------------------------ what a subclass says
    def route(self, kind: keys.Kind, message: type[M], handler: Callable[[M], None]) -> None:
        """Samples on keys of ``kind`` are decoded as ``message`` and checked, then go to ``handler``."""
        self._routes[kind] = Route(message, handler=handler)

    def route_raw(self, kind: keys.Kind, handler: Callable[[Received], None]) -> None:
        """Samples on well-formed keys of ``kind`` go to ``handler`` as they are (it validates them)."""
        self._routes[kind] = Route(None, raw=handler)

    def every(self, interval: float, duty: Callable[[], None]) -> None:
        """Run ``duty`` on the timer thread every ``interval`` seconds (0: every tick), first at once."""
        self._timers.every(interval, duty)

    def _refused(self, refusal: Refusal, item: Received) -> None:
        """Record a refused sample (the subclass counts and stores it as its site does)."""
        raise NotImplementedError

    def _status_seqs(self) -> dict[str, int]:
        """The job sequence numbers a heartbeat reports (what this station has seen of each job)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ lifecycle
    def open_link(self, settings: ZenohSettings) -> Transport:
        """Open the Zenoh session, subscribe to every route's pattern, start the intake and timer threads."""
        self.transport = transport = Transport(settings, max_size=self.max_size)
        for kind in self._routes:
            transport.subscribe(keys.PATTERN[kind])
        self.spawn("intake", self._intake_loop)
        self.spawn("timers", lambda: self._timers.run(self.stop_event, self._tick))
        return transport

    def spawn(self, name: str, target: Callable[[], None]) -> None:
        """A supervised daemon thread (:class:`common.runner.Supervisor`)."""
        self._supervisor.spawn(name, target)

    def serve_http(self, app: Any, settings: HttpSettings) -> HttpServer:
        self.http = HttpServer(app, settings.host, settings.port).start()
        return self.http

    def close_link(self, *, unlink: Sequence[Callable[[], None]] = (), timeout: float = 10.0) -> None:
        """Stop: the stop event, HTTP, then ``unlink`` (what uses the session), the session (within the
        transport's close timeout), and the threads (within ``timeout`` seconds in all)."""
        self.stop_event.set()
        if self.http is not None:
            self.http.stop()
        for close in unlink:
            close()
        if self.transport is not None:
            self.transport.close()
        self._supervisor.join(timeout)

    @property
    def failure(self) -> str | None:
        """Why the station stopped itself (a thread it could not keep running), or None."""
        return self._supervisor.failure

    @property
    def status(self) -> str:
        """``ok``, ``stopping``, or ``failed`` (then :attr:`failure` says why)."""
        if self.failure is not None:
            return "failed"
        return "stopping" if self.stop_event.is_set() else "ok"

    def threads(self) -> dict[str, Any]:
        """The supervised threads and, if it gave up on one, why (for ``/health``)."""
        return {"failure": self.failure, **self._supervisor.snapshot()}

    def start(self) -> Self:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ intake
    def _intake_loop(self) -> None:
        assert self.transport is not None
        inbox = self.transport.inbox
        while not self.stop_event.is_set():
            item = inbox.get()
            if item is None:
                return
            try:
                self._handle(item)
            except Exception:
                log.exception("%s: could not handle a sample on %s", self.name, item.key)

    def _handle(self, item: Received) -> None:
        """One sample: dispatch on its parsed key, decode and validate once, hand over or refuse."""
        try:
            link = keys.parse(item.key)
        except keys.BadKey as exc:
            kind = next((k for k in self._routes if keys.key_matches(keys.PATTERN[k], item.key)), None)
            if kind is not None:  # under one of our subscriptions, but malformed
                self._refused(Refusal(None, "bad_key", f"{kind.message_type}: {exc}"), item)
            return
        route = self._routes.get(link.kind)
        if route is None:
            return  # not ours: nothing subscribes to it
        if route.message is None:
            assert route.raw is not None
            route.raw(item)
            return
        got = decode_sample(item.key, item.payload, route.message, max_size=self.max_size)
        if isinstance(got, Refusal):
            self._refused(got, item)
            return
        assert route.handler is not None
        route.handler(got.message)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    # ------------------------------------------------------------------ publishing and heartbeats
    def _publish(self, key: str, message: WireMessage) -> bool:
        """Encode and put ``message`` on ``key``; False (logged) if there is no link or the put fails."""
        if self.transport is None:
            return False
        try:
            self.transport.publish(key, message)
        except Exception:
            log.exception("%s: could not publish on %s", self.name, key)
            return False
        self._count("published")
        return True

    def _send_heartbeat(self) -> None:
        self._heartbeat_seq += 1
        with self._lock:
            last = self.peer.last_seq
        self._publish(
            self._beat_key,
            Heartbeat(
                sender=self.site,
                seq=self._heartbeat_seq,
                expected_delay=self._expected_delay,
                last_seen=last,
                status_seqs=self._status_seqs(),
            ),
        )

    def _on_heartbeat(self, beat: Heartbeat) -> None:
        """The peer is alive; its stated delay (which sets how often it beats) times our threshold for
        calling it unreachable, when it is longer than ours."""
        with self._lock:
            self.counters["heartbeats_received"] += 1
            self.peer.heard(self.clock(), beat.seq, beat.sent_at)
            delay = max(self._expected_delay, beat.expected_delay)
            if delay != self.peer.expected_delay:
                log.info(
                    "%s: the peer %s states a one-way delay of %.3f s (ours %.3f s): liveness uses %.3f s",
                    self.name,
                    beat.sender,
                    beat.expected_delay,
                    self._expected_delay,
                    delay,
                )
                self.peer.expected_delay = delay
