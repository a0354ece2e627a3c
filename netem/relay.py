"""The store-and-forward relay between the two sites' Zenoh domains.

One session in each domain. Samples on ``mmt/up/**`` in the input domain are republished in the avatar
domain, samples on ``mmt/down/**`` in the avatar domain in the input domain, each copy after the delay its
link model samples, with key, payload, encoding, attachment, kind (put or delete), priority, congestion
control and express flag preserved. Nothing else crosses. Message contents are never looked at.

Threads. Zenoh callbacks only stamp the arrival time, copy the sample and enqueue it. One scheduler thread
owns the link models and a heap of due deliveries: it pulls arrivals, runs them through the model, and
publishes each copy when it falls due (waiting on the inbox with the time to the next due copy as the
timeout, so it wakes for whichever comes first). It runs under a :class:`common.runner.Supervisor`: if it
raises it is logged and restarted (the heap survives), and if it keeps failing the relay reports
:attr:`Relay.failure` instead of silently forwarding nothing. The stats queryable only reads counters
under a lock. Each session is closed within ``close_timeout`` (:func:`common.runner.close_within`).

Stats. Each side answers a Zenoh query on ``mmt/netem/stats`` (``common.keys.NETEM_STATS``) with a JSON
object (encoding ``application/json``)::

    {"scenario": "haptics2", "seed": 0, "expected_delay": 0.85, "uptime": 12.5, "outage_anchors": {},
     "up":   {"received": 3, "delivered": 3, "dropped": 0, "dropped_by": {}, "duplicated": 0,
              "reordered": 0, "failed": 0, "unheard": 0, "in_flight": 0,
              "far_side_subscribers": true,
              "delay": {"count": 3, "mean": 0.80, "min": …, "p50": …, "p99": …, "max": …},
              "lateness": {…}},
     "down": {…}}

``far_side_subscribers`` says whether anything on the receiving side subscribes to that direction's keys
(until it does, Zenoh drops what the relay publishes there). ``outage_anchors`` maps each anchored
outage's key pattern (``after``) to the link time of the first message on it. ``uptime`` counts from
start to now, or to :meth:`Relay.close` once closed (the final stats a stopped relay writes).
:meth:`Relay.stats` returns the same dict.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common import keys
from common.runner import Supervisor, close_within
from common.zenoh_config import is_matching, open_session, wait_matching
from netem.config import RelayConfig
from netem.scenario import Direction, LinkSet, Scenario, load_scenario
from netem.stats import RelayStats

log = logging.getLogger(__name__)

_FROM = {"up": "input", "down": "avatar"}
_TO = {"up": "avatar", "down": "input"}
_PATTERN = {"up": keys.UP_ALL, "down": keys.DOWN_ALL}
_STOP = object()
_MAX_BATCH = 256


@dataclass(frozen=True)
class _Arrival:
    t: float
    direction: Direction
    key: str
    payload: bytes
    encoding: str
    attachment: bytes | None
    kind: zenoh.SampleKind
    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool

    @property
    def size(self) -> int:
        return len(self.key) + len(self.payload) + len(self.attachment or b"")


@dataclass(order=True)
class _Due:
    due: float
    seq: int
    arrival: _Arrival = field(compare=False)


class Relay:
    """The relay; ``start()`` opens everything, ``close()`` undoes it (also as a context manager).

    ``clock`` (monotonic seconds) is injectable for tests; link time is ``clock() − start time``.
    """

    def __init__(
        self,
        config: RelayConfig,
        scenario: Scenario | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.scenario = scenario if scenario is not None else load_scenario(config.scenario)
        self._clock = clock
        self._links = LinkSet(self.scenario, config.seed)
        self._stats = RelayStats()
        self._inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._heap: list[_Due] = []
        self._seq = itertools.count()
        self._sessions: dict[str, zenoh.Session] = {}
        self._probes: dict[str, zenoh.Publisher] = {}
        self._keep: list[Any] = []  # subscribers and queryables, alive as long as the relay
        self._stopping = threading.Event()
        self._supervisor = Supervisor(self._stopping, owner="relay")
        self._started = False
        self._t0 = 0.0
        self._t_end: float | None = None  # when close() stopped the clock
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Relay:
        if self._sessions:
            raise RuntimeError("relay already started")
        if self._closed:
            raise RuntimeError("relay is closed")
        self._t0 = self._clock()
        try:
            for side, settings in (("input", self.config.input), ("avatar", self.config.avatar)):
                self._sessions[side] = open_session(settings)
            self._check_separate()
            for direction in ("up", "down"):
                src, dst = self._sessions[_FROM[direction]], self._sessions[_TO[direction]]
                self._probes[direction] = dst.declare_publisher(_PATTERN[direction])
                self._keep.append(src.declare_subscriber(_PATTERN[direction], self._callback(direction)))
            for session in self._sessions.values():
                self._keep.append(session.declare_queryable(keys.NETEM_STATS, self._on_stats_query))
        except BaseException:
            self._close_sessions()
            raise
        self._started = True
        self._supervisor.spawn("netem-scheduler", self._run)
        log.info(
            "relay up: scenario %s (expected one-way delay %.3f s), seed %d",
            self.scenario.name,
            self.scenario.one_way_delay,
            self.config.seed,
        )
        return self

    def close(self, timeout: float | None = None) -> None:
        """Stop forwarding (copies still held are counted as dropped ``shutdown``) and close both sessions,
        waiting at most ``timeout`` (default ``config.close_timeout``) seconds for each."""
        if self._closed:
            return
        self._closed = True
        if self._started:
            self._t_end = self._clock()
        timeout = self.config.close_timeout if timeout is None else timeout
        self._stopping.set()
        if self._started:
            self._inbox.put(_STOP)
            self._supervisor.join(timeout)
        for item in self._heap:
            self._stats.abandoned(item.arrival.direction)
        self._heap.clear()
        self._close_sessions(timeout)
        log.info("relay closed")

    @property
    def failure(self) -> str | None:
        """Why the relay stopped forwarding (its scheduler thread kept failing), or None."""
        return self._supervisor.failure

    def __enter__(self) -> Relay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ observation
    def stats(self) -> dict[str, Any]:
        snap: dict[str, Any] = {
            "scenario": self.scenario.name,
            "seed": self.config.seed,
            "expected_delay": self.scenario.one_way_delay,
            "uptime": self.uptime,
            "outage_anchors": dict(self._links.anchors),
        }
        counters = self._stats.snapshot()
        for direction in ("up", "down"):
            probe = self._probes.get(direction)
            matching = False
            if probe is not None and not self._closed:
                try:
                    matching = is_matching(probe)
                except zenoh.ZError:
                    matching = False
            snap[direction] = counters[direction] | {"far_side_subscribers": matching}
        return snap

    @property
    def uptime(self) -> float:
        """Seconds the relay has forwarded (to its close, once closed; 0 before it started)."""
        if not self._started:
            return 0.0
        end = self._t_end if self._t_end is not None else self._clock()
        return end - self._t0

    def wait_far_side(self, direction: Direction, timeout: float) -> bool:
        """Wait until the receiving side of ``direction`` has a subscriber to its keys."""
        return wait_matching(self._probes[direction], timeout)

    # ------------------------------------------------------------------ Zenoh callbacks (enqueue only)
    def _callback(self, direction: Direction) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            attachment = sample.attachment
            self._inbox.put(
                _Arrival(
                    t=self._clock(),
                    direction=direction,
                    key=str(sample.key_expr),
                    payload=sample.payload.to_bytes(),
                    encoding=str(sample.encoding),
                    attachment=None if attachment is None else attachment.to_bytes(),
                    kind=sample.kind,
                    priority=sample.priority,
                    congestion_control=sample.congestion_control,
                    express=bool(sample.express),
                )
            )

        return on_sample

    def _on_stats_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(keys.NETEM_STATS, json.dumps(self.stats()), encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:  # the querier went away
            log.debug("stats reply failed: %s", exc)

    # ------------------------------------------------------------------ scheduler thread
    def _run(self) -> None:
        while True:
            timeout = None if not self._heap else max(0.0, self._heap[0].due - self._clock())
            try:
                batch = [self._inbox.get(timeout=timeout)]
            except queue.Empty:
                batch = []
            while batch and len(batch) < _MAX_BATCH:  # bounded: a flood cannot hold back due copies
                try:
                    batch.append(self._inbox.get_nowait())
                except queue.Empty:
                    break
            for item in batch:
                if item is _STOP:
                    return
                self._admit(item)
            now = self._clock()
            while self._heap and self._heap[0].due <= now:
                self._deliver(heapq.heappop(self._heap))

    def _admit(self, a: _Arrival) -> None:
        if len(self._heap) >= self.config.max_in_flight:
            self._stats.refused(a.direction, "overflow")
            return
        self._links.saw(a.key, a.t - self._t0)
        model = self._links.model_for(a.direction, a.key)
        tx = model.transmit(a.t - self._t0, a.size)
        self._stats.admitted(a.direction, tx)
        for due in tx.deliveries:
            heapq.heappush(self._heap, _Due(due + self._t0, next(self._seq), a))

    def _deliver(self, item: _Due) -> None:
        a = item.arrival
        session = self._sessions[_TO[a.direction]]
        ok = True
        try:
            if a.kind == zenoh.SampleKind.DELETE:
                session.delete(
                    a.key,
                    attachment=a.attachment,
                    priority=a.priority,
                    congestion_control=a.congestion_control,
                    express=a.express,
                )
            else:
                session.put(
                    a.key,
                    a.payload,
                    encoding=zenoh.Encoding(a.encoding),
                    attachment=a.attachment,
                    priority=a.priority,
                    congestion_control=a.congestion_control,
                    express=a.express,
                )
        except zenoh.ZError as exc:
            ok = False
            log.warning("could not forward %s to the %s side: %s", a.key, _TO[a.direction], exc)
        now = self._clock()
        heard = is_matching(self._probes[a.direction])
        self._stats.delivered(a.direction, now - a.t, now - item.due, ok, heard)

    # ------------------------------------------------------------------ helpers
    def _check_separate(self) -> None:
        a, b = self._sessions["input"], self._sessions["avatar"]
        if str(b.zid()) in {str(z) for z in a.info.peers_zid()}:
            raise RuntimeError("the input and avatar sessions see each other: the domains are joined")

    def _close_sessions(self, timeout: float | None = None) -> None:
        timeout = self.config.close_timeout if timeout is None else timeout
        for side, session in list(self._sessions.items()):
            close_within(session.close, timeout, f"the {side} session")
        self._sessions.clear()
        self._probes.clear()
        self._keep.clear()
