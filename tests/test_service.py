"""The two-site service end to end: real daemons (subprocesses) on loopback, through the netem relay."""

from __future__ import annotations

import queue
import statistics
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import codec, keys
from common.messages import DmpSpec, JobRequest, JobResult, JobStatus
from common.scripted_operator import scripted_demo
from common.transport import Transport
from common.zenoh_config import ZenohSettings, wait_matching
from input_station.demo_files import encode_job
from input_station.scenario import RunOptions, Stack, http_json

# The job that needs a re-plan (the box moved, perceived 4 cm off) runs through the moon link as `make demo`
# does, in tests/test_scenario_cli.py, which also checks its report against the avatar's HTTP view.


def test_a_300_ms_link_delays_the_operators_view_by_that_much(tmp_path: Path) -> None:
    """Bounds that hold on a loaded machine: nothing crosses faster than the link's shortest delay (a hard
    floor: the relay holds every sample at least that long), and the operator's view is not delayed by
    twice the link either (the median lag stays well under 0.6 s). How close the relay keeps to the
    configured delay is a speed target, measured by ``bench/netem.py``."""
    scenario = tmp_path / "link300.toml"
    scenario.write_text(
        'name = "link300"\ndescription = "300 ms +- 30 ms"\nexpected_delay = 0.33\n\n'
        '[link]\ndelay = 0.300\njitter = 0.030\njitter_distribution = "uniform"\nfifo = true\n'
    )
    shortest = 0.300 - 0.030
    with Stack(RunOptions(str(scenario), workers=0, quiet=True)) as stack:
        job_id = stack.submit("box")["job_id"]
        view = stack.follow(job_id, timeout=120)
        events = http_json("GET", f"{stack.avatar_url}/jobs/{job_id}/events")
    stats = codec_json(stack.stats_file)
    stack.cleanup()
    for direction in ("up", "down"):
        held = stats[direction]["delay"]
        assert held["count"] > 0 and held["min"] >= shortest - 1e-3, (direction, held)
        assert held["p50"] < 0.5, (direction, held)  # the relay's own hold, median: not twice the link
    at_avatar = {e["seq"]: e["t"] for e in events}
    lags = [v["received_at"] - at_avatar[v["seq"]] for v in view["views"] if v["seq"] in at_avatar]
    assert len(lags) >= 3
    assert min(lags) >= shortest - 1e-3, lags  # every status crossed the link, none went around it
    assert statistics.median(lags) < 0.55, lags


def codec_json(path: Path | None) -> dict:  # type: ignore[type-arg]
    import json

    assert path is not None
    return json.loads(path.read_text())


def _valid_request() -> JobRequest:
    return encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])


def _bad_payloads() -> dict[str, tuple[str, bytes]]:
    good = _valid_request()
    wrong_version = JobRequest.model_construct(**{**dict(good), "schema_version": 99})
    nan_weights = np.array(good.dmp.weights)
    nan_weights[2, 7] = np.nan
    nan_dmp = DmpSpec.model_construct(**{**dict(good.dmp), "weights": nan_weights})
    nan_request = JobRequest.model_construct(**{**dict(good), "dmp": nan_dmp})
    out: dict[str, tuple[str, bytes]] = {}
    for reason, build in (
        ("malformed", lambda jid: b"\xc1\xff not msgpack at all"),
        ("schema_version", lambda jid: codec.encode(wrong_version.model_copy(update={"job_id": jid}))),
        ("non_finite", lambda jid: codec.encode(nan_request.model_copy(update={"job_id": jid}))),
        ("too_large", lambda jid: msgpack.packb({"type": "JobRequest", "pad": b"\0" * 70_000})),
    ):
        jid = str(uuid.uuid4())
        out[reason] = (jid, build(jid))
    return out


