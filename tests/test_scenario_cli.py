"""``mmt-scenario`` as a newcomer runs it: every option explained, a relative ``--keep``, and an outage
scenario that proves it hit the job's traffic (real daemons on loopback); the command line itself (as a
subprocess: ``list``, argument errors), and the job ``make demo`` runs, through the real daemons.

``make demo`` is the project's main job: the Makefile's recipe is read here and its ``mmt-scenario``
command run as a subprocess (the installed console script, as the Makefile runs it), only with the report
written to a temporary folder. It starts the avatar station, the input station and the netem relay on
free loopback ports over the Earth–Moon link (~1.3 s one way); the box moves (10, 5) cm during the delay
and is perceived 4 cm off, so the DMP alone fails on the robot. What must hold is what the README
promises of it: the job succeeds, after at least one re-plan (a deployment that failed on the robot,
then learning, then a deployment that grasped), every message crossed the Moon's delay, and the report
agrees with the avatar's HTTP view of the job.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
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
from netem.scenario import load_scenario, scenario_names

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).with_name("mmt-scenario")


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


# ---------------------------------------------------------------------------------------------- make demo
def _command() -> list[str]:
    """The console script (installed beside this interpreter), or the module where it is not."""
    return [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-c", _MODULE_MAIN]


_MODULE_MAIN = "import sys; from input_station.scenario import main; sys.exit(main())"


def make_demo_arguments(target: str = "demo") -> list[str]:
    """The arguments of the ``mmt-scenario`` command in the Makefile's ``target`` recipe."""
    text = (ROOT / "Makefile").read_text()
    recipe = re.search(rf"^{re.escape(target)}:[^\n]*\n((?:\t[^\n]*\n)+)", text, re.MULTILINE)
    assert recipe is not None, f"the Makefile has a {target} recipe"
    words = shlex.split(recipe.group(1).replace("\\\n", " "))
    start = next(i for i, w in enumerate(words) if w.endswith("/mmt-scenario"))
    return words[start + 1 :]


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*_command(), *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], dict[str, Any]]:
    args = make_demo_arguments()
    assert args[:2] == ["run", "moon"] and "--report" in args, args
    report = tmp_path_factory.mktemp("demo") / "moon-report.json"
    args[args.index("--report") + 1] = str(report)
    done = _run(args, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done, json.loads(report.read_text())


def test_make_demo_runs_the_moon_job_with_a_replan(
    demo: tuple[subprocess.CompletedProcess[str], dict[str, Any]],
) -> None:
    done, report = demo
    assert make_demo_arguments()[1:] == [
        "moon",
        "--object",
        "box",
        "--shift",
        "0.10",
        "0.05",
        "--uncertainty",
        "0.04",
        "--seed",
        "2",
        "--report",
        "out/moon-report.json",
    ], "the README describes exactly this job"
    assert (report["scenario"], report["object"], report["shift"]) == ("moon", "box", [0.10, 0.05])
    assert (report["uncertainty"], report["seed"], report["learner"]) == (0.04, 2, "pi2")
    assert report["status"] == "succeeded", report.get("error")
    assert report["replan_mode"] == "belief"  # the default: no oracle anywhere in the daemons
    attempts = report["http_status"]["summary"]["attempts"]
    assert report["attempts"] == len(attempts) >= 2, "at least one re-plan"
    assert attempts[0]["deployment"]["success"] is False, "the first deployment failed on the robot"
    assert attempts[-1]["deployment"]["success"] is True and report["lifted"] is True
    assert all(a["succeeded_in_simulation"] and a["safety"]["ok"] for a in attempts)
    assert report["exit_codes"] == {"avatar": 0, "input": 0, "netem": 0}

    # An honest re-plan: the failed attempt's contacts, explained on the farm, moved the belief to where
    # the box is (the test knows the truth from the scenario's settings; the avatar never did).
    log = report["attempt_log"]
    assert [e["attempt"] for e in log] == list(range(1, report["attempts"] + 1))
    assert log[0]["mode"] == "prior" and all(e["mode"] == "belief" for e in log[1:])
    first = log[0]["update"]
    assert first["mode"] == "belief" and first["evidence"]["touched"], "it learned from what it touched"
    before, after = log[0]["belief_before"], first["belief_after"]
    assert after["spread_cm"] < 0.5 * before["spread_cm"], (before, after)
    assert log[1]["belief_before"] == after, "the re-plan planned against the updated belief"
    summary = report["http_status"]["summary"]
    truth = np.array(summary["object_pose_demo"][:2]) + np.array([0.10, 0.05])
    seen = np.array(summary["perceived_pose"][:2])
    renewed = np.array(after["mean_cm"]) / 100
    assert np.linalg.norm(seen - truth) > 0.035  # perceived 4 cm off
    assert np.linalg.norm(renewed - truth) < 0.6 * np.linalg.norm(seen - truth), (renewed, truth)
    assert "learned from it: touched" in done.stdout and "belief now" in done.stdout
    print("\n" + "\n".join(line for line in done.stdout.splitlines() if line.startswith("  ")))

    # The Moon's delay (1.3 s ± 50 ms, so never under 1.25 s) separates each side's view of the job.
    moon = load_scenario("moon")
    floor = moon.link.delay - moon.link.jitter
    for direction in ("up", "down"):
        assert report["relay"][direction]["delay"]["min"] >= floor - 1e-3, report["relay"][direction]
    assert report["one_way_delay_s"] >= floor
    t = report["timeline"]
    order = [t["demo_sent"], t["received_at_avatar"], t["plan_ready"], t["deployed"], t["result_at_input"]]
    assert all(v is not None for v in order) and order == sorted(order), t
    assert t["received_at_avatar"] - t["demo_sent"] >= floor - 1e-3
    assert t["result_at_input"] - t["deployed"] >= floor - 1e-3

    # The report is the avatar's HTTP view of the job, and the summary printed says the same.
    http = report["http_status"]
    assert http["state"] == "succeeded" and http["job_id"] == report["job_id"]
    s = http["summary"]
    assert [report[k] for k in ("updates", "rollouts", "fingers")] == [
        s["updates"],
        s["rollouts"],
        s["fingers"],
    ]
    assert f"job {report['job_id']}: SUCCEEDED" in done.stdout
    assert f"{report['attempts']} deployment attempt(s)" in done.stdout and "link up" in done.stdout


def test_make_demo_tower_builds_the_tower_over_the_moon_link_step_by_step(tmp_path: Path) -> None:
    """``make demo-tower`` (named in the README): the tower over the moon link, its base cube moved and every
    cube seen 2 cm off; the report says how each step went."""
    args = make_demo_arguments("demo-tower")
    assert args[:4] == ["run", "moon", "--task", "tower"] and "--report" in args, args
    assert "make demo-tower" in (ROOT / "README.md").read_text()
    args[args.index("--report") + 1] = str(tmp_path / "tower.json")
    done = _run([*args, "--workers", "0"], timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    report = json.loads((tmp_path / "tower.json").read_text())
    assert (report["task"], report["status"], report["shift"]) == ("tower", "succeeded", [0.10, 0.0])
    steps = report["steps"]
    assert [(s["kind"], s["object"]) for s in steps] == [
        ("grasp", "cube2"),
        ("place", "cube2"),
        ("grasp", "cube3"),
        ("place", "cube3"),
    ]
    assert all(s["status"] == "succeeded" and s["attempts"] >= 1 for s in steps), steps
    assert steps[1]["attempts"] >= 2 and steps[1]["updates"] > 0, steps[1]
    assert report["updates"] == sum(s["updates"] for s in steps) and report["attempts"] == sum(
        s["attempts"] for s in steps
    )
    for s in steps:
        assert f"step {s['step']}: {s['kind']} {s['object']}" in done.stdout
    print("\n" + "\n".join(line for line in done.stdout.splitlines() if line.startswith("  ")))


def test_list_names_every_scenario_with_its_delay() -> None:
    done = _run(["list"], timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert [line.split()[0] for line in lines] == scenario_names()
    moon = next(line for line in lines if line.startswith("moon "))
    assert f"{load_scenario('moon').one_way_delay * 1000:.1f} ms" in moon


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["run", "mars"], "unknown scenario 'mars'"),
        (["run", "lan", "--uncertainty", "0.9"], "--uncertainty must be between 0 and 0.5 m"),
        (["run", "lan", "--object", "sphere"], "invalid choice: 'sphere'"),
        (["run", "lan", "--task", "stack"], "invalid choice: 'stack'"),
        (["run", "lan", "--task", "tower", "--scene", "arm"], "floating scene only"),
        ([], "the following arguments are required"),
    ],
    ids=["unknown-scenario", "uncertainty", "object", "task", "task-on-arm", "no-command"],
)
def test_bad_arguments_exit_2_naming_the_problem(args: list[str], words: str) -> None:
    done = _run(args, timeout=120)
    assert done.returncode == 2 and words in done.stderr, (done.returncode, done.stderr)
