"""Message loss: independent (Bernoulli), bursty (Gilbert–Elliott), and loss of signal (outage windows).

Gilbert–Elliott is a two-state Markov chain stepped once per message. In the good state a message is
lost with probability ``loss_good`` (usually 0), in the bad state with ``loss_bad`` (usually 1); after
each message the chain moves good → bad with probability ``p`` and bad → good with ``r``. The stationary
share of the bad state is ``p / (p + r)``, so the long-run loss rate is
``(r · loss_good + p · loss_bad) / (p + r)``, and with ``loss_bad = 1`` a burst of losses lasts ``1 / r``
messages on average. :meth:`GilbertElliott.from_rate` picks ``p`` and ``r`` for a loss rate and a mean
burst length (with ``loss_good = 0``, ``loss_bad = 1``).

An :class:`Outage` is a window of link time ``[start, start + duration)``, optionally repeating every
``period`` seconds, during which nothing can be sent: a message that reaches the link then is lost.
Messages already in flight when the window opens still arrive (the signal was lost, not the messages in
space). Times are the link's own clock (seconds since the relay started), or, for an outage with
``after`` (a key pattern), seconds since the first message on a matching key reached the relay: an
outage meant to hit a job's traffic is placed relative to that traffic, not to however long the
stations took to start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class BernoulliLoss:
    """Each message lost independently with ``probability``."""

    probability: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"loss probability must be in [0, 1], got {self.probability!r}")

    @property
    def rate(self) -> float:
        return self.probability

    def lost(self, rng: np.random.Generator) -> bool:
        return bool(rng.random() < self.probability)


@dataclass
class GilbertElliott:
    """Two-state bursty loss; starts in the good state."""

    p: float
    r: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    bad: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        for name in ("p", "r", "loss_good", "loss_bad"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"Gilbert-Elliott {name} must be in [0, 1], got {v!r}")
        if self.p + self.r == 0.0:
            raise ValueError("Gilbert-Elliott p and r cannot both be 0")

    @classmethod
    def from_rate(cls, rate: float, mean_burst: float) -> GilbertElliott:
        """The chain with long-run loss ``rate`` (< 1) whose bursts last ``mean_burst`` (≥ 1) messages."""
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"loss rate must be in [0, 1), got {rate!r}")
        if not (math.isfinite(mean_burst) and mean_burst >= 1.0):
            raise ValueError(f"mean burst length must be at least 1 message, got {mean_burst!r}")
        r = 1.0 / mean_burst
        return cls(p=r * rate / (1.0 - rate), r=r)

    @property
    def rate(self) -> float:
        """Long-run loss rate."""
        return (self.r * self.loss_good + self.p * self.loss_bad) / (self.p + self.r)

    def lost(self, rng: np.random.Generator) -> bool:
        lost = bool(rng.random() < (self.loss_bad if self.bad else self.loss_good))
        self.bad = bool(rng.random() >= self.r) if self.bad else bool(rng.random() < self.p)
        return lost


@dataclass(frozen=True)
class Outage:
    """Loss of signal over ``[start, start + duration)`` and, with ``period``, every ``period`` after;
    with ``after``, those times count from the first message on a key matching that pattern (before it,
    the outage is not active)."""

    start: float
    duration: float
    period: float | None = None
    after: str | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"outage start must be a non-negative number of seconds, got {self.start!r}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"outage duration must be positive, got {self.duration!r}")
        if self.period is not None and not self.period > self.duration:
            raise ValueError(f"outage period must exceed its duration, got {self.period!r}")

    def active(self, t: float) -> bool:
        if t < self.start:
            return False
        since = t - self.start
        if self.period is not None:
            since %= self.period
        return since < self.duration
