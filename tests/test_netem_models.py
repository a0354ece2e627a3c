"""Link models on a fake clock: the link time is just the number passed in; all draws are seeded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from netem.delay import Delay
from netem.link import LinkModel, Reorder
from netem.loss import BernoulliLoss, GilbertElliott, Outage
from netem.rate import RateLimit
from netem.scenario import LinkSet, LinkSpec, RuleSpec, Scenario

N = 20_000


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def delays(model: LinkModel, n: int = N, spacing: float = 10.0) -> np.ndarray:
    """One-way delays of ``n`` messages sent ``spacing`` s apart (far enough that fifo never binds)."""
    out: list[float] = []
    for i in range(n):
        t = i * spacing
        tx = model.transmit(t, 100)
        out.extend(d - t for d in tx.deliveries)
    return np.array(out)


def lag1(x: np.ndarray) -> float:
    return float(np.corrcoef(x[:-1], x[1:])[0, 1])


def runs(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive losses."""
    padded = np.concatenate([[0], lost.astype(int), [0]])
    edges = np.flatnonzero(np.diff(padded))
    return edges[1::2] - edges[::2]


# ---------------------------------------------------------------------------------------------- delay
def test_fixed_delay_is_exact() -> None:
    m = LinkModel(rng(), delay=Delay(0.8))
    assert m.transmit(12.5, 1000).deliveries == (13.3,)
    np.testing.assert_allclose(delays(m, 100), 0.8, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("distribution", "std"),
    [("normal", 0.05), ("uniform", 0.05 / math.sqrt(3.0)), ("pareto", 0.05)],
)
def test_jitter_mean_and_spread(distribution: str, std: float) -> None:
    d = delays(LinkModel(rng(1), delay=Delay(1.0, 0.05, distribution)))  # type: ignore[arg-type]
    assert abs(d.mean() - 1.0) < 0.003
    assert abs(d.std() - std) / std < 0.1
    if distribution == "uniform":
        assert d.min() >= 0.95 and d.max() <= 1.05
        assert d.min() < 0.951 and d.max() > 1.049
    if distribution == "pareto":  # heavy right tail, short left one
        assert d.min() >= 1.0 - 0.05 * 0.578
        assert np.mean((d - 1.0) ** 3) > 0
    if distribution == "normal":
        assert abs(np.mean(np.abs(d - 1.0) < 0.05) - 0.6827) < 0.01


def test_delay_is_never_negative() -> None:
    d = delays(LinkModel(rng(), delay=Delay(0.001, 0.01, "normal")), 2000)
    assert d.min() == 0.0 and np.mean(d == 0.0) > 0.3


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9])
def test_jitter_correlation(rho: float) -> None:
    normal = delays(LinkModel(rng(2), delay=Delay(0.1, 0.01, "normal", rho)))
    uniform = delays(LinkModel(rng(3), delay=Delay(0.1, 0.01, "uniform", rho)))
    assert abs(lag1(normal) - rho) < 0.03
    assert abs(lag1(uniform) - 6.0 / math.pi * math.asin(rho / 2.0)) < 0.03
    # Unlike netem's weighted average, the spread is kept whatever the correlation.
    assert abs(normal.std() - 0.01) < 0.001 * (1 + 5 * rho)
    assert abs(uniform.std() - 0.01 / math.sqrt(3)) < 0.0006 * (1 + 5 * rho)


# ---------------------------------------------------------------------------------------------- loss
def test_bernoulli_loss_rate_and_no_bursts() -> None:
    m = LinkModel(rng(4), loss=BernoulliLoss(0.1))
    lost = np.array([m.transmit(i, 10).dropped == "loss" for i in range(N)])
    assert abs(lost.mean() - 0.1) < 0.01
    assert abs(runs(lost).mean() - 1 / 0.9) < 0.05  # geometric run lengths


