"""Zenoh configs from our settings: timeouts from the delay, endpoints, overrides, and a real exchange."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
import zenoh

from common import settings
from common.zenoh_config import (
    AccessControl,
    TlsSettings,
    ZenohSettings,
    build_config,
    config_entries,
    free_loopback_endpoint,
    link_timeouts,
    open_session,
    site_access_control,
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


# ---------------------------------------------------------------------------------------------- TLS and ACL
def _pem_files(folder: Path) -> dict[str, Path]:
    """Placeholder files where certificates would be (the settings check that they exist; Zenoh reads
    them only when a TLS link opens, which tests/test_security.py does with real ones)."""
    out = {}
    for name in ("ca.pem", "node.pem", "node.key"):
        (folder / name).write_text("-----BEGIN PLACEHOLDER-----\n")
        out[name] = folder / name
    return out


def test_tls_settings_become_zenohs_tls_keys(tmp_path: Path) -> None:
    f = _pem_files(tmp_path)
    s = ZenohSettings(
        mode="router",
        listen=["tls/127.0.0.1:7447"],
        tls=TlsSettings(
            root_ca_certificate=f["ca.pem"],
            certificate=f["node.pem"],
            private_key=f["node.key"],
            verify_name_on_connect=False,
        ),
    )
    c = build_config(s)

    def get(key: str) -> object:
        return json.loads(c.get_json(f"transport/link/tls/{key}"))

    assert get("root_ca_certificate") == str(f["ca.pem"])
    assert get("listen_certificate") == get("connect_certificate") == str(f["node.pem"])
    assert get("listen_private_key") == get("connect_private_key") == str(f["node.key"])
    assert get("enable_mtls") is True and get("verify_name_on_connect") is False
    assert get("close_link_on_expiration") is False
    # Without TLS settings nothing under transport/link/tls is written.
    assert not any(k.startswith("transport/link/tls") for k in config_entries(ZenohSettings()))


def test_access_control_becomes_zenohs_rules_subjects_and_policies(tmp_path: Path) -> None:
    f = _pem_files(tmp_path)
    acl = site_access_control(
        sends="mmt/up/**",
        receives="mmt/down/**",
        stations=["mmt-input-station"],
        far_site=["mmt-avatar-router", "mmt-netem"],
        local="mmt/input/**",
        interfaces=["lo"],
    )
    s = ZenohSettings(
        mode="router",
        listen=["tls/127.0.0.1:7447"],
        tls=TlsSettings(
            root_ca_certificate=f["ca.pem"], certificate=f["node.pem"], private_key=f["node.key"]
        ),
        access_control=acl,
    )
    got = json.loads(build_config(s).get_json("access_control"))  # Zenoh accepted every field
    assert got["enabled"] is True and got["default_permission"] == "deny"
    subjects = {x["id"]: x for x in got["subjects"]}
    assert subjects["site-stations"]["cert_common_names"] == ["mmt-input-station"]
    assert subjects["site-stations"]["interfaces"] == ["lo"]
    assert subjects["far-site"]["cert_common_names"] == ["mmt-avatar-router", "mmt-netem"]
    rules = {x["id"]: x for x in got["rules"]}
    assert rules["stations-publish"] == {
        "id": "stations-publish",
        "permission": "allow",
        "flows": ["ingress"],
        "messages": ["put", "delete"],
        "key_exprs": ["mmt/up/**"],
    }
    assert rules["far-site-publish"]["key_exprs"] == ["mmt/down/**"]
    assert rules["far-site-receive"]["flows"] == ["egress"] and rules["far-site-receive"]["key_exprs"] == [
        "mmt/up/**"
    ]
    # Local keys only between the site's own stations.
    policies = {p["id"]: p for p in got["policies"]}
    assert policies["site-local"]["subjects"] == ["site-stations"]
    assert all(set(p["rules"]) == {p["id"]} for p in got["policies"])
    # What the far site may put here is the downlink only, and it never touches local keys.
    far_rules = [r for r in got["rules"] if policies[r["id"]]["subjects"] == ["far-site"]]
    far_puts_in = [r for r in far_rules if r["flows"] == ["ingress"] and "put" in r["messages"]]
    assert [r["key_exprs"] for r in far_puts_in] == [["mmt/down/**"]]
    assert not any("mmt/input/**" in r["key_exprs"] for r in far_rules)


def _tls_toml(tmp_path: Path, **extra: str) -> str:
    f = _pem_files(tmp_path)
    lines = [
        f'root_ca_certificate = "{f["ca.pem"]}"',
        f'certificate = "{f["node.pem"]}"',
        f'private_key = "{f["node.key"]}"',
    ]
    lines += [f"{k} = {v}" for k, v in extra.items()]
    return "[tls]\n" + "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('connect = ["tls/127.0.0.1:7447"]', "tls"),  # a TLS endpoint without certificates
        ('[tls]\nroot_ca_certificate = "/nonexistent/ca.pem"', "tls.root_ca_certificate"),
        ('[tls]\nroot_ca_certificate = "/nonexistent/ca.pem"\nmutal = false', "tls.mutal"),
    ],
)
def test_bad_tls_settings_name_the_field(text: str, field: str) -> None:
    with pytest.raises(settings.SettingsError) as info:
        settings.parse_toml(ZenohSettings, text, "site.toml")
    assert field in info.value.fields, info.value


def test_tls_settings_that_do_not_fit_together_name_the_field(tmp_path: Path) -> None:
    f = _pem_files(tmp_path)
    half = f'[tls]\nroot_ca_certificate = "{f["ca.pem"]}"\ncertificate = "{f["node.pem"]}"\nmutual = false\n'
    no_own = f'[tls]\nroot_ca_certificate = "{f["ca.pem"]}"\n'  # mutual by default: needs its own
    listen_no_cert = (
        f'listen = ["tls/127.0.0.1:7447"]\n[tls]\nroot_ca_certificate = "{f["ca.pem"]}"\nmutual = false\n'
    )
    for text, words in (
        (half, "go together"),
        (no_own, "mutual TLS needs"),
        (listen_no_cert, "listening on"),
    ):
        with pytest.raises(settings.SettingsError) as info:
            settings.parse_toml(ZenohSettings, text, "site.toml")
        assert info.value.fields == ("tls",) and words in str(info.value), str(info.value)
    # A client of a TLS router without mutual TLS needs only the CA.
    ok = settings.parse_toml(
        ZenohSettings, f'mode = "client"\nconnect = ["tls/127.0.0.1:7447"]\n{no_own}mutual = false\n'
    )
    assert ok.tls is not None and "transport/link/tls/connect_certificate" not in config_entries(ok)


_ACL_SUBJECT = '[[access_control.subjects]]\nid = "stations"\ncert_common_names = ["mmt-input-station"]\n'


@pytest.mark.parametrize(
    ("acl", "field", "words"),
    [
        (
            _ACL_SUBJECT
            + '[[access_control.rules]]\nid = "r"\nsubjects = ["nobody"]\nkey_exprs = ["mmt/up/**"]\n',
            "access_control.rules",
            "unknown subject",
        ),
        (
            _ACL_SUBJECT
            + '[[access_control.rules]]\nid = "r"\nsubjects = ["stations"]\nkey_exprs = ["mmt//up"]\n',
            "access_control.rules.0.key_exprs.0",
            "key expression",
        ),
        (
            _ACL_SUBJECT + '[[access_control.rules]]\nid = "r"\nsubjects = ["stations"]\nkey_exprs = ["a"]\n'
            'messages = ["publish"]\n',
            "access_control.rules.0.messages.0",
            "put",
        ),
        (
            _ACL_SUBJECT + '[[access_control.rules]]\nid = "r"\nsubjects = ["stations"]\nkey_exprs = ["a"]\n'
            'flows = ["inbound"]\n',
            "access_control.rules.0.flows.0",
            "ingress",
        ),
        ('[[access_control.subjects]]\nid = "anyone"\n', "access_control.subjects.0", "every node"),
        (_ACL_SUBJECT + _ACL_SUBJECT, "access_control.subjects", "used twice"),
        ('[access_control]\ndefault_permission = "maybe"\n', "access_control.default_permission", "deny"),
    ],
)
def test_bad_access_control_names_the_field(tmp_path: Path, acl: str, field: str, words: str) -> None:
    text = _tls_toml(tmp_path) + acl
    with pytest.raises(settings.SettingsError) as info:
        settings.parse_toml(ZenohSettings, text, "router.toml")
    assert field in info.value.fields and words in str(info.value), str(info.value)


def test_certificate_subjects_need_tls() -> None:
    with pytest.raises(settings.SettingsError) as info:
        settings.parse_toml(ZenohSettings, _ACL_SUBJECT, "router.toml")
    assert info.value.fields == ("access_control",)
    # Interface subjects work without TLS.
    s = settings.parse_toml(
        ZenohSettings,
        '[[access_control.subjects]]\nid = "local"\ninterfaces = ["lo"]\n'
        '[[access_control.rules]]\nid = "r"\nsubjects = ["local"]\nkey_exprs = ["mmt/**"]\n',
    )
    (subject,) = json.loads(build_config(s).get_json("access_control/subjects"))
    assert subject["interfaces"] == ["lo"] and subject["cert_common_names"] is None


def test_the_relay_stats_rules_open_one_query_key_and_nothing_else() -> None:
    def acl(relay_stats: str | None) -> AccessControl:
        return site_access_control(
            sends="mmt/up/**",
            receives="mmt/down/**",
            stations=["mmt-input-station"],
            far_site=["mmt-netem"],
            relay_stats=relay_stats,
        )

    plain, with_stats = acl(None), acl("mmt/netem/stats")
    extra = [r for r in with_stats.rules if r not in plain.rules]
    assert {r.id for r in extra} == {
        "stations-query-relay",
        "stations-hear-relay",
        "far-site-serve-stats",
        "far-site-stats-queries",
    }
    assert all(r.key_exprs == ["mmt/netem/stats"] and len(r.flows) == 1 for r in extra)
    # Stations ask and hear answers; the far site serves and is asked: never the other way round.
    by_id = {r.id: (r.subjects, r.flows[0], set(r.messages)) for r in extra}
    assert by_id["stations-query-relay"] == (["site-stations"], "ingress", {"query"})
    assert by_id["far-site-stats-queries"] == (["far-site"], "egress", {"query"})
    assert by_id["far-site-serve-stats"] == (["far-site"], "ingress", {"declare_queryable", "reply"})
    assert not any("put" in r.messages or "declare_subscriber" in r.messages for r in extra)
