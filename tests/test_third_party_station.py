"""examples/third_party_station.py, an operator station written from docs/wire.md with only zenoh, msgpack
and numpy, against a real avatar daemon (a subprocess) through the netem relay on loopback, whose outage
drops the first copy of the job request: the station re-sends, the avatar takes custody, runs the job, and
the station receives and acknowledges its result."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from input_station.scenario import Daemons, RunOptions, http_json, make_layout, wait_until, write_configs

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "third_party_station.py"
DELAY = 0.01
# The relay's link: 5 ms each way, and a loss of signal from the first job request on for 1 s (both
# directions), so the request's first copy is lost and so is its first re-send (after 0.54 s).
SCENARIO = """name = "drop-first"
description = "5 ms, and a 1 s outage from the first job request"
expected_delay = 0.01

[link]
delay = 0.005
outages = [{ start = 0.0, duration = 1.0, after = "mmt/up/jobs/*" }]
"""


def test_the_example_imports_nothing_of_the_project() -> None:
    tree = ast.parse(EXAMPLE.read_text())
    imported = {
        (n.module if isinstance(n, ast.ImportFrom) else a.name).split(".")[0]
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for a in (n.names if isinstance(n, ast.Import) else [n])  # type: ignore[list-item]
        if not (isinstance(n, ast.ImportFrom) and n.module is None)
    }
    third_party = imported - set(sys.stdlib_module_names) - {"__future__"}
    assert third_party == {"zenoh", "msgpack", "numpy"}, third_party


def _events(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


@pytest.mark.timeout(400)
def test_a_third_party_station_survives_a_lost_first_copy_and_acknowledges_its_result(tmp_path: Path) -> None:
    scenario = tmp_path / "drop-first.toml"
    scenario.write_text(SCENARIO)
    layout = make_layout(tmp_path, DELAY)
    configs = write_configs(layout, RunOptions(str(scenario), workers=0, quiet=True))
    daemons = Daemons(tmp_path, configs)
    try:
        daemons.start("avatar")
        daemons.start("netem")
        wait_until(
            lambda: http_json("GET", f"{layout.avatar_url}/health", timeout=2)["status"] == "ok",
            180.0,
            "the avatar station's HTTP endpoint",
            daemons,
        )
        station = subprocess.run(
            [
                *(
                    sys.executable,
                    "-I",
                    str(EXAMPLE),
                    "--listen",
                    layout.input_endpoint,
                    "--delay",
                    str(DELAY),
                ),
                *("--max-updates", "2", "--timeout", "200", "--linger", "3"),
            ],
            capture_output=True,
            text=True,
            timeout=260,
            cwd=tmp_path,
        )
        (tmp_path / "station.out").write_text(station.stdout)  # the station's story, kept with the logs
        events = _events(station.stdout)
        assert station.returncode == 0, (
            station.stdout[-3000:] + station.stderr[-3000:] + daemons.log_tail("avatar")
        )
        job_id = next(e["job_id"] for e in events if e["event"] == "job")
        sent = [e for e in events if e["event"] == "sent"]
        ack = next(e for e in events if e["event"] == "ack")
        assert len(sent) >= 2 and ack["after_copies"] >= 2, "the first copy was lost and re-sent"
        result = next(e for e in events if e["event"] == "result")
        assert result["state"] in ("succeeded", "failed"), result
        assert any(e["event"] == "result_ack" for e in events)
        statuses = [e["seq"] for e in events if e["event"] == "status"]
        assert statuses == sorted(statuses) and len(statuses) >= 2  # highest seq kept, printed when it grew
        if result["state"] == "succeeded":  # it was deployed: the deployed DMP came back with the result
            assert result["dmp_goal"] is not None and len(result["dmp_goal"]) == 6
        # The relay lost the first copy (its outage); the avatar holds one job, its result acknowledged.
        stats = json.loads((tmp_path / "netem-stats.json").read_text())
        assert stats["up"]["dropped_by"].get("outage", 0) >= 1, stats["up"]
        view: dict[str, Any] = {}

        def acknowledged() -> bool:
            view.update(http_json("GET", f"{layout.avatar_url}/jobs/{job_id}", token=layout.token, timeout=5))
            return bool(view.get("result_acknowledged"))

        wait_until(acknowledged, 30.0, "the avatar to record the ResultAck", daemons)
        assert view["state"] == result["state"]
        health = http_json("GET", f"{layout.avatar_url}/health", timeout=5)
        assert health["link"]["counters"]["accepted"] == 1  # one job, however many copies
        assert health["link"]["counters"]["rejected"] == 0
        assert health["peer"]["last_seq"] is not None  # the station's heartbeats reached the avatar
    finally:
        daemons.stop_all()


def test_the_station_gives_up_with_a_timeout_when_no_avatar_answers(tmp_path: Path) -> None:
    from common.zenoh_config import free_loopback_endpoint

    start = time.monotonic()
    station = subprocess.run(
        [
            sys.executable,
            "-I",
            str(EXAMPLE),
            "--listen",
            free_loopback_endpoint(),
            "--timeout",
            "3",
            "--world-wait",
            "0.5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    events = _events(station.stdout)
    assert station.returncode == 1 and events[-1]["event"] == "timeout", station.stdout + station.stderr
    assert len([e for e in events if e["event"] == "sent"]) >= 3  # it kept re-sending with backoff
    assert time.monotonic() - start < 50