def test_gilbert_elliott_rate_and_bursts() -> None:
    ge = GilbertElliott.from_rate(0.2, mean_burst=4.0)
    assert ge.rate == pytest.approx(0.2)
    m = LinkModel(rng(5), loss=ge)
    lost = np.array([m.transmit(i, 10).dropped == "loss" for i in range(50_000)])
    assert abs(lost.mean() - 0.2) < 0.02
    assert abs(runs(lost).mean() - 4.0) < 0.4
    # The same loss rate without memory has bursts of 1.25 on average.
    assert runs(lost).mean() > 2.5


def test_gilbert_elliott_with_partial_loss_per_state() -> None:
    ge = GilbertElliott(p=0.05, r=0.2, loss_good=0.01, loss_bad=0.5)
    m = LinkModel(rng(6), loss=ge)
    lost = np.array([m.transmit(i, 10).dropped == "loss" for i in range(50_000)])
    assert abs(lost.mean() - ge.rate) < 0.015
    assert ge.rate == pytest.approx((0.2 * 0.01 + 0.05 * 0.5) / 0.25)


def test_outage_windows() -> None:
    once = Outage(start=5.0, duration=10.0)
    assert [once.active(t) for t in (4.99, 5.0, 14.99, 15.0)] == [False, True, True, False]
    periodic = Outage(start=1.0, duration=2.0, period=10.0)
    assert [periodic.active(t) for t in (0.5, 1.5, 3.5, 11.5, 13.0, 21.0)] == [
        False,
        True,
        False,
        True,
        False,
        True,
    ]
    m = LinkModel(rng(), delay=Delay(0.8), outages=(once,))
    sent = np.arange(0.0, 20.0, 0.1)
    outcome = [m.transmit(t, 10) for t in sent]
    lost = np.array([o.dropped == "outage" for o in outcome])
    np.testing.assert_array_equal(lost, (sent >= 5.0 - 1e-9) & (sent < 15.0 - 1e-9))
    # Sent just before the window, in flight while it is open: still delivered.
    assert m.transmit(4.95, 10).deliveries == (pytest.approx(5.75),)


# ------------------------------------------------------------------------------------- copies and order
def test_duplication_rate() -> None:
    m = LinkModel(rng(7), delay=Delay(0.1, 0.01, "uniform"), duplicate=0.05)
    outcome = [m.transmit(i, 10) for i in range(N)]
    dup = np.array([o.duplicated for o in outcome])
    assert abs(dup.mean() - 0.05) < 0.006
    assert all(len(o.deliveries) == 2 for o in outcome if o.duplicated)
    assert all(len(o.deliveries) == 1 for o in outcome if not o.duplicated)
    # Each copy draws its own delay.
    assert any(o.deliveries[0] != o.deliveries[1] for o in outcome if o.duplicated)


def overtaken(deliveries: list[float]) -> float:
    """Share of messages delivered after a message sent later."""
    d = np.array(deliveries)
    later_min = np.minimum.accumulate(d[::-1])[::-1]
    return float(np.mean(d[:-1] > later_min[1:]))


def test_fifo_keeps_order_and_jitter_alone_reorders_without_it() -> None:
    sent = np.arange(0.0, 100.0, 0.01)  # 100 Hz, jitter ±50 ms
    fifo = LinkModel(rng(8), delay=Delay(0.8, 0.05, "uniform"), fifo=True)
    free = LinkModel(rng(8), delay=Delay(0.8, 0.05, "uniform"), fifo=False)
    d_fifo = [fifo.transmit(t, 10).deliveries[0] for t in sent]
    d_free = [free.transmit(t, 10).deliveries[0] for t in sent]
    assert np.all(np.diff(d_fifo) >= 0)
    assert overtaken(d_free) > 0.3


