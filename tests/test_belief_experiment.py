"""``mmt-experiment belief``: the re-plan modes against the oracle, on a stand-in robot that alone holds
the truth. Small here (one case, short learning); the committed run is in ``docs/results/belief``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from avatar_station.experiments import cli
from avatar_station.experiments.belief import (
    COLUMNS,
    MODES,
    CaseSettings,
    StandInRobot,
    mcnemar,
    read_rows,
    report,
    run_case,
    wilson,
)
from avatar_station.experiments.runner import demonstration
from avatar_station.farm import FarmConfig, InProcessEvaluator


def test_wilson_and_mcnemar() -> None:
    lo, hi = wilson(9, 10)
    assert lo == pytest.approx(0.5958, abs=1e-3) and hi == pytest.approx(0.9821, abs=1e-3)
    assert wilson(0, 0) == (0.0, 1.0) and wilson(10, 10)[1] == 1.0
    assert mcnemar([(True, True)] * 5) == (0, 0, 1.0)
    a, b, p = mcnemar([(True, False)] * 6 + [(False, False)] * 4)
    assert (a, b) == (6, 0) and p == pytest.approx(2 / 2**6)  # exact: 2 · (1/2)^6
    assert mcnemar([(True, False), (False, True)])[2] == 1.0


def test_the_stand_in_robot_keeps_a_pushed_object_where_it_went() -> None:
    demo = demonstration("box")
    robot = StandInRobot("box", demo.pose, [0.0, 0.05], 0.04)
    try:
        seen = robot.perceive("box")
        assert seen.pose[1] == pytest.approx(demo.pose[1] + 0.05) and seen.correlation == 0.9
        _, reach = demo.policy.rollout(goal=demo.policy.retarget(demo.pose, seen.pose)[1])
        out = robot.execute(reach, demo.policy.dt, demo.timing, "box")
        assert not out.success and out.record is not None and out.record.touched.any()
        assert np.linalg.norm(robot.truth()[:2] - demo.pose[:2]) > 0.005, "the failed grasp pushed it"
        other = robot.fork()
        assert np.array_equal(other.truth(), robot.truth())
        other.close()
    finally:
        robot.close()


def test_one_case_runs_every_mode_with_the_columns_the_issue_asks_for() -> None:
    farm = InProcessEvaluator(FarmConfig(workers=0))
    settings = CaseSettings(max_attempts=2, particles=16, max_updates=2, robot_max_updates=1)
    try:
        rows = run_case("box", 5.0, 0, MODES, farm, settings, demonstration("box"))
    finally:
        farm.close()
    assert [r["mode"] for r in rows] == ["dmp", "reperceive", "belief", "robot", "oracle"]
    for r in rows:
        assert set(COLUMNS) <= set(r), set(COLUMNS) - set(r)
        assert 1 <= r["attempts"] <= 2 and r["wall_s"] > 0
        assert r["success"] == r["outcomes"].split()[-1].startswith("ok")
    by = {r["mode"]: r for r in rows}
    assert by["dmp"]["updates"] == 0 and by["dmp"]["robot_executions"] == by["dmp"]["attempts"]
    first = {by[m]["outcomes"].split()[0] for m in ("reperceive", "belief", "robot", "oracle")}
    assert len(first) == 1, "the learned modes share their first attempt"
    if not by["belief"]["first_success"]:
        assert by["robot"]["robot_executions"] > by["robot"]["attempts"], "robot mode learned on the robot"
        assert by["belief"]["belief_err_cm"], "the renewed belief was scored"
    print({m: (r["attempts"], r["success"], r["outcomes"]) for m, r in by.items()})


def test_the_command_writes_results_a_figure_and_a_report_and_continues(tmp_path: Path) -> None:
    args = [
        "belief",
        "--objects",
        "box",
        "--errors",
        "5",
        "--seeds",
        "1",
        "--modes",
        "dmp,belief",
        "--max-attempts",
        "2",
        "--max-updates",
        "1",
        "--particles",
        "16",
        "--workers",
        "0",
        "--out",
        str(tmp_path),
    ]
    assert cli.main(args) == 0
    rows = read_rows(tmp_path / "results.csv")
    assert {r["mode"] for r in rows} == {"dmp", "belief"} and len(rows) == 2
    with (tmp_path / "results.csv").open() as f:
        header = next(csv.reader(f))
    assert header[:9] == [
        "mode",
        "object",
        "error_cm",
        "seed",
        "attempts",
        "success",
        "updates",
        "robot_executions",
        "wall_s",
    ]
    assert (tmp_path / "belief.png").stat().st_size > 1000
    text = (tmp_path / "report.md").read_text()
    assert "Success within k attempts" in text and "| belief | 1 |" in text
    before = (tmp_path / "results.csv").read_text()
    assert cli.main(args) == 0  # the same command again: nothing left to run
    assert (tmp_path / "results.csv").read_text() == before
    assert cli.main(["belief", "--modes", "dmp,truth", "--out", str(tmp_path)]) == 2


def test_the_report_states_sample_sizes_intervals_and_the_paired_comparison() -> None:
    rows = []
    for seed in range(10):
        for mode, ok in (("belief", seed < 9), ("oracle", True), ("reperceive", seed < 3)):
            rows.append(
                {
                    "mode": mode,
                    "object": "box",
                    "error_cm": 5.0,
                    "seed": seed,
                    "attempts": 2 if ok else 3,
                    "success": ok,
                    "updates": 1,
                    "robot_executions": 2,
                    "wall_s": 1.0,
                }
            )
    text = report(rows, {"command": "x"}, 3)
    assert "9 of 10 runs at 3–7 cm (90%, 95 % interval 60%–98%)" in text, text
    assert "is consistent with the target" in text
    assert "belief 9, oracle 10: ratio 0.90" in text
    assert "belief 9, reperceive 3; belief only 6, reperceive only 0" in text
    assert f"p = {2 / 2**6:.3g}" in text
