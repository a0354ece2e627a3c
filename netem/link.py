"""A one-way link model: the composition of outages, loss, duplication, rate, delay and reordering.

:meth:`LinkModel.transmit` takes the time a message reaches the link (seconds on the link's clock) and
its size, and returns a :class:`Transmission`: the delivery times of the copies to send (none if lost).
Each message goes through, in order:

1. **outage**: sent during loss of signal → lost (``dropped = "outage"``); an outage anchored on a key
   pattern (``Outage.after``) counts its window from the anchor's time in ``anchors`` (link time of the
   first message on a matching key, shared by both directions' models and kept by the relay's
   :class:`~netem.scenario.LinkSet`), and is inactive until the anchor is set;
2. **loss**: Bernoulli or Gilbert–Elliott (``"loss"``);
3. **duplication**: with probability ``duplicate`` a second copy is made; each copy then goes on alone;
4. **rate**: serialisation behind earlier messages, tail drop when the queue is full (``"queue"``);
5. **delay**: base plus correlated jitter, sampled per copy;
6. **reorder**: with probability ``reorder.probability`` a copy is held back by an extra
   ``U(0, reorder.extra_delay]`` so that later messages overtake it (a detour on a multi-path link;
   unlike Linux netem, which sends the reordered packet early, nothing arrives faster than light);
7. **fifo**: when ``fifo`` is true a copy that was not reordered is not delivered before the previous
   such copy, so jitter alone does not reorder (one physical path). With ``fifo`` false jitter reorders,
   as in Linux netem.

Pure: no clock, no I/O; the random generator is given at construction and every draw happens in a fixed
order, so a seed fixes the whole sequence of outcomes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from netem.delay import Delay
from netem.loss import BernoulliLoss, GilbertElliott, Outage
from netem.rate import RateLimit

DropReason = Literal["outage", "loss", "queue"]


@dataclass(frozen=True)
class Transmission:
    """What became of one message: its copies' delivery times (sorted), or why it was dropped."""

    deliveries: tuple[float, ...]
    dropped: DropReason | None = None
    duplicated: bool = False
    reordered: bool = False


@dataclass(frozen=True)
class Reorder:
    probability: float
    extra_delay: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"reorder probability must be in [0, 1], got {self.probability!r}")
        if not (math.isfinite(self.extra_delay) and self.extra_delay > 0):
            raise ValueError(f"reorder extra_delay must be positive seconds, got {self.extra_delay!r}")


@dataclass
class LinkModel:
    """One direction of one link (or of one per-key rule)."""

    rng: np.random.Generator
    delay: Delay = field(default_factory=lambda: Delay(0.0))
    loss: BernoulliLoss | GilbertElliott | None = None
    outages: tuple[Outage, ...] = ()
    duplicate: float = 0.0
    reorder: Reorder | None = None
    rate: RateLimit | None = None
    fifo: bool = False
    anchors: dict[str, float] = field(default_factory=dict)
    _last_in_order: float = field(default=-math.inf, init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.duplicate <= 1.0:
            raise ValueError(f"duplicate probability must be in [0, 1], got {self.duplicate!r}")

    def transmit(self, t: float, size: int) -> Transmission:
        """Send a message of ``size`` bytes that reaches the link at time ``t``."""
        if any(self._in_outage(o, t) for o in self.outages):
            return Transmission((), dropped="outage")
        if self.loss is not None and self.loss.lost(self.rng):
            return Transmission((), dropped="loss")
        duplicated = self.duplicate > 0.0 and bool(self.rng.random() < self.duplicate)
        deliveries: list[float] = []
        reordered = False
        for _ in range(2 if duplicated else 1):
            sent = t if self.rate is None else self.rate.send(t, size)
            if sent is None:
                continue
            due = sent + self.delay.sample(self.rng)
            if self.reorder is not None and self.rng.random() < self.reorder.probability:
                due += self.reorder.extra_delay * (1.0 - self.rng.random())  # (0, extra]
                reordered = True
            elif self.fifo:
                due = max(due, self._last_in_order)
                self._last_in_order = due
            deliveries.append(due)
        if not deliveries:
            return Transmission((), dropped="queue", duplicated=duplicated)
        return Transmission(tuple(sorted(deliveries)), duplicated=duplicated, reordered=reordered)

    def _in_outage(self, outage: Outage, t: float) -> bool:
        if outage.after is None:
            return outage.active(t)
        origin = self.anchors.get(outage.after)
        return origin is not None and outage.active(t - origin)
