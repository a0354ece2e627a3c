"""Zenoh configs from our settings: timeouts from the delay, endpoints, overrides, and a real exchange."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
import zenoh

from common import settings
from common.zenoh_config import (
    ZenohSettings,
    build_config,
    config_entries,
    free_loopback_endpoint,
    link_timeouts,
    open_session,
    wait_matching,
)


@pytest.mark.parametrize("delay", [0.0, 0.001, 0.8, 1.3, 5.0, 60.0])
def test_timeouts_cover_the_delay(delay: float) -> None:
    t = link_timeouts(delay)
    assert t.open_ms >= 10_000 and t.accept_ms >= 10_000 and t.lease_ms >= 10_000
    assert t.open_ms > 4 * delay * 1000 * 1.5  # > 4 D with margin
    assert t.lease_ms > 2 * delay * 1000 * 1.5  # > 2 D with margin


def test_timeouts_match_the_values_that_held() -> None:
    t = link_timeouts(5.0)
    assert (t.open_ms, t.accept_ms, t.lease_ms) == (35_000, 35_000, 30_000)
    with pytest.raises(ValueError):
        link_timeouts(float("nan"))


def test_entries_turn_scouting_and_shared_memory_off() -> None:
    s = ZenohSettings(listen=["tcp/127.0.0.1:7461"], expected_delay=1.3)
    e = config_entries(s)
    assert json.loads(e["scouting/multicast/enabled"]) is False
    assert json.loads(e["transport/shared_memory/enabled"]) is False
    assert json.loads(e["listen/endpoints"]) == ["tcp/127.0.0.1:7461"]
    c = build_config(s)
    assert json.loads(c.get_json("transport/link/tx/lease")) == link_timeouts(1.3).lease_ms
    assert json.loads(c.get_json("mode")) == "peer"
    # No listen endpoint given: listen nowhere (Zenoh's peer default would be every interface).
    assert json.loads(build_config(ZenohSettings()).get_json("listen/endpoints")) == []


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('listen = ["tcp/127.0.0.1"]', "listen.0"),
        ('listen = ["carrier-pigeon/127.0.0.1:1"]', "listen.0"),
        ('connect = ["tcp/127.0.0.1:70000"]', "connect.0"),
        ('listen = ["tcp/0.0.0.0:7447"]', "(top level)"),
        ('mode = "client"', "(top level)"),
        ("expected_delay = -1", "expected_delay"),
        ('mode = "broker"', "mode"),
        ("shared_memroy = true", "shared_memroy"),
    ],
)
def test_bad_settings_name_the_field(text: str, field: str) -> None:
    with pytest.raises(settings.SettingsError) as info:
        settings.parse_toml(ZenohSettings, text, "site.toml")
    assert field in info.value.fields
    assert str(info.value).startswith("site.toml: ")


def test_user_json5_file_overrides(tmp_path: Path) -> None:
    f = tmp_path / "zenoh.json5"
    f.write_text("{\n  // a comment, JSON5 style\n  transport: { link: { tx: { lease: 45000 } } },\n}\n")
    c = build_config(ZenohSettings(json5_file=f, expected_delay=0.0))
    assert json.loads(c.get_json("transport/link/tx/lease")) == 45_000
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False  # ours kept where not overridden
    bad = tmp_path / "bad.json5"
    bad.write_text("{ transport: { lnk: {} } }")
    with pytest.raises(settings.SettingsError):
        build_config(ZenohSettings(json5_file=bad))


def test_two_sessions_from_our_configs_exchange_a_message() -> None:
    endpoint = free_loopback_endpoint()
    a = open_session(ZenohSettings(listen=[endpoint], expected_delay=0.5))
    b = open_session(ZenohSettings(connect=[endpoint], expected_delay=0.5))
    try:
        got: list[bytes] = []
        arrived = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            got.append(sample.payload.to_bytes())
            arrived.set()

        b.declare_subscriber("mmt/test/hello", on_sample)
        pub = a.declare_publisher("mmt/test/hello")
        assert wait_matching(pub, 10.0), "subscriber never became known to the publisher"
        pub.put(b"hello")
        assert arrived.wait(10.0)
        assert got == [b"hello"]
        assert all(link.src.startswith("tcp/127.0.0.1:") for link in a.info.links())
    finally:
        a.close()
        b.close()
