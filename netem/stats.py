"""The relay's counters and measured delays, per direction, safe to read from any thread.

Counts are of messages received from one side (``received``), copies handed to the other side
(``delivered``), messages dropped by reason (``dropped``: ``outage``, ``loss``, ``queue``; the relay's own
``overflow`` when too many are in flight, ``shutdown`` for those still held at stop), extra copies made
(``duplicated``), copies held back to reorder (``reordered``), copies Zenoh refused to send (``failed``),
copies handed over while nothing on the far side subscribed to that direction's keys, which Zenoh then
drops silently (``unheard``, counted within ``delivered``), and copies held now (``in_flight``).
``delay`` summarises the measured one-way hold (arrival at the relay → handed to Zenoh on the far side)
and ``lateness`` how much later than scheduled that was, over the last :data:`WINDOW` deliveries, in
seconds.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from typing import Any, Final

import numpy as np

from netem.link import Transmission

WINDOW: Final = 4096


def summary(values: deque[float] | list[float]) -> dict[str, float | int | None]:
    """Count, mean, min, p50, p99 and max of ``values`` (``None`` when empty)."""
    if not values:
        return {"count": 0, "mean": None, "min": None, "p50": None, "p99": None, "max": None}
    a = np.fromiter(values, dtype=float)
    p50, p99 = np.percentile(a, [50, 99])
    return {
        "count": int(a.size),
        "mean": float(a.mean()),
        "min": float(a.min()),
        "p50": float(p50),
        "p99": float(p99),
        "max": float(a.max()),
    }


class DirectionStats:
    """Counters of one direction; callers hold the owning :class:`RelayStats` lock."""

    def __init__(self) -> None:
        self.received = 0
        self.delivered = 0
        self.duplicated = 0
        self.reordered = 0
        self.failed = 0
        self.unheard = 0
        self.in_flight = 0
        self.dropped: Counter[str] = Counter()
        self.delays: deque[float] = deque(maxlen=WINDOW)
        self.lateness: deque[float] = deque(maxlen=WINDOW)

    def snapshot(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "delivered": self.delivered,
            "dropped": sum(self.dropped.values()),
            "dropped_by": dict(self.dropped),
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "failed": self.failed,
            "unheard": self.unheard,
            "in_flight": self.in_flight,
            "delay": summary(self.delays),
            "lateness": summary(self.lateness),
        }


class RelayStats:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_direction = {"up": DirectionStats(), "down": DirectionStats()}

    def admitted(self, direction: str, tx: Transmission) -> None:
        with self._lock:
            s = self._by_direction[direction]
            s.received += 1
            if tx.dropped is not None:
                s.dropped[tx.dropped] += 1
            s.duplicated += int(tx.duplicated and len(tx.deliveries) > 1)
            s.reordered += int(tx.reordered)
            s.in_flight += len(tx.deliveries)

    def refused(self, direction: str, reason: str) -> None:
        """A message the relay itself would not hold (``overflow``)."""
        with self._lock:
            s = self._by_direction[direction]
            s.received += 1
            s.dropped[reason] += 1

    def delivered(self, direction: str, delay: float, lateness: float, ok: bool, heard: bool = True) -> None:
        with self._lock:
            s = self._by_direction[direction]
            s.in_flight -= 1
            if ok:
                s.delivered += 1
                s.unheard += int(not heard)
                s.delays.append(delay)
                s.lateness.append(lateness)
            else:
                s.failed += 1

    def abandoned(self, direction: str, count: int = 1) -> None:
        """Copies still held when the relay stopped."""
        with self._lock:
            s = self._by_direction[direction]
            s.in_flight -= count
            s.dropped["shutdown"] += count

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return {d: s.snapshot() for d, s in self._by_direction.items()}
