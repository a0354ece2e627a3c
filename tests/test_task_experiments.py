"""The task sweeps (``mmt-experiment place|tower``): their grid, a run's row with the per-step measured
quantities and a ``task`` column, the report's section computed from rows, results files from before the
task columns, and (slow) a tiny tower sweep through the command line with its figure and pictures."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from avatar_station.experiments.report import build_report
from avatar_station.experiments.results import COLUMNS, ResultsStore
from avatar_station.experiments.sweeps import RunSpec
from avatar_station.experiments.tasks import (
    TASK_REDUCED,
    TaskRunner,
    TaskSweepSize,
    section_task,
    task_runs,
)

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def test_the_tower_sweep_moves_and_misperceives_its_base_for_every_learner() -> None:
    size = TASK_REDUCED.with_overrides(seeds=2, learners=("pi2", "enac"))
    runs = task_runs("tower", size)
    shifts = sum(len(v) for v in size.shifts.values())
    assert len(runs) == (shifts + len(size.errors)) * 2 * 2
    assert len({r.key for r in runs}) == len(runs)
    assert {r.target for r in runs} == {"cube1"} and {r.scene for r in runs} == {"floating"}
    assert all(r.shift <= 0 for r in runs if r.axis == "y")  # away from cube A
    unc = [r for r in runs if r.axis == "-"]
    assert {round(math.degrees(r.direction)) for r in unc} == {90, 270}
    assert {r.target for r in task_runs("place", size)} == {"pad"}
    with pytest.raises(ValueError, match="errors"):
        TaskSweepSize("bad", 1, 5, {}, (0.0,))
    with pytest.raises(ValueError, match="unknown task sweep"):
        task_runs("stack", size)


@pytest.fixture(scope="module")
def place_rows() -> list[dict[str, object]]:
    """Two runs of the place task: the pad moved 10 cm (the DMP alone), and seen 3 cm off (learned)."""
    with TaskRunner(2) as runner:
        moved = RunSpec("place", "floating", "pad", "x", 0.1, "pibb", 0, 10)
        seen = RunSpec("place", "floating", "pad", "-", 0.0, "pibb", 0, 10, error=0.03, direction=math.pi / 2)
        return [runner.run(moved)[0], runner.run(seen)[0]]


def test_a_task_run_keeps_its_steps_measured_quantities(
    place_rows: list[dict[str, object]], tmp_path: Path
) -> None:
    store = ResultsStore(tmp_path)
    store.extend(place_rows)
    moved, seen = ResultsStore(tmp_path).rows()
    assert moved["task"] == seen["task"] == "place" and moved["steps"] == 2
    assert (
        moved["step_kinds"] == ["grasp", "place"] and moved["status"] == "dmp_alone" and moved["updates"] == 0
    )
    assert math.isnan(moved["placement_error"][0]) and moved["placement_error"][1] < 0.015
    assert moved["step_dmp_alone"] == [1.0, 1.0]
    assert seen["dmp_alone_success"] is False and seen["step_dmp_alone"] == [1.0, 0.0]
    assert seen["dmp_alone_placement_error"][1] == pytest.approx(0.03, abs=0.01)
    assert seen["step_updates"][0] == 0.0  # the grasp is not learned
    if seen["success"]:
        assert seen["status"] == "learned" and seen["updates"] == seen["step_updates"][1] >= 1
        assert seen["placement_error"][1] < 0.015
    else:
        assert seen["status"] == "not_within_cap" and seen["updates"] is None
    assert seen["rollouts"] > 8 and seen["costs"]
    # What each step is judged on (``docs/algorithms.md``), kept: a grasp's lift and fingers, a place's rest.
    assert moved["lift"][0] > 0.03 and moved["fingers"][0] >= 2 and math.isnan(moved["lift"][1])
    assert abs(moved["height_error"][1]) < 0.01 and moved["drift"][1] < 0.005
    assert moved["on_support"][1] == 1.0 and moved["knocked"][1] == 0.0 and math.isnan(moved["drift"][0])
    assert moved["standing"] is True and moved["end_placement_error"][0] < 0.015
    assert seen["standing"] is bool(seen["success"])


def test_the_report_section_says_where_the_dmp_alone_fails(
    place_rows: list[dict[str, object]], tmp_path: Path
) -> None:
    store = ResultsStore(tmp_path)
    store.extend(place_rows)
    rows = store.rows()
    text = "\n".join(section_task(rows, "place", {"tasks": {"place": {"command": "mmt-experiment place x"}}}))
    assert "## Task `place`" in text and "Made by `mmt-experiment place x`: 2 runs" in text
    assert "| x +10 cm | 1/1 | — |" in text and "| error 3 cm | 0/1 | 2 |" in text
    assert "shift in x: the DMP alone succeeds at every value tried (up to 10 cm)" in text
    assert "perception error: the DMP alone succeeds at no value tried; it first fails at 3 cm" in text
    assert "PI^BB" in text and ("(1/1)" in text or "(0/1)" in text)
    assert section_task(rows, "tower") == []
    # A folder of task sweeps only reports them alone (no grasp sections of sweeps it does not hold).
    report = build_report(rows, {}, ["place.png"], [], delay=1.3, sections=section_task(rows, "place"))
    assert report.startswith("# Tasks of several steps") and "## Task `place`" in report
    assert "No shift sweep" not in report and "Where the DMP alone fails\n" not in report
    assert "moon" not in report and "Sweep size **?**" not in report


def test_a_results_file_from_before_the_task_columns_is_read_and_upgraded(tmp_path: Path) -> None:
    old = COLUMNS[: COLUMNS.index("task")]
    with (tmp_path / "results.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(old)
        first = [
            "k1",
            "shift",
            "arm",
            "box",
            "x",
            "0",
            "0",
            "0",
            "0.04",
            "pi2",
            "0",
            "30",
            "false",
            "dmp_alone",
        ]
        w.writerow(first + [""] * (len(old) - len(first)))
    store = ResultsStore(tmp_path)
    (row,) = store.rows()
    assert row["key"] == "k1" and row["task"] is None and row["step_kinds"] == []
    with (tmp_path / "results.csv").open(newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS  # rewritten with the whole header
    store.append({"key": "k2", "sweep": "tower", "task": "tower", "step_kinds": ["grasp", "place"]})
    assert [r["key"] for r in ResultsStore(tmp_path).rows()] == ["k1", "k2"]
    (tmp_path / "x").mkdir()
    with (tmp_path / "x" / "results.csv").open("w") as f:
        f.write("key,sweep,colour\nk,s,red\n")
    with pytest.raises(ValueError, match="other columns"):
        ResultsStore(tmp_path / "x")


@pytest.mark.slow
def test_a_tiny_tower_sweep_through_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "tower"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    args = ["tower", "--reduced", "--seeds", "1", "--max-updates", "3", "--learners", "pi2", "--errors", "3"]
    args += ["--axes", "yaw", "--out", str(out), "--render", "--quiet"]
    cmd = [sys.executable, "-m", "avatar_station.experiments", *args]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr
    rows = ResultsStore(out).rows()
    assert len(rows) == 3 and {r["task"] for r in rows} == {"tower"}
    assert (out / "tower.png").read_bytes().startswith(PNG)
    report = (out / "report.md").read_text()
    assert "## Task `tower`" in report and "| error 3 cm | 0/1 |" in report
    assert report.startswith("# Tasks of several steps")
    assert not (out / "wall_time.png").exists()  # the grasp sweeps' figure, not drawn for tasks alone
    pictures = sorted((out / "grasps").glob("tower_*.png"))
    assert pictures and all(p.read_bytes().startswith(PNG) for p in pictures)
    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and len(ResultsStore(out).rows()) == 3  # resumed: nothing ran again