def test_reordering_rate() -> None:
    m = LinkModel(rng(9), delay=Delay(1.3), reorder=Reorder(0.05, 0.5), fifo=True)
    sent = np.arange(0.0, 200.0, 0.01)  # spacing far below extra_delay: every held copy is overtaken
    outcome = [m.transmit(t, 10) for t in sent]
    reordered = np.array([o.reordered for o in outcome])
    d = [o.deliveries[0] for o in outcome]
    assert abs(reordered.mean() - 0.05) < 0.006
    assert abs(overtaken(d) - reordered.mean()) < 0.005
    in_order = [x for x, r in zip(d, reordered, strict=True) if not r]
    assert np.all(np.diff(in_order) >= 0)
    assert all(1.3 < x - t <= 1.8 + 1e-9 for x, t, r in zip(d, sent, reordered, strict=True) if r)


def test_rate_limit_serialises_and_queues() -> None:
    m = LinkModel(rng(), delay=Delay(0.5), rate=RateLimit(10_000.0))
    burst = [m.transmit(0.0, 1000).deliveries[0] for _ in range(10)]
    np.testing.assert_allclose(burst, 0.5 + 0.1 * np.arange(1, 11))
    # After the queue has drained, a message waits only for its own serialisation.
    assert m.transmit(5.0, 500).deliveries == (pytest.approx(5.55),)


def test_rate_limit_tail_drops_when_the_queue_is_full() -> None:
    m = LinkModel(rng(), rate=RateLimit(1000.0, queue_bytes=3000))
    outcome = [m.transmit(0.0, 1000) for _ in range(5)]
    assert [o.dropped for o in outcome] == [None, None, None, "queue", "queue"]
    assert m.transmit(1.0, 1000).dropped is None  # one second later one slot has drained


def test_seed_fixes_every_outcome() -> None:
    def run(seed: int) -> list[tuple[float, ...]]:
        m = LinkModel(
            rng(seed),
            delay=Delay(0.1, 0.02, "pareto", 0.3),
            loss=GilbertElliott.from_rate(0.1, 3),
            duplicate=0.1,
            reorder=Reorder(0.1, 0.2),
        )
        return [m.transmit(i * 0.01, 100).deliveries for i in range(2000)]

    assert run(11) == run(11)
    assert run(11) != run(12)


def test_bad_parameters_are_refused() -> None:
    for make in (
        lambda: Delay(-1.0),
        lambda: Delay(0.1, 0.01, correlation=1.0),
        lambda: Delay(0.1, 0.01, "pareto", pareto_shape=2.0),
        lambda: BernoulliLoss(1.5),
        lambda: GilbertElliott(0.0, 0.0),
        lambda: GilbertElliott.from_rate(0.2, 0.5),
        lambda: Outage(0.0, 10.0, period=5.0),
        lambda: RateLimit(0.0),
        lambda: Reorder(0.1, 0.0),
        lambda: LinkModel(rng(), duplicate=2.0),
    ):
        with pytest.raises(ValueError):
            make()


# ---------------------------------------------------------------------------------------------- per-key rules
def test_link_set_uses_rules_and_keeps_directions_apart() -> None:
    scenario = Scenario(
        name="rules",
        link=LinkSpec(delay=1.0),
        rules=[
            RuleSpec(key="mmt/down/**", link=LinkSpec(delay=2.0)),
            RuleSpec(key="mmt/**/world", link=LinkSpec(delay=3.0)),
        ],
    )
    links = LinkSet(scenario, seed=0)
    assert links.model_for("up", "mmt/up/jobs/x").transmit(0.0, 1).deliveries == (1.0,)
    assert links.model_for("down", "mmt/down/jobs/x/status").transmit(0.0, 1).deliveries == (2.0,)
    assert links.model_for("down", "mmt/down/world").transmit(0.0, 1).deliveries == (2.0,)  # first match wins
    assert links.model_for("up", "mmt/up/world").transmit(0.0, 1).deliveries == (3.0,)
    assert links.model_for("up", "mmt/up/a") is links.model_for("up", "mmt/up/b")
    assert links.model_for("up", "mmt/up/a") is not links.model_for("down", "mmt/up/a")
    assert scenario.one_way_delay == 3.0
