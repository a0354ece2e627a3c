"""Named delay scenarios: TOML data validated by pydantic, and the link models they build.

A scenario file (all times in seconds, sizes in bytes)::

    name = "moon-lossy"
    description = "Earth–Moon with bursty loss, duplication and reordering"
    expected_delay = 1.3          # one-way, what the stations time their waits from (default: see below)

    [link]                        # the default model, one independent copy per direction
    delay = 1.3
    jitter = 0.05                 # std for normal/pareto, half-width for uniform
    jitter_distribution = "normal"
    jitter_correlation = 0.25     # in [0, 1)
    duplicate = 0.05
    fifo = true
    loss = { model = "gilbert_elliott", rate = 0.2, mean_burst = 4 }   # or p, r, loss_good, loss_bad
    # loss = { model = "bernoulli", probability = 0.01 }
    reorder = { probability = 0.05, extra_delay = 0.2 }
    rate = { bytes_per_second = 125000, queue_bytes = 1000000 }
    outages = [ { start = 5.0, duration = 10.0 } ]                     # optional period = ...
    # outages = [ { start = 0.5, duration = 10.0, after = "mmt/up/jobs/*" } ]
    #   ``after``: the window counts from the first message on a matching key (either direction), not
    #   from the relay's start, so it lands on that traffic however long the stations took to come up

    [[rules]]                     # optional per-key models, first match wins
    key = "mmt/down/world"        # Zenoh-style pattern: * one chunk, ** any number
    [rules.link]                  # a complete link (fields not given take the defaults, not [link]'s)
    delay = 1.3

The named scenarios ship in ``netem/scenarios/<name>.toml`` (docs/architecture.md#named-scenarios);
:func:`load_scenario` takes a
name or a path to a user file. ``expected_delay`` defaults to the largest ``delay + jitter`` over the
default link and the rules. Bad values raise :class:`common.settings.SettingsError` naming the field.

:class:`LinkSet` holds the live models of one relay: per direction and per rule, each with its own random
generator derived from the seed, created when a key first needs it.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common import keys
from common.settings import SettingsError, parse_toml
from netem.delay import Delay, Distribution
from netem.link import LinkModel, Reorder
from netem.loss import BernoulliLoss, GilbertElliott, Outage
from netem.rate import RateLimit

Direction = Literal["up", "down"]
DIRECTIONS: tuple[Direction, Direction] = ("up", "down")
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegative = Annotated[float, Field(ge=0.0, le=86_400.0)]
Positive = Annotated[float, Field(gt=0.0, le=86_400.0)]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class BernoulliSpec(_Spec):
    model: Literal["bernoulli"]
    probability: Probability

    def build(self) -> BernoulliLoss:
        return BernoulliLoss(self.probability)


class GilbertElliottSpec(_Spec):
    """Either ``p`` and ``r`` (with optional ``loss_good``, ``loss_bad``) or ``rate`` and ``mean_burst``."""

    model: Literal["gilbert_elliott"]
    p: Probability | None = None
    r: Probability | None = None
    loss_good: Probability = 0.0
    loss_bad: Probability = 1.0
    rate: Annotated[float, Field(ge=0.0, lt=1.0)] | None = None
    mean_burst: Annotated[float, Field(ge=1.0)] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> GilbertElliottSpec:
        chain = self.p is not None and self.r is not None
        summary = self.rate is not None and self.mean_burst is not None
        if chain == summary:
            raise ValueError("give either p and r, or rate and mean_burst (exactly one of the two forms)")
        if chain and self.p + self.r == 0:  # type: ignore[operator]
            raise ValueError("p and r cannot both be 0")
        return self

    def build(self) -> GilbertElliott:
        if self.rate is not None and self.mean_burst is not None:
            return GilbertElliott.from_rate(self.rate, self.mean_burst)
        assert self.p is not None and self.r is not None
        return GilbertElliott(self.p, self.r, self.loss_good, self.loss_bad)


class ReorderSpec(_Spec):
    probability: Probability
    extra_delay: Positive


class RateSpec(_Spec):
    bytes_per_second: Annotated[float, Field(gt=0.0)]
    queue_bytes: Annotated[int, Field(gt=0)] | None = None


class OutageSpec(_Spec):
    start: NonNegative
    duration: Positive
    period: Positive | None = None
    after: str | None = None
    """A key pattern: the window counts from the first message on a matching key (see the module doc)."""

    @model_validator(mode="after")
    def _period(self) -> OutageSpec:
        if self.period is not None and self.period <= self.duration:
            raise ValueError(f"period ({self.period}) must exceed duration ({self.duration})")
        if self.after is not None:
            keys.check_key(self.after, wildcards=True)
        return self


class LinkSpec(_Spec):
    delay: NonNegative = 0.0
    jitter: NonNegative = 0.0
    jitter_distribution: Distribution = "normal"
    jitter_correlation: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    pareto_shape: Annotated[float, Field(gt=2.0)] = 3.0
    loss: Annotated[BernoulliSpec | GilbertElliottSpec, Field(discriminator="model")] | None = None
    duplicate: Probability = 0.0
    reorder: ReorderSpec | None = None
    rate: RateSpec | None = None
    outages: list[OutageSpec] = Field(default_factory=list)
    fifo: bool = False

    @property
    def nominal_delay(self) -> float:
        return self.delay + self.jitter

    def build(self, rng: np.random.Generator, anchors: dict[str, float] | None = None) -> LinkModel:
        """A fresh model (its own state) drawing from ``rng``; ``anchors`` is the (shared, live) map of
        anchored outages' origins."""
        return LinkModel(
            rng=rng,
            delay=Delay(
                self.delay,
                self.jitter,
                self.jitter_distribution,
                self.jitter_correlation,
                self.pareto_shape,
            ),
            loss=None if self.loss is None else self.loss.build(),
            outages=tuple(Outage(o.start, o.duration, o.period, o.after) for o in self.outages),
            duplicate=self.duplicate,
            reorder=None
            if self.reorder is None
            else Reorder(self.reorder.probability, self.reorder.extra_delay),
            rate=None if self.rate is None else RateLimit(self.rate.bytes_per_second, self.rate.queue_bytes),
            fifo=self.fifo,
            anchors={} if anchors is None else anchors,
        )


