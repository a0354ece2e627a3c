"""End-to-end delivery over a lossy store-and-forward link (docs/architecture.md#delivery-over-a-lossy-link):
the pure parts.

Zenoh is reliable hop by hop, not across a relay that may drop, duplicate or reorder, so the stations keep a
small custody protocol of their own. Everything here is pure and driven by the caller's clock, so it is
tested with a fake one:

- :class:`Backoff`: when to re-send something not yet acknowledged. The first retry comes after about
  twice the expected round trip, then the wait doubles up to a cap; all of it scales with the expected
  one-way delay, so the same code serves ``lan`` and ``moon``.
- :class:`Outbox`: the messages awaiting an acknowledgement, each with its own backoff.
- :class:`Liveness`: whether the other site is reachable, from heartbeats that travel the link.

"Keep the highest status sequence number" is not here: the input station applies it where the status is
stored, in one SQL condition (``input_station.store.InputStore.offer_status``), so that a crash between
deciding and storing cannot break it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")

MIN_WAIT = 0.25  # seconds: never re-send faster than this, even on a 1 ms link
MAX_WAIT = 300.0


def first_retry_after(expected_delay: float) -> float:
    """Seconds before the first re-send: twice the round trip (4 D), plus processing margin."""
    return max(MIN_WAIT, 4.0 * expected_delay + 0.5)


def heartbeat_interval(expected_delay: float) -> float:
    """How often a station sends a heartbeat: often enough to notice an outage within a few round trips,
    never so often that it floods a slow link."""
    return min(max(0.5, expected_delay / 2.0), 30.0)


def liveness_timeout(expected_delay: float, interval: float | None = None) -> float:
    """Silence after which the other site counts as unreachable: the one-way delay, plus several missed
    heartbeats (jitter and a lost heartbeat or two must not flip it)."""
    beat = heartbeat_interval(expected_delay) if interval is None else interval
    return expected_delay * 1.5 + 4.0 * beat + 1.0


@dataclass
class Backoff:
    """Exponential backoff from ``first`` seconds, doubling, capped at ``cap``."""

    first: float
    cap: float = MAX_WAIT
    factor: float = 2.0
    attempts: int = 0
    next_at: float = math.inf

    @classmethod
    def for_delay(cls, expected_delay: float) -> Backoff:
        first = first_retry_after(expected_delay)
        return cls(first=first, cap=max(first, min(MAX_WAIT, 64.0 * first)))

    def sent(self, now: float) -> None:
        """Record a (re-)send at ``now`` and schedule the next one."""
        wait = min(self.first * self.factor**self.attempts, self.cap)
        self.attempts += 1
        self.next_at = now + wait

    def due(self, now: float) -> bool:
        return now >= self.next_at


@dataclass
class _Pending(Generic[T]):
    item: T
    backoff: Backoff


@dataclass
class Outbox(Generic[T]):
    """Items awaiting acknowledgement by key. :meth:`due` lists those to re-send now (and records the
    re-send); :meth:`acknowledge` removes one. Not thread-safe: the owner holds its own lock."""

    expected_delay: float
    _items: dict[str, _Pending[T]] = field(default_factory=dict)

    def add(self, key: str, item: T, now: float) -> None:
        """Track ``item`` (already sent once at ``now``)."""
        backoff = Backoff.for_delay(self.expected_delay)
        backoff.sent(now)
        self._items[key] = _Pending(item, backoff)

    def acknowledge(self, key: str) -> bool:
        return self._items.pop(key, None) is not None

    def due(self, now: float) -> list[tuple[str, T]]:
        out = []
        for key, pending in self._items.items():
            if pending.backoff.due(now):
                pending.backoff.sent(now)
                out.append((key, pending.item))
        return out

    def attempts(self, key: str) -> int:
        pending = self._items.get(key)
        return 0 if pending is None else pending.backoff.attempts

    def next_due(self) -> float:
        return min((p.backoff.next_at for p in self._items.values()), default=math.inf)

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)


@dataclass
class Liveness:
    """The other site's reachability from its heartbeats, on the local clock."""

    expected_delay: float
    interval: float | None = None
    last_heard: float | None = None
    last_seq: int | None = None
    peer_clock_offset: float | None = None
    """Their ``sent_at`` minus our receive time of their latest heartbeat: the clock offset minus the
    one-way delay (both sites on one clock: minus the delay)."""

    @property
    def timeout(self) -> float:
        return liveness_timeout(self.expected_delay, self.interval)

    def heard(self, now: float, seq: int, sent_at: float) -> None:
        self.last_seq = seq
        self.last_heard = now
        self.peer_clock_offset = sent_at - now

    def reachable(self, now: float) -> bool:
        return self.last_heard is not None and now - self.last_heard <= self.timeout

    def age(self, now: float) -> float | None:
        return None if self.last_heard is None else now - self.last_heard

    def as_dict(self, now: float) -> dict[str, object]:
        return {
            "reachable": self.reachable(now),
            "last_heard_age_s": self.age(now),
            "timeout_s": self.timeout,
            "last_seq": self.last_seq,
            "expected_delay_s": self.expected_delay,
        }
