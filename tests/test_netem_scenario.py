"""Named scenarios load and mean what docs/architecture.md#named-scenarios says; bad files are refused with
the field named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.settings import SettingsError, parse_toml
from netem.config import RelayConfig
from netem.loss import GilbertElliott
from netem.scenario import LinkSet, Scenario, load_scenario, scenario_names

# name → (one-way delay, jitter) from docs/architecture.md#named-scenarios
TABLE = {
    "lan": (0.001, 0.0),
    "kontur2": (0.020, None),
    "telesurgery": (0.100, 0.010),
    "haptics2": (0.800, 0.050),
    "moon": (1.300, 0.050),
    "moon-lossy": (1.300, 0.050),
    "haptics2-outage": (0.800, 0.050),
}


def test_every_named_scenario_ships_and_loads() -> None:
    assert set(scenario_names()) == set(TABLE)
    for name, (delay, jitter) in TABLE.items():
        s = load_scenario(name)
        assert s.name == name
        assert s.link.delay == pytest.approx(delay)
        if jitter is not None:
            assert s.link.jitter == pytest.approx(jitter)
        assert delay <= s.one_way_delay <= delay * 1.1 + 1e-9


def test_moon_lossy_is_bursty_duplicating_and_reordering() -> None:
    s = load_scenario("moon-lossy")
    model = LinkSet(s, seed=0).model_for("up", "mmt/up/jobs/x")
    assert isinstance(model.loss, GilbertElliott) and model.loss.rate == pytest.approx(0.2)
    outcome = [model.transmit(i * 0.05, 500) for i in range(40_000)]
    lost = np.array([o.dropped == "loss" for o in outcome])
    assert abs(lost.mean() - 0.2) < 0.02
    kept = [o for o in outcome if o.dropped is None]
    assert abs(np.mean([o.duplicated for o in kept]) - 0.05) < 0.01
    assert abs(np.mean([o.reordered for o in kept]) - 0.05 * 1.05) < 0.01


def test_haptics2_outage_has_one_ten_second_window_anchored_on_the_first_job() -> None:
    """The window counts from the first job request, not from the relay's start: however long the
    stations take to boot (12-14 s under load once made a 5-15 s window miss every job), the outage
    lands on the job's traffic, in both directions."""
    s = load_scenario("haptics2-outage")
    assert len(s.link.outages) == 1 and s.link.outages[0].duration == 10.0
    outage = s.link.outages[0]
    assert outage.after == "mmt/up/jobs/*"
    links = LinkSet(s, seed=0)
    down = links.model_for("down", "mmt/down/world")
    up = links.model_for("up", "mmt/up/heartbeat/input")
    for t in (0.1, 5.1, 14.0, 30.0):  # heartbeats and world reports before any job: never an outage
        links.saw("mmt/up/heartbeat/input", t)
        assert up.transmit(t, 10).dropped is None and down.transmit(t, 10).dropped is None
    first = 40.0
    job_key = "mmt/up/jobs/0b7e4a6e-4c1a-4a8e-9d1e-2f6c7a9b8c01"
    links.saw(job_key, first)
    assert links.model_for("up", job_key).transmit(first, 500).dropped is None  # the request itself
    start = first + outage.start
    assert down.transmit(start - 0.1, 10).dropped is None
    assert down.transmit(start + 0.1, 10).dropped == "outage"
    assert up.transmit(start + 9.9, 10).dropped == "outage"
    assert down.transmit(start + 10.1, 10).dropped is None
    links.saw("mmt/up/jobs/another", first + 30.0)  # a later job does not move the window
    assert links.anchors == {"mmt/up/jobs/*": first}
    assert up.transmit(first + 30.0 + outage.start + 1.0, 10).dropped is None


def test_a_user_file_is_taken_by_path(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text(
        'name = "mine"\n[link]\ndelay = 0.25\n[[rules]]\nkey = "mmt/down/**"\n[rules.link]\ndelay = 0.5\n'
    )
    s = load_scenario(str(f))
    assert s.link.delay == 0.25 and s.rules[0].link.delay == 0.5 and s.one_way_delay == 0.5
    assert load_scenario(f) == s


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ("[link]\ndelay = -1.0", "link.delay"),
        ("[link]\njitter_correlation = 1.0", "link.jitter_correlation"),
        ('[link]\njitter_distribution = "cauchy"', "link.jitter_distribution"),
        ("[link]\nduplicate = 1.5", "link.duplicate"),
        ('[link]\nloss = { model = "bernoulli", probability = 2.0 }', "link.loss.bernoulli.probability"),
        ('[link]\nloss = { model = "gilbert_elliott", rate = 0.2 }', "link.loss.gilbert_elliott"),
        ('[link]\nloss = { model = "telepathy" }', "link.loss"),
        ("[link]\nreorder = { probability = 0.1, extra_delay = 0 }", "link.reorder.extra_delay"),
        ("[link]\nrate = { bytes_per_second = 0 }", "link.rate.bytes_per_second"),
        ("[link]\noutages = [{ start = 1.0, duration = -2.0 }]", "link.outages.0.duration"),
        ("[link]\ndelai = 0.1", "link.delai"),
        ('[[rules]]\nkey = "mmt//down"\n[rules.link]\ndelay = 1.0', "rules.0"),
        ("expected_delay = nan", "expected_delay"),
    ],
)
def test_a_bad_value_names_the_field(body: str, field: str) -> None:
    with pytest.raises(SettingsError) as info:
        parse_toml(Scenario, 'name = "bad"\n' + body, "bad.toml")
    assert field in info.value.fields, str(info.value)
    assert f"bad.toml: {field}" in str(info.value)


def test_unknown_name_and_unreadable_file() -> None:
    with pytest.raises(SettingsError, match="unknown scenario"):
        load_scenario("mars")
    with pytest.raises(SettingsError, match="cannot read"):
        load_scenario("/nonexistent/where.toml")


def test_relay_config_refuses_joined_domains_and_names_fields() -> None:
    with pytest.raises(SettingsError) as info:
        parse_toml(
            RelayConfig,
            '[input]\nconnect = ["tcp/127.0.0.1:7000"]\n[avatar]\nconnect = ["tcp/127.0.0.1:7000"]\n',
            "relay.toml",
        )
    assert "share endpoint" in str(info.value)
    with pytest.raises(SettingsError) as info:
        parse_toml(RelayConfig, '[input]\nlisten = ["tcp/127.0.0.1"]\n', "relay.toml")
    assert "input.listen.0" in info.value.fields
    defaults = RelayConfig()
    assert defaults.input.connect != defaults.avatar.connect and defaults.scenario == "lan"
