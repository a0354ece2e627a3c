"""A rate-limited link: serialisation delay and a FIFO queue with tail drop.

A message of ``size`` bytes occupies the link for ``size / bytes_per_second`` seconds, starting when it
arrives or when the previous message has left, whichever is later; it leaves the queue when it has been
serialised. With ``queue_bytes`` set, a message that would find more than that many bytes queued ahead of
it (backlog plus itself) is dropped, as a full router buffer would (tail drop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class RateLimit:
    bytes_per_second: float
    queue_bytes: int | None = None
    busy_until: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.bytes_per_second) and self.bytes_per_second > 0):
            raise ValueError(
                f"rate must be a positive number of bytes per second, got {self.bytes_per_second!r}"
            )
        if self.queue_bytes is not None and self.queue_bytes <= 0:
            raise ValueError(f"queue_bytes must be positive, got {self.queue_bytes!r}")

    def backlog(self, t: float) -> float:
        """Bytes still queued or being serialised at time ``t``."""
        return max(0.0, self.busy_until - t) * self.bytes_per_second

    def send(self, t: float, size: int) -> float | None:
        """The time the message has left the link's queue, or ``None`` if the queue is full."""
        if self.queue_bytes is not None and self.backlog(t) + size > self.queue_bytes:
            return None
        self.busy_until = max(t, self.busy_until) + size / self.bytes_per_second
        return self.busy_until
