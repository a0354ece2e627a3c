"""``mmt-scenario`` as a newcomer runs it: every option explained, a relative ``--keep``, and an outage
scenario that proves it hit the job's traffic (real daemons on loopback)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pytest

from input_station.scenario import (
    Daemons,
    RunOptions,
    Stack,
    _parser,
    exit_code,
    main,
    make_layout,
    outage_report,
    run_scenario,
    summary,
    write_configs,
)
from netem.scenario import load_scenario


def test_every_option_of_mmt_scenario_has_help() -> None:
    """Found: ``mmt-scenario run --help`` explained almost none of its options."""
    parser = _parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        for action in command._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, (
                f"mmt-scenario {name}: {'/'.join(action.option_strings) or action.dest} has no help"
            )


def test_keep_takes_a_relative_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Found: ``--keep DIR`` with a relative DIR failed (``netem.toml: No such file or directory``): the
    daemons run in that folder and were given paths relative to the caller's. The relay is started from
    the kept folder as a run starts it, and must come up."""
    monkeypatch.chdir(tmp_path)
    opts = RunOptions("lan", keep=Path("kept/run1"), workers=0, quiet=True)
    stack = Stack(opts)
    assert stack.workdir == tmp_path / "kept" / "run1"
    daemons = Daemons(stack.workdir, write_configs(make_layout(stack.workdir, 0.001), opts))
    proc = daemons.start("netem")
    try:
        deadline = time.monotonic() + 60
        while "ready" not in daemons.log_tail("netem") and time.monotonic() < deadline:
            assert proc.poll() is None, daemons.log_tail("netem")
            time.sleep(0.1)
        assert "ready" in daemons.log_tail("netem")
    finally:
        assert daemons.stop("netem") == 0
    assert {"avatar.toml", "input.toml", "netem.toml", "netem.log"} <= {
        p.name for p in stack.workdir.iterdir()
    }


def test_the_outage_scenario_drops_the_jobs_traffic_and_says_how_many(tmp_path: Path) -> None:
    """Found: ``haptics2-outage`` opened its window 5 s after the relay started, before the stations had
    booted, so the job never met it; the run reported success without saying so, and uptime 0.0."""
    report = run_scenario(
        RunOptions("haptics2-outage", workers=0, quiet=True, report=tmp_path / "report.json", timeout=300)
    )
    assert report["status"] == "succeeded", report.get("error")
    outage = report["outage"]
    assert outage["touched_traffic"] and outage["dropped"]["total"] > 0, outage
    assert outage["dropped"]["total"] == outage["dropped"]["up"] + outage["dropped"]["down"]
    assert "mmt/up/jobs/*" in outage["anchors"]
    relay = report["relay"]
    assert (
        relay["up"]["dropped_by"]["outage"] + relay["down"]["dropped_by"]["outage"]
        == outage["dropped"]["total"]
    )
    assert relay["uptime"] > outage["anchors"]["mmt/up/jobs/*"] + 10.0  # it ran through the whole window
    assert json.loads((tmp_path / "report.json").read_text())["outage"] == outage


def test_a_report_whose_outage_dropped_nothing_fails_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    outages = load_scenario("haptics2-outage").outages
    quiet = {"up": {"dropped_by": {}}, "down": {"dropped_by": {"loss": 3}}, "outage_anchors": {}}
    report = {"status": "succeeded", "outage": outage_report(outages, quiet)}
    assert report["outage"]["touched_traffic"] is False and report["outage"]["dropped"]["total"] == 0
    assert exit_code(report) == 1
    assert "the scenario's outage dropped no sample" in capsys.readouterr().err
    hit = {"up": {"dropped_by": {"outage": 2}}, "down": {"dropped_by": {"outage": 5}}}
    report = {"status": "succeeded", "outage": outage_report(outages, hit)}
    assert report["outage"]["dropped"] == {"up": 2, "down": 5, "total": 7} and exit_code(report) == 0
    assert exit_code({"status": "succeeded", "outage": outage_report([], hit)}) == 0  # no outage to prove
    assert exit_code({"status": "failed", "outage": None}) == 1
    line = summary(
        {
            "job_id": "j",
            "status": "succeeded",
            "object": "box",
            "shift": [0, 0],
            "uncertainty": 0,
            "learner": "pi2",
            "seed": 0,
            "dmp_only_success": True,
            "updates": 0,
            "rollouts": 1,
            "attempts": 1,
            "fingers": 5,
            "lifted": True,
            "final_cost": 0.1,
            "one_way_delay_s": 0.8,
            "timeline": dict.fromkeys(
                ("demo_sent", "received_at_avatar", "plan_ready", "deployed", "result_at_input"), 1.0
            ),
            "outage": outage_report(outages, quiet),
        }
    )
    assert "outage: 0 samples dropped (up 0, down 0): the outage never touched traffic" in line


@pytest.mark.slow  # a whole run; the verdict itself is checked above
def test_a_run_whose_outage_never_touches_traffic_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = tmp_path / "missed.toml"
    scenario.write_text(
        'name = "missed"\ndescription = "an outage anchored on a key nothing uses"\n\n'
        "[link]\ndelay = 0.01\nfifo = true\n"
        'outages = [{ start = 0.0, duration = 5.0, after = "mmt/up/nothing/*" }]\n'
    )
    code = main(["run", str(scenario), "--workers", "0", "--report", str(tmp_path / "report.json")])
    out = capsys.readouterr()
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["status"] == "succeeded" and report["outage"]["touched_traffic"] is False
    assert code == 1
    assert "outage: 0 samples dropped" in out.out and "the scenario's outage dropped no sample" in out.err