class RuleSpec(_Spec):
    key: str
    link: LinkSpec

    @model_validator(mode="after")
    def _key(self) -> RuleSpec:
        keys.check_key(self.key, wildcards=True)
        return self


class Scenario(_Spec):
    name: Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9_\-]{0,63}$")]
    description: str = ""
    expected_delay: NonNegative | None = None
    link: LinkSpec = Field(default_factory=LinkSpec)
    rules: list[RuleSpec] = Field(default_factory=list)

    @property
    def one_way_delay(self) -> float:
        """The expected one-way delay (seconds) stations derive their timeouts from."""
        if self.expected_delay is not None:
            return self.expected_delay
        return max([self.link.nominal_delay, *(r.link.nominal_delay for r in self.rules)])

    @property
    def outages(self) -> list[OutageSpec]:
        """Every outage of the scenario (the default link's and the rules')."""
        return [*self.link.outages, *(o for r in self.rules for o in r.link.outages)]

    def rule_for(self, key: str) -> int | None:
        """Index of the first rule whose pattern includes ``key``, or ``None`` for the default link."""
        for i, rule in enumerate(self.rules):
            if keys.key_matches(rule.key, key):
                return i
        return None


def scenario_names() -> list[str]:
    """Names of the scenarios shipped with the package, sorted."""
    folder = resources.files("netem") / "scenarios"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name, or a user's TOML file by path (anything ending in ``.toml`` or
    containing a path separator is taken as a path)."""
    text_name = str(name_or_path)
    if isinstance(name_or_path, Path) or text_name.endswith(".toml") or "/" in text_name:
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise SettingsError(f"{path}: cannot read scenario: {exc}") from None
        return parse_toml(Scenario, text, str(path))
    if text_name not in scenario_names():
        raise SettingsError(
            f"unknown scenario {text_name!r}; known: {', '.join(scenario_names())}", ("scenario",)
        )
    res = resources.files("netem") / "scenarios" / f"{text_name}.toml"
    return parse_toml(Scenario, res.read_text(encoding="utf-8"), f"scenario {text_name}")


class LinkSet:
    """The live link models of one relay: one per (direction, rule), created on first use.

    Model ``(direction d, rule i)`` draws from ``default_rng([seed, d, i + 1])`` (``i = −1`` for the
    default link), so adding traffic on one key never changes the draws of another. :meth:`saw` is told
    of every message first; it sets the origin of each anchored outage (``after``) at the first message
    on a matching key, for every model at once (:attr:`anchors`).
    """

    def __init__(self, scenario: Scenario, seed: int) -> None:
        self.scenario = scenario
        self.seed = seed
        self._models: dict[tuple[Direction, int], LinkModel] = {}
        self.anchors: dict[str, float] = {}
        self._pending = sorted({o.after for o in scenario.outages if o.after is not None})

    def saw(self, key: str, t: float) -> None:
        """A message on ``key`` reached the link at link time ``t``."""
        if not self._pending:
            return
        for pattern in [p for p in self._pending if keys.key_matches(p, key)]:
            self.anchors[pattern] = t
            self._pending.remove(pattern)

    def model_for(self, direction: Direction, key: str) -> LinkModel:
        rule = self.scenario.rule_for(key)
        index = -1 if rule is None else rule
        model = self._models.get((direction, index))
        if model is None:
            spec = self.scenario.link if rule is None else self.scenario.rules[rule].link
            rng = np.random.default_rng([self.seed, DIRECTIONS.index(direction), index + 1])
            model = self._models[(direction, index)] = spec.build(rng, self.anchors)
        return model