def test_malformed_uplink_messages_are_rejected_with_a_reason_and_the_next_job_succeeds(
    lan_stack: Stack,
) -> None:
    assert lan_stack.layout is not None
    probe = Transport(ZenohSettings(mode="client", connect=[lan_stack.layout.input_endpoint]))
    try:
        probe.subscribe(keys.JOBS_DOWN)
        # The relay's session drops a put for which it knows no subscriber, and it learns of the probe's
        # only as the declaration spreads: a rejection a millisecond later was lost on a loaded machine.
        # A heartbeat from the avatar, heard through the relay on a subscriber declared after the first,
        # proves the relay knows both.
        probe.subscribe(keys.HEARTBEATS_DOWN)
        deadline = time.monotonic() + 60
        while True:
            item = probe.inbox.get(timeout=max(deadline - time.monotonic(), 0.1))
            if item is not None and item.key.startswith("mmt/down/heartbeat/"):
                break
            assert time.monotonic() < deadline, "no heartbeat from the avatar through the relay"
        bad = _bad_payloads()
        for _reason, (job_id, payload) in bad.items():
            pub = probe.publisher(keys.job_request(job_id))
            assert wait_matching(pub, 10.0), "the relay's uplink subscriber is not visible"
            pub.put(payload)
        rejected: dict[str, str] = {}
        codes: dict[str, str | None] = {}
        result_codes: dict[str, str | None] = {}
        deadline = time.monotonic() + 120  # a few seconds alone; a loaded machine stalls the daemons
        ids = {job_id: reason for reason, (job_id, _) in bad.items()}
        while (len(rejected) < len(bad) or len(result_codes) < len(bad)) and time.monotonic() < deadline:
            try:
                item = probe.inbox.get(timeout=max(deadline - time.monotonic(), 0.1))
            except queue.Empty:
                break
            if item is None:
                break
            if not item.key.startswith("mmt/down/jobs/"):
                continue  # a heartbeat
            got = codec.decode(item.payload, expect=(JobStatus, JobResult))
            if got.job_id in ids and got.state == "rejected":
                if isinstance(got, JobResult):
                    result_codes[got.job_id] = got.reason
                else:
                    rejected[got.job_id] = got.error or ""
                    codes[got.job_id] = got.reason
        missing = {ids[j]: (j in rejected, j in result_codes) for j in ids if j not in rejected}
        assert not missing, f"every bad message is reported on the downlink (status, result): {missing}"
        assert codes == ids and result_codes == ids, "... with its machine-readable reason, status and result"
        for job_id, reason in ids.items():
            assert rejected[job_id].startswith(reason), (reason, rejected[job_id])
            view = lan_stack.avatar_job(job_id)
            assert view["state"] == "rejected" and view["summary"]["reason"] == reason
        health = http_json("GET", f"{lan_stack.avatar_url}/health")
        assert health["status"] == "ok"
        assert health["link"]["rejections_by_reason"] == dict.fromkeys(ids.values(), 1)
        # ... and the same counts in /metrics, where monitoring reads them.
        metrics = urllib.request.urlopen(f"{lan_stack.avatar_url}/metrics", timeout=10).read().decode()
        counted = {
            line.split('"')[1]: float(line.rsplit(" ", 1)[1])
            for line in metrics.splitlines()
            if line.startswith("mmt_avatar_rejections_total{")
        }
        assert counted == dict.fromkeys(ids.values(), 1.0), counted
    finally:
        probe.close()
    job_id = lan_stack.submit("box")["job_id"]
    view = lan_stack.follow(job_id, timeout=120)
    assert view["result"]["state"] == "succeeded"


def test_state_changing_endpoints_need_the_token(lan_stack: Stack) -> None:
    body = {"object": "box", "scripted": {}}
    with pytest.raises(urllib.error.HTTPError) as missing:
        http_json("POST", f"{lan_stack.input_url}/demonstrations", body)
    assert missing.value.code == 401
    with pytest.raises(urllib.error.HTTPError) as wrong:
        http_json("POST", f"{lan_stack.input_url}/demonstrations", body, token="not-it")
    assert wrong.value.code == 403
    with pytest.raises(urllib.error.HTTPError) as cancel:
        http_json("POST", f"{lan_stack.avatar_url}/jobs/{uuid.uuid4()}/cancel", {})
    assert cancel.value.code == 401


def test_metrics_and_openapi_are_served(lan_stack: Stack) -> None:
    text = urllib.request.urlopen(f"{lan_stack.avatar_url}/metrics", timeout=5).read().decode()
    assert "# TYPE mmt_avatar_jobs gauge" in text and 'mmt_avatar_jobs{state="succeeded"}' in text
    spec = http_json("GET", f"{lan_stack.avatar_url}/openapi.json")
    assert {"/health", "/jobs", "/jobs/{job_id}", "/jobs/{job_id}/events", "/metrics"} <= set(spec["paths"])
    docs = urllib.request.urlopen(f"{lan_stack.avatar_url}/docs", timeout=5).read().decode()
    assert "swagger" in docs.lower()
